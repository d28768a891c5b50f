"""Benchmark: several `pdms-eval` runs, each with its own worker processes, against the same runs in one shared
`navsim_bridge.eval_workers.LocalPool` (what `diffadapter-demo` and `diffadapter-paper-trends` do).

Every spawned worker imports its parent's main module before it runs anything. Like `diffadapter-demo`, this
script imports the demo (torch and transformers) at the top, so a worker of its own pool pays for those imports
at every evaluation; a shared pool pays once. The agents are the ones that need no checkpoint (constant velocity,
log replay, PDM-Closed) on a small synthetic world without images. The two ways alternate over the rounds (a
busy machine slows both), each round in fresh output folders, and the rows of every evaluation must be the same
both ways. The report is the ratio of the median round times, measured in the same run.

    python benchmarks/bench_eval_pool.py                 # ~2 min on 2 cores
    python benchmarks/bench_eval_pool.py --rounds 5 --workers 4
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import diffadapter_agent.demo  # noqa: F401 - the import a spawned worker repeats, as under diffadapter-demo
from navsim_bridge.eval_workers import LocalPool
from navsim_bridge.evaluate import EvalConfig, evaluate
from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

AGENTS = ("constant_velocity", "log_replay", "pdm_closed")


def _round(world: Path, exp: Path, out: Path, workers: int, shared: bool) -> tuple[float, dict]:
    """Seconds to evaluate every agent once, and each agent's rows (token -> score)."""
    rows = {}
    start = time.perf_counter()
    pool = LocalPool(workers) if shared else None
    try:
        for agent in AGENTS:
            cfg = EvalConfig(split="navtest", agent=agent, data_root=str(world), exp_root=str(exp),
                             out=str(out / agent), workers=workers, batch_size=4, progress=False)
            result = evaluate(cfg, pool=pool)
            rows[agent] = {r["token"]: r["score"] for r in result.rows}
    finally:
        if pool is not None:
            pool.close()
    return time.perf_counter() - start, rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=80, help="scenes of the synthetic world (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default: %(default)s)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of each way (default: %(default)s)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        world, exp = tmp / "world", tmp / "exp"
        write_world(world, WorldConfig(n_scenes=args.scenes, seed=0, render=False, frames=FrameOptions(160, 90),
                                       workers=args.workers))
        _round(world, exp, tmp / "warm", args.workers, shared=False)  # builds the scoring caches, warms the disk
        times: dict[bool, list[float]] = {False: [], True: []}
        reference = None
        for i in range(args.rounds):
            for shared in (False, True):
                out = tmp / f"round-{i}-{'shared' if shared else 'own'}"
                seconds, rows = _round(world, exp, out, args.workers, shared)
                reference = reference if reference is not None else rows
                if rows != reference:
                    raise SystemExit("the rows differ between the two ways: the benchmark is invalid")
                times[shared].append(seconds)
                shutil.rmtree(out)
    own, shared = statistics.median(times[False]), statistics.median(times[True])
    scenes = sum(len(r) for r in reference.values())
    print(f"{len(AGENTS)} evaluations ({scenes} scenes in all), {args.workers} workers, {args.rounds} rounds each")
    print(f"  a pool per evaluation: median {own:.1f} s  ({', '.join(f'{t:.1f}' for t in times[False])})")
    print(f"  one shared LocalPool:  median {shared:.1f} s  ({', '.join(f'{t:.1f}' for t in times[True])})")
    print(f"  ratio {own / shared:.2f}x; the rows are identical")


if __name__ == "__main__":
    main()
