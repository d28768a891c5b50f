"""The demo's trained agents on the navtest of a fresh synthetic world: margins over the ego-status MLP with
log-level bootstrap intervals, on enough logs to judge a method.

The demo's own navtest has 25 logs, too few to tell a few PDMS from seed noise. This writes a world of another
seed whose logs are almost all navtest (`--test-fraction`), evaluates the checkpoints a finished
``diffadapter-demo --out DEMO`` trained (the agents never saw this world), and reports each DiffAdapter run's
margin over the MLP on the fresh world alone and pooled with the demo's navtest (navsim_bridge.compare)::

    python scripts/fresh_world_margins.py --demo-out diffadapter-demo --seed 1 --scenes 700

Outputs go below ``DEMO/fresh-<seed>/`` (``data/``, ``pdms_eval/``, ``margins.json``); re-running resumes.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

RUNS = (("diffadapter", "diffadapter", "runs/diffadapter"), ("final_cache", "diffadapter", "runs/final-cache"),
        ("ego_status_mlp", "ego_status_mlp", "runs/ego-status-mlp"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demo-out", required=True, help="a finished diffadapter-demo --out folder")
    p.add_argument("--seed", type=int, default=1, help="seed of the fresh world (not the demo's)")
    p.add_argument("--scenes", type=int, default=700, help="scenes of the fresh world (default: %(default)s)")
    p.add_argument("--test-fraction", type=float, default=0.96, help="share of its logs in navtest")
    p.add_argument("--workers", type=int, default=1, help="world-writing and pdms-eval processes")
    args = p.parse_args(argv)

    from navsim_bridge.compare import paired_log_bootstrap, pooled, read_scores, split_logs
    from navsim_bridge.evaluate import EvalConfig, evaluate, format_summary_table
    from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

    from diffadapter_agent.demo import LABELS, DemoConfig

    demo = Path(args.demo_out)
    summary_file = demo / "demo_summary.json"
    if not summary_file.is_file():
        print(f"fresh_world_margins: error: {summary_file} not found: run diffadapter-demo --out {demo} first",
              file=sys.stderr)
        return 2
    d = DemoConfig()
    if args.seed == json.loads(summary_file.read_text()).get("seed", d.seed):
        print("fresh_world_margins: error: --seed is the demo world's seed", file=sys.stderr)
        return 2
    out = demo / f"fresh-{args.seed}"
    root = out / "data"
    if not (root / "world.json").exists():
        write_world(root, WorldConfig(n_scenes=args.scenes, seed=args.seed, frames_per_log=d.frames_per_log,
                                      test_fraction=args.test_fraction, workers=args.workers,
                                      frames=FrameOptions(d.image_width, d.image_height)))
    summaries, fresh, own = {}, {}, {}
    for name, agent, run in RUNS:
        if not (demo / run).exists():
            continue
        result = evaluate(EvalConfig(split="navtest", agent=agent, checkpoint=str(demo / run), data_root=str(root),
                                     exp_root=str(out), out=str(out / "pdms_eval" / f"{name}-navtest"),
                                     workers=args.workers, progress=False))
        summaries[LABELS[name]] = result.summary
        fresh[name] = read_scores(result.csv_path)
        own[name] = read_scores(demo / "pdms_eval" / f"{name}-navtest" / "scores.csv")
    fresh_logs, own_logs = split_logs(root, "navtest"), split_logs(demo / "data", "navtest")
    print(f"PDMS on the navtest of fresh world {args.seed} (percent):\n")
    print(format_summary_table(summaries))
    report = {"seed": args.seed, "scenes": args.scenes, "summaries": summaries, "margins_over_mlp": {}}
    for name in ("diffadapter", "final_cache"):
        if name not in fresh:
            continue
        alone = paired_log_bootstrap(fresh[name], fresh["ego_status_mlp"], fresh_logs)
        both = pooled([(fresh[name], fresh["ego_status_mlp"], fresh_logs),
                       (own[name], own["ego_status_mlp"], own_logs)])
        print(f"\n{LABELS[name]} - ego-status MLP: fresh world {alone.format()}\n"
              f"{' ' * len(LABELS[name])}   with the demo's navtest {both.format()}")
        report["margins_over_mlp"][name] = {"fresh": asdict(alone), "with_demo_navtest": asdict(both)}
    (out / "margins.json").write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
