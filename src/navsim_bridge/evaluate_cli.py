"""`pdms-eval`: evaluate an agent on a split with the PDM score (v1.1) or EPDMS (v2.2), write NAVSIM's result CSV.

Examples:

    # the trained tiny agent on the synthetic navtest, 2 worker processes, 3 best + 3 worst BEV pictures
    pdms-eval --split navtest --agent diffadapter --checkpoint runs/sft --data-root data/synthetic --plots 3

    # constant velocity, scored against existing caches only
    pdms-eval --split navtest --agent cv --data-root $OPENSCENE_DATA_ROOT --cache-dir $NAVSIM_EXP_ROOT/metric_cache/navtest --no-build-caches

    # NAVSIM v2.2's EPDMS against a metric cache written by NAVSIM's own run_metric_caching.py (read-only)
    pdms-eval --split navtest --agent cv --metric epdms --cache-dir $NAVSIM_EXP_ROOT/metric_cache_v2.2

    # any agent class by import path, on a Ray cluster
    pdms-eval --split navtest --agent my_pkg.agents:MyAgent --agent-arg hidden=256 --ray auto

Re-running the same command resumes an interrupted run: tokens already in <out>/scores.csv are skipped.
"""
from __future__ import annotations

import argparse
import sys
from typing import Any, Optional, Sequence

import yaml

from .agent_registry import BUILTIN_AGENTS, AgentLoadError
from .evaluate import EvalConfig, EvaluationError, evaluate, format_summary_table
from .scenes import yaml_error_line


def _agent_arg(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--agent-arg must look like KEY=VALUE, got {text!r}")
    try:
        return key, yaml.safe_load(value)
    except yaml.YAMLError as err:
        raise argparse.ArgumentTypeError(f"{key}: the value {value!r} is not valid YAML ({yaml_error_line(err)})") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pdms-eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_argument_group("what to evaluate")
    what.add_argument("--split", default="navtest",
                      help="split name (the data root's splits/<name>.yaml, else NAVSIM's scene filters under "
                           "NAVSIM_DEVKIT_ROOT) or a split YAML path (default: %(default)s)")
    what.add_argument("--agent", default="constant_velocity",
                      help=f"agent: one of {', '.join(BUILTIN_AGENTS)} (aliases cv, ego_mlp, human, pdm), a name "
                           "registered under the 'navsim_bridge.agents' entry point, or 'module:Class' "
                           "(default: %(default)s)")
    what.add_argument("--checkpoint", help="checkpoint directory or training run directory (passed to the agent "
                                           "as checkpoint_path; the run's newest checkpoint is used)")
    what.add_argument("--agent-arg", action="append", default=[], type=_agent_arg, metavar="KEY=VALUE",
                      help="extra constructor argument of the agent (YAML value; repeatable)")
    what.add_argument("--device", help="device for agents that take one, e.g. cpu, cuda, cuda:1 (default: the "
                                       "agent's own default)")
    what.add_argument("--max-scenes", type=int, help="evaluate only the first N scenes of the split")
    what.add_argument("--metric", choices=("pdms", "epdms"), default="pdms",
                      help="pdms: NAVSIM v1.1's PDM score; epdms: NAVSIM v2.2's extended score (one-stage CSV with "
                           "the average_all_frames row; needs v2 caches) (default: %(default)s)")
    data = parser.add_argument_group("data")
    data.add_argument("--data-root", help="dataset root with navsim_logs/ and sensor_blobs/ "
                                          "(default: $OPENSCENE_DATA_ROOT)")
    data.add_argument("--maps-root", help="nuPlan maps root (default: $NUPLAN_MAPS_ROOT, else <data-root>/maps)")
    data.add_argument("--exp-root", help="experiment root for default cache and output folders "
                                         "(default: $NAVSIM_EXP_ROOT, else the current directory)")
    data.add_argument("--cache-dir", help="scoring-cache folder, missing caches built into it (default: "
                                          "<exp-root>/metric_cache/<split>, with --metric epdms "
                                          "<exp-root>/metric_cache_v2/<split>); or a folder written by NAVSIM's "
                                          "run_metric_caching.py (v1.1, v2.2 for EPDMS), read only: the split's "
                                          "tokens it holds are scored")
    data.add_argument("--no-build-caches", action="store_true",
                      help="fail when a scoring cache is missing instead of building it")
    run = parser.add_argument_group("running")
    run.add_argument("--out", help="output folder (default: <exp-root>/pdms_eval/<agent>-<split>); re-running "
                                   "into the same folder resumes")
    run.add_argument("--workers", type=int, default=1,
                     help="local worker processes, each with its own agent (default: %(default)s = in this process)")
    run.add_argument("--ray", metavar="ADDRESS",
                     help="run per-log tasks on Ray actors: a cluster address, 'auto' (the running cluster) or "
                          "'local' (start Ray here); needs pip install ray")
    run.add_argument("--ray-timeout", type=float, default=60.0, metavar="S",
                     help="with --ray ADDRESS: seconds to wait for a connection to the head node before giving up "
                          "with an error ('auto' and 'local' are not probed) (default: %(default)s)")
    run.add_argument("--gpus", help="comma-separated GPU ids for the local workers: worker k gets GPU k mod n "
                                    "(e.g. --workers 8 --gpus 0,1,2,3,4,5,6,7 --device cuda)")
    run.add_argument("--gpus-per-worker", type=float, default=0.0,
                     help="with --ray: GPUs reserved per actor (default: %(default)s)")
    run.add_argument("--batch-size", type=int, default=16, help="scenes per agent call (default: %(default)s)")
    run.add_argument("--plots", type=int, default=0, metavar="K",
                     help="write BEV pictures of the K best and K worst scenes to <out>/bev (default: 0)")
    run.add_argument("--plot-token", action="append", default=[], metavar="TOKEN",
                     help="also draw this token (repeatable)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)

    try:
        cfg = EvalConfig(
            split=args.split, agent=args.agent, checkpoint=args.checkpoint, agent_kwargs=dict(args.agent_arg),
            device=args.device, data_root=args.data_root, maps_root=args.maps_root, exp_root=args.exp_root,
            metric=args.metric, cache_dir=args.cache_dir, out=args.out, workers=args.workers, ray_address=args.ray,
            ray_timeout_s=args.ray_timeout,
            gpus=tuple(g.strip() for g in args.gpus.split(",") if g.strip()) if args.gpus else (),
            gpus_per_worker=args.gpus_per_worker, batch_size=args.batch_size, max_scenes=args.max_scenes, build_missing_caches=not args.no_build_caches,
            plots=args.plots, plot_tokens=tuple(args.plot_token),
            progress=False if args.no_progress else None,
        )
        result = evaluate(cfg)
    except KeyboardInterrupt:
        print("pdms-eval: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
    except (EvaluationError, AgentLoadError, ValueError, KeyError, OSError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"pdms-eval: error: {message}", file=sys.stderr)
        return 1
    print(format_summary_table({args.agent: result.summary}))
    if result.skipped:
        print(f"(resumed: {result.skipped} scenes were already scored)")
    print(f"results: {result.csv_path}")
    for path in result.plots:
        print(f"picture: {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
