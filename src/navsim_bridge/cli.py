"""``navsim-bridge``: build scoring caches of a split (``cache``) and write the synthetic world (``synth``).

Exit status: 0 on success; 1 when some scenes of ``cache`` failed (see ``failures.tsv``); 2 for bad input
(unknown split or token, missing or broken logs, maps or layers), reported as one line on stderr.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from .cache.build import METRICS, CacheConfig
from .cache.runner import build_split_cache
from .paths import resolve_paths
from .scenes import load_split

PROG = "navsim-bridge"


def _add_cache_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "cache",
        help="build the scoring caches (NAVSIM v1.1 or v2.2 metric caches, interchange form) of a split",
        description="Build one gzip JSON Lines cache file per log: <out>/<log_name>.jsonl.gz. Resumable: tokens "
                    "already cached are skipped. pdms-score reads the output directory directly.",
    )
    p.add_argument("--metric", choices=METRICS, default="pdms",
                   help="pdms: NAVSIM v1.1 caches (format version 1); epdms: NAVSIM v2.2 caches for EPDMS (format "
                        "version 2). A folder holds one kind (default pdms)")
    p.add_argument("--split", required=True, help="split name (<data-root>/splits/<name>.yaml or NAVSIM's) or a YAML path")
    p.add_argument("--data-root", help="dataset root (default: $OPENSCENE_DATA_ROOT)")
    p.add_argument("--maps-root", help="nuPlan maps root (default: $NUPLAN_MAPS_ROOT, else <data-root>/maps)")
    p.add_argument("--devkit-root", help="NAVSIM checkout for its scene-filter YAMLs (default: $NAVSIM_DEVKIT_ROOT)")
    p.add_argument("--out", help="cache directory (default: $NAVSIM_EXP_ROOT/metric_cache/<split>)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes, one log at a time each (default 1)")
    p.add_argument("--tokens", nargs="+", help="only these tokens of the split")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_cache)


def _add_synth_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="write the synthetic dataset root (logs, camera images, maps, splits)")
    try:
        from .synth import add_synth_arguments
    except ImportError as err:  # the synthetic world is optional at import time
        reason = str(err)
        p.set_defaults(func=lambda args: _fail(f"the synthetic world is unavailable ({reason})"))
        return
    add_synth_arguments(p)
    p.set_defaults(func=_run_synth)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_cache_parser(sub)
    _add_synth_parser(sub)
    return parser


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def _run_synth(args: argparse.Namespace) -> int:
    from .synth import run_synth

    result = run_synth(args)
    return int(result) if isinstance(result, int) else 0


def _run_cache(args: argparse.Namespace) -> int:
    if args.workers < 1:
        return _fail("--workers must be >= 1")
    paths = resolve_paths(args.data_root, args.maps_root, None, args.devkit_root)
    split = load_split(args.split, paths.data_root, paths.devkit_root)
    log_dir = paths.log_dir(split.data_split)
    maps_root = paths.require_maps_root()
    out = Path(args.out) if args.out else paths.default_cache_dir(split.name)
    if out.exists() and not out.is_dir():
        return _fail(f"--out {out} exists and is not a directory")
    summary = build_split_cache(split, log_dir, maps_root, out, workers=args.workers, tokens=args.tokens,
                                config=CacheConfig(metric=args.metric), progress=not args.no_progress)
    print(summary.line())
    if summary.failures:
        print(f"{len(summary.failures)} scene(s) failed; see {out / 'failures.tsv'}", file=sys.stderr)
        for token, log_name, error in summary.failures[:5]:
            print(f"  {token} ({log_name}): {error}", file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return _fail("interrupted")
    except (ValueError, KeyError, OSError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        return _fail(str(message))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
