"""Benchmark of the EPDMS scorer and the metric-cache reader on navsim-world (not a test: it prints figures).

    python benchmarks/bench_epdms.py [--golden DIR] [--repeat 3] [--scenes N]

Per token (reference + 1 candidate, human filter on, like the official one-stage run), CPU time of this
process, each figure the best of ``--repeat`` passes:

* reading one ``metric_cache.pkl`` of the v2.2 folder into a ``Scene`` (restricted unpickling + conversion),
  against the official ``load_cache_s`` (nuPlan objects by plain ``pickle``);
* ``score_epdms`` on a cold scene (its look-ups built inside the call) and on a warm one;
* ``score_epdms_batch`` over all tokens (EC included), per token, and once per log (what ``pdms-score --metric
  epdms`` does: one chunk per log);

against the official ``pdm_score_s`` of ``v2.2/scores.jsonl`` (the official v2.2 ``pdm_score()`` call, human
filter included; wall time measured by the golden set's authors on their machine: compare with care).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import sys
import time
from pathlib import Path

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from pdms.csv_io import read_trajectories  # noqa: E402
from pdms.epdms import score_epdms, score_epdms_batch  # noqa: E402
from pdms.navsim_cache import cache_files, load_scene  # noqa: E402


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.process_time()
        fn()
        best = min(best, time.process_time() - start)
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--golden", default=str(REPO.parent / "shared" / "golden" / "navsim-world"))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--scenes", type=int, default=None, help="only the first N tokens")
    parser.add_argument("--candidate", default="constant_velocity", choices=("human", "constant_velocity"))
    args = parser.parse_args(argv)
    golden = Path(args.golden)
    files = cache_files(golden / "v2.2" / "metric_cache")[: args.scenes]
    trajectories = read_trajectories(golden / "trajectories" / f"{args.candidate}.csv").trajectories
    with open(golden / "v2.2" / "scores.jsonl") as fh:
        official = [d["timing"] for d in map(json.loads, fh) if d["candidate"] == args.candidate]
    official_score = statistics.mean(t["pdm_score_s"] for t in official) * 1e3
    official_load = statistics.mean(t["load_cache_s"] for t in official) * 1e3

    load_ms, cold_ms, warm_ms, scenes = [], [], [], []
    for token, log, file in files:
        load_ms.append(_best(lambda: load_scene(file, token, log), args.repeat) * 1e3)
        scene = load_scene(file, token, log)
        blob = pickle.dumps(scene)  # a Scene pickles without its cached look-ups: each copy is cold
        cand = trajectories[token]
        cold = []
        for _ in range(args.repeat):
            fresh = pickle.loads(blob)
            start = time.process_time()
            score_epdms(fresh, cand)
            cold.append(time.process_time() - start)
        cold_ms.append(min(cold) * 1e3)
        warm_ms.append(_best(lambda: score_epdms(scene, cand), args.repeat) * 1e3)
        scenes.append((pickle.loads(blob), cand))
    passes = []
    for _ in range(args.repeat):
        fresh = [(pickle.loads(pickle.dumps(s)), c) for s, c in scenes]
        start = time.process_time()
        score_epdms_batch(fresh)
        passes.append(time.process_time() - start)
    batch = min(passes) * 1e3 / len(scenes)
    logs: dict[str, list[int]] = {}  # what pdms-score --metric epdms does: one score_epdms_batch call per log
    for i, (token, log, _) in enumerate(files):
        logs.setdefault(log, []).append(i)
    passes = []
    for _ in range(args.repeat):
        fresh = [(pickle.loads(pickle.dumps(s)), c) for s, c in scenes]
        start = time.process_time()
        for members in logs.values():
            score_epdms_batch([fresh[i] for i in members])
        passes.append(time.process_time() - start)
    per_log = min(passes) * 1e3 / len(scenes)

    med = statistics.median
    print(f"EPDMS on navsim-world v2.2, {len(files)} tokens, candidate {args.candidate}, CPU ms per token "
          f"(best of {args.repeat}; median over tokens)")
    print(f"  official pdm_score() (mean wall, golden timing)    {official_score:8.2f}")
    print(f"  score_epdms, cold scene                              {med(cold_ms):8.2f}   "
          f"{official_score / med(cold_ms):5.1f}x")
    print(f"  score_epdms, warm scene                              {med(warm_ms):8.2f}   "
          f"{official_score / med(warm_ms):5.1f}x")
    print(f"  score_epdms_batch (cold scenes, EC included), mean   {batch:8.2f}   {official_score / batch:5.1f}x")
    print(f"  score_epdms_batch per log (pdms-score's chunks), mean {per_log:8.2f}   {official_score / per_log:5.1f}x")
    print(f"  official cache load (mean wall, golden timing)       {official_load:8.2f}")
    print(f"  navsim_cache.load_scene (restricted unpickle + conversion) {med(load_ms):8.2f}   "
          f"{official_load / med(load_ms):5.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
