"""Benchmark of the PDM scorer on the golden set (not a test: it prints figures and ratios).

    python benchmarks/bench_pdms.py [--golden DIR] [--repeat 3] [--json out.json]
    python benchmarks/bench_pdms.py --end-to-end [--repeat 3] [--profile] [--scene-cache]

Reports, on this machine and in this process:

* ms per scene for the reference + 1 candidate: a single scene (cold = a freshly built Scene, so its map and
  observation look-ups are built inside the call; warm = the same Scene again) and amortised over the golden set;
* ms per scene with 8 candidates in one batch, against the naive baseline of scoring those 8 candidates one
  call at a time (what the official scorer does: one trajectory per call);
* scenes/s through ``pdms.parallel`` with 1 and 2 worker processes (pool start-up included);
* where the time goes: cProfile self time attributed to the pdms module that caused it (library calls such as
  numpy or shapely are charged to the pdms function that called them), and the top entries;
* the ratio against the official NAVSIM v1.1 scorer, whose per-token wall times (``time_s`` for ``pdm_score()``,
  ``build_time_s`` for building its objects) were measured on this machine and stored in ``scores.jsonl``.

``--end-to-end`` instead times the whole ``pdms-score`` command, in this process, as a user runs it: the golden
candidates written to a trajectory CSV (long form), the scenario file and that CSV read from disk, every scene
scored, the result CSV, its problems report and run record written. It reports ms per scene (CPU time of this
process and wall time) against the official scorer's call plus its object build, and with ``--profile`` the
cProfile entries of one more run.

Each timing is the best of ``--repeat`` passes (single-scene figures: best per scene, median over scenes), the
pass least disturbed by other processes; all numbers come from one run, so ratios are comparable.
"""

from __future__ import annotations

import argparse
import cProfile
import gzip
import itertools
import json
import math
import os
import pstats
import resource
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

# The scorer is single-threaded by design (parallelism = processes); keep BLAS from spreading one call over
# several cores, which would also make CPU time overstate the work. Must precede the numpy import.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import numpy as np  # noqa: E402

import pdms  # noqa: E402
from pdms.parallel import ScoreItem, score_items  # noqa: E402

DEFAULT_GOLDEN = Path(__file__).resolve().parents[2] / "shared" / "golden" / "pdms-v1.1"
PHASES = {  # pdms module -> phase label
    "interpolation": "interpolation", "tracker": "simulation", "bicycle": "simulation", "rollout": "simulation",
    "geometry": "geometry", "aggregate": "metrics", "metrics": "metrics", "api": "api / batching",
    "scenario": "scene objects", "observation": "geometry", "map_index": "geometry",
}


CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}
_clock = CLOCKS["cpu"]  # set by main(); the worker figures always use wall time


def _timed(fn, *args, **kwargs) -> tuple[float, object]:
    start = _clock()
    value = fn(*args, **kwargs)
    return _clock() - start, value


def _best_pass(fn, repeat: int) -> float:
    """Best of ``repeat`` passes: the pass least disturbed by other processes on a shared machine."""
    return min(_timed(fn)[0] for _ in range(repeat))


def load_golden(folder: Path, limit: int | None = None) -> tuple[list[dict], list, list[dict]]:
    """(raw scenario dicts, pdms scenarios, official score lines), the first ``limit`` of each."""
    from pdms.scenario import scenario_from_dict

    with gzip.open(folder / "scenarios.jsonl.gz", "rt") as handle:
        raw = [json.loads(line) for line in itertools.islice(handle, limit)]
    scenarios = [scenario_from_dict(d) for d in raw]
    with open(folder / "scores.jsonl") as handle:
        official = [json.loads(line) for line in handle]
    return raw, scenarios, official


def perturbed(candidate: np.ndarray, count: int, seed: int) -> np.ndarray:
    """(count, 8, 3): the candidate and count - 1 smooth variations of it (lateral offsets, speed scaling)."""
    rng = np.random.default_rng(seed)
    out = np.repeat(np.asarray(candidate, dtype=np.float64)[None], count, axis=0)
    ramp = np.linspace(1 / 8, 1.0, 8)
    for g in range(1, count):
        out[g, :, 0] *= rng.uniform(0.7, 1.2)
        out[g, :, 1] += rng.uniform(-1.5, 1.5) * ramp
        out[g, :, 2] += rng.uniform(-0.1, 0.1) * ramp
    return out


def bench_single(raw: list[dict], scenarios: list, count: int, repeat: int) -> dict:
    """Single-scene times, reference + 1 candidate, per scene the best of ``repeat`` tries, median over scenes.

    cold: a freshly built Scene each try (its map index and observation tables are built inside the call);
    warm: the same Scene again.
    """
    first_call = None
    cold, warm, build = [], [], []
    for d, item in zip(raw[:count], scenarios[:count]):
        candidates = np.asarray(item.candidate, dtype=np.float64)[None]
        tries = []
        for _ in range(repeat):
            seconds, scene = _timed(pdms.scene_from_dict, d)
            build.append(seconds)
            tries.append(_timed(pdms.score, scene, candidates)[0])
            if first_call is None:
                first_call, tries = tries[0], []
        if tries:
            cold.append(min(tries))
        warm.append(min(_timed(pdms.score, scene, candidates)[0] for _ in range(repeat)))
    return {"first_call_ms": 1e3 * first_call, "cold_ms": 1e3 * statistics.median(cold),
            "warm_ms": 1e3 * statistics.median(warm), "scene_from_dict_ms": 1e3 * statistics.median(build)}


def score_all(scenarios: list, candidates: list[np.ndarray]) -> None:
    for item, cand in zip(scenarios, candidates):
        pdms.score(item.scene, cand)


def score_one_at_a_time(scenarios: list, candidates: list[np.ndarray]) -> None:
    for item, cand in zip(scenarios, candidates):
        for g in range(len(cand)):
            pdms.score(item.scene, cand[g:g + 1])


def bench_amortised(scenarios: list, repeat: int) -> dict:
    n = len(scenarios)
    one = [np.asarray(s.candidate, dtype=np.float64)[None] for s in scenarios]
    eight = [perturbed(s.candidate, 8, seed=i) for i, s in enumerate(scenarios)]
    score_all(scenarios, one)  # warm: look-ups built, as in a long evaluation run
    t_one = _best_pass(lambda: score_all(scenarios, one), repeat)
    t_eight = _best_pass(lambda: score_all(scenarios, eight), repeat)
    t_naive = _best_pass(lambda: score_one_at_a_time(scenarios, eight), max(1, repeat // 2))
    result = {"amortised_1_ms": 1e3 * t_one / n, "amortised_8_ms": 1e3 * t_eight / n,
              "naive_8_ms": 1e3 * t_naive / n}
    batch = getattr(pdms, "score_batch", None)
    if batch is not None:
        scenes = [s.scene for s in scenarios]
        pairs = list(zip(scenes, one))
        result["score_batch_1_ms"] = 1e3 * _best_pass(lambda: batch(pairs), repeat) / n
        pairs8 = list(zip(scenes, eight))
        result["score_batch_8_ms"] = 1e3 * _best_pass(lambda: batch(pairs8), repeat) / n
    return result


def _cpu_with_children() -> float:
    """CPU seconds of this process plus its finished (waited-for) child processes."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def bench_workers(scenarios: list, copies: int, repeat: int) -> dict:
    """scenes/s (wall) through pdms.parallel with 1 and 2 processes, pool start-up included, best of ``repeat``;
    and the CPU time per scene summed over all processes, which shows the parallel overhead independently of
    how busy the machine is."""
    items = [ScoreItem(f"{s.scene.token}#{c}", s.scene, np.asarray(s.candidate, dtype=np.float64)[None])
             for c in range(copies) for s in scenarios]
    out = {}
    for workers in (1, 2):
        best, best_cpu = math.inf, math.inf
        for _ in range(repeat):
            start, start_cpu = time.perf_counter(), _cpu_with_children()
            results = score_items(items, workers=workers)
            seconds, cpu = time.perf_counter() - start, _cpu_with_children() - start_cpu
            assert all(r.error is None for r in results), [r.error for r in results if r.error][:3]
            best, best_cpu = min(best, seconds), min(best_cpu, cpu)
        out[f"workers_{workers}_scenes_per_s"] = len(items) / best
        out[f"workers_{workers}_cpu_ms"] = 1e3 * best_cpu / len(items)
    return out


def _module_of(filename: str) -> str | None:
    path = Path(filename)
    parts = path.parts
    if "pdms" not in parts or path.suffix != ".py":
        return None
    sub = parts[len(parts) - 1 - parts[::-1].index("pdms") + 1:]
    return ".".join(Path(*sub).with_suffix("").parts)


def attribute_profile(stats: pstats.Stats) -> dict[str, float]:
    """Self time per pdms module [s]; time inside other code is charged to its pdms callers (by call share)."""
    table = stats.stats
    memo: dict = {}

    def owners(func, depth: int = 0) -> dict[str, float]:
        if func in memo:
            return memo[func]
        module = _module_of(func[0])
        if module is not None:
            return {module: 1.0}
        callers = table.get(func, (0, 0, 0, 0, {}))[4]
        total = sum(c[3] for c in callers.values())
        if depth > 40 or total <= 0:
            return {"(outside pdms)": 1.0}
        memo[func] = {"(recursive)": 1.0}
        share: dict[str, float] = defaultdict(float)
        for caller, stat in callers.items():
            for owner, fraction in owners(caller, depth + 1).items():
                share[owner] += fraction * stat[3] / total
        memo[func] = dict(share)
        return memo[func]

    seconds: dict[str, float] = defaultdict(float)
    for func, (_, _, tottime, _, _) in table.items():
        for owner, fraction in owners(func).items():
            seconds[owner] += tottime * fraction
    return dict(seconds)


def bench_profile(scenarios: list, top: int) -> dict:
    """cProfile of one pass over the golden set through score_batch (what pdms-score and its workers run)."""
    pairs = [(s.scene, np.asarray(s.candidate, dtype=np.float64)[None]) for s in scenarios]
    profiler = cProfile.Profile()
    profiler.enable()
    pdms.score_batch(pairs)
    profiler.disable()
    stats = pstats.Stats(profiler)
    per_module = attribute_profile(stats)
    total = sum(per_module.values())
    phases: dict[str, float] = defaultdict(float)
    for module, seconds in per_module.items():
        phases[PHASES.get(module.split(".")[0], module)] += seconds
    entries = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
    return {
        "profiled_total_s": total,
        "modules": {m: s / total for m, s in sorted(per_module.items(), key=lambda kv: -kv[1])},
        "phases": {p: s / total for p, s in sorted(phases.items(), key=lambda kv: -kv[1])},
        "top": [(f"{Path(f[0]).name}:{f[1]}({f[2]})", st[1], st[2]) for f, st in entries],
    }


def report(figures: dict, official: dict) -> str:
    f = figures
    ref = official["time_ms"]
    lines = [
        f"pdms benchmark on the golden set ({f['scenes']} scenes, {f['cpus']} CPUs visible, load average "
        f"{f['load']:.1f} at the start, best of {f['repeat']} passes, {f['clock']} time)",
        "",
        f"| measurement | ms / scene ({f['clock']}) | vs official `pdm_score()` (wall) |",
        "| --- | ---: | ---: |",
        f"| official NAVSIM v1.1 `pdm_score()` (scores.jsonl `time_s`, mean) | {ref:.2f} | 1× |",
        f"| official object building (`build_time_s`, mean) | {official['build_ms']:.2f} | |",
        f"| single scene, first call in the process | {f['first_call_ms']:.2f} | {ref / f['first_call_ms']:.1f}× |",
        f"| single scene, cold (fresh Scene: look-ups built in the call) | {f['cold_ms']:.2f} | "
        f"{ref / f['cold_ms']:.1f}× |",
        f"| single scene, cold, plus building the Scene from JSON | {f['cold_ms'] + f['scene_from_dict_ms']:.2f} | "
        f"{(ref + official['build_ms']) / (f['cold_ms'] + f['scene_from_dict_ms']):.1f}× (vs official call + build) |",
        f"| single scene, warm (same Scene again) | {f['warm_ms']:.2f} | {ref / f['warm_ms']:.1f}× |",
        f"| amortised over the golden set, one `score` call per scene (reference + 1 candidate) | "
        f"{f['amortised_1_ms']:.2f} | {ref / f['amortised_1_ms']:.1f}× |",
    ]
    if "score_batch_1_ms" in f:
        lines.append(f"| amortised, `score_batch` (rollouts batched across scenes), reference + 1 candidate | "
                     f"{f['score_batch_1_ms']:.2f} | {ref / f['score_batch_1_ms']:.1f}× |")
    lines.append(f"| reference + 8 candidates, one `score` call per scene | {f['amortised_8_ms']:.2f} | "
                 f"{8 * ref / f['amortised_8_ms']:.1f}× (vs 8 official calls) |")
    if "score_batch_8_ms" in f:
        lines.append(f"| reference + 8 candidates, `score_batch` | {f['score_batch_8_ms']:.2f} | "
                     f"{8 * ref / f['score_batch_8_ms']:.1f}× (vs 8 official calls) |")
    batched = f"batched `score` is {f['naive_8_ms'] / f['amortised_8_ms']:.1f}× faster"
    if "score_batch_8_ms" in f:
        batched += f", `score_batch` {f['naive_8_ms'] / f['score_batch_8_ms']:.1f}×"
    lines += [
        f"| baseline: the same 8 candidates, one `score` call each (official style) | {f['naive_8_ms']:.2f} | "
        f"{batched} |",
        f"| `Scene` from interchange JSON (`scene_from_dict`) | {f['scene_from_dict_ms']:.2f} | "
        f"{official['build_ms'] / f['scene_from_dict_ms']:.1f}× vs official build |",
        "",
        f"workers (pdms.parallel, pool start-up included; wall time, so it depends on how busy the machine is): "
        f"1 → {f['workers_1_scenes_per_s']:.0f} scenes/s, 2 → {f['workers_2_scenes_per_s']:.0f} scenes/s "
        f"({f['workers_2_scenes_per_s'] / f['workers_1_scenes_per_s']:.2f}×); CPU time per scene over all "
        f"processes: {f['workers_1_cpu_ms']:.2f} ms with 1, {f['workers_2_cpu_ms']:.2f} ms with 2",
        "",
        "where the time goes in `score_batch` (share of profiled self time, library calls charged to the calling "
        "pdms module):",
    ]
    lines += [f"  {phase:<28} {share:6.1%}" for phase, share in f["profile"]["phases"].items()]
    lines.append("by module:")
    lines += [f"  {module:<28} {share:6.1%}" for module, share in list(f["profile"]["modules"].items())[:12]]
    lines.append("top cProfile entries (self time, all 300 scenes, profiler overhead included):")
    lines += [f"  {name:<60} {calls:>7} calls {1e3 * tt:8.1f} ms" for name, calls, tt in f["profile"]["top"]]
    return "\n".join(lines)


def bench_end_to_end(golden: Path, scenes: int | None, repeat: int, profile: bool, top: int,
                     workdir: Path, scene_cache: bool = False) -> dict:
    """Best-of-``repeat`` CPU and wall time of ``pdms-score SCENES --trajectories CSV --out OUT`` (in process)."""
    import contextlib
    import io

    from pdms.cli import main as pdms_score
    from pdms.csv_io import write_trajectories

    source = golden / "scenarios.jsonl.gz"
    if scenes is not None:  # a subset: its own scenario file, so that only those scenes are read
        source = workdir / "scenarios.jsonl.gz"
        with gzip.open(golden / "scenarios.jsonl.gz", "rt") as src, gzip.open(source, "wt") as dst:
            dst.writelines(itertools.islice(src, scenes))
    _, scenarios, _ = load_golden(golden, scenes)
    trajectories = workdir / "trajectories.csv"
    write_trajectories(trajectories, {s.token: s.candidate for s in scenarios})
    argv = [str(source), "--trajectories", str(trajectories), "--out", str(workdir / "results.csv"),
            "--no-resume", "--no-progress"]
    if scene_cache:  # the warm-up run below fills the cache, the timed runs read it
        argv += ["--scene-cache", str(workdir / "scene_cache")]

    def once() -> tuple[float, float]:
        start, start_cpu = time.perf_counter(), time.process_time()
        with contextlib.redirect_stdout(io.StringIO()):
            code = pdms_score(argv)
        cpu, wall = time.process_time() - start_cpu, time.perf_counter() - start
        if code != 0:
            raise RuntimeError(f"pdms-score exited with {code}")
        return cpu, wall

    once()  # imports and one-off set-up: not part of a run's per-scene cost
    runs = [once() for _ in range(repeat)]
    n = len(scenarios)
    out = {"scenes": n, "e2e_cpu_ms": 1e3 * min(r[0] for r in runs) / n,
           "e2e_wall_ms": 1e3 * min(r[1] for r in runs) / n, "command": "pdms-score " + " ".join(argv)}
    if profile:
        profiler = cProfile.Profile()
        profiler.enable()
        with contextlib.redirect_stdout(io.StringIO()):
            pdms_score(argv)
        profiler.disable()
        stats = pstats.Stats(profiler)
        by_cum = sorted(stats.stats.items(), key=lambda kv: kv[1][3], reverse=True)[:top]
        by_self = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
        name = lambda f: f"{Path(f[0]).name}:{f[1]}({f[2]})"  # noqa: E731
        out["profile_cumulative"] = [(name(f), st[1], st[3]) for f, st in by_cum]
        out["profile_self"] = [(name(f), st[1], st[2]) for f, st in by_self]
    return out


def report_end_to_end(f: dict, official: dict, load: float, cpus: int) -> str:
    ref = official["time_ms"] + official["build_ms"]
    lines = [
        f"pdms-score end to end on the golden set ({f['scenes']} scenes, {cpus} CPUs visible, load average "
        f"{load:.1f} at the start, best of {f['repeat']} runs, one process"
        f"{', warm --scene-cache' if f.get('scene_cache') else ''})",
        f"  command: {f['command']}",
        "",
        "| measurement | ms / scene | vs official `pdm_score()` + object build |",
        "| --- | ---: | ---: |",
        f"| official NAVSIM v1.1: `pdm_score()` {official['time_ms']:.2f} + build {official['build_ms']:.2f} "
        f"(scores.jsonl, wall) | {ref:.2f} | 1× |",
        f"| `pdms-score`, CPU time of the process | {f['e2e_cpu_ms']:.2f} | {ref / f['e2e_cpu_ms']:.1f}× |",
        f"| `pdms-score`, wall time | {f['e2e_wall_ms']:.2f} | {ref / f['e2e_wall_ms']:.1f}× |",
    ]
    for key, label, col in (("profile_cumulative", "cumulative", "cum"), ("profile_self", "self", "self")):
        if key in f:
            lines.append(f"top cProfile entries by {label} time (one run, profiler overhead included):")
            lines += [f"  {name:<60} {calls:>8} calls {1e3 * t:9.1f} ms {col}" for name, calls, t in f[key]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--golden", type=Path, default=DEFAULT_GOLDEN if DEFAULT_GOLDEN.exists()
                        else Path(os.environ.get("PDMS_GOLDEN_DIR", "shared/golden/pdms-v1.1")), help="golden set folder")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="cpu",
                        help="clock of the in-process timings: this process's CPU time (default; robust on a "
                             "shared machine) or wall time")
    parser.add_argument("--repeat", type=int, default=3, help="passes per timing (the best one counts)")
    parser.add_argument("--scenes", type=int, default=None, help="use only the first N golden scenes (quick check)")
    parser.add_argument("--single", type=int, default=40, help="scenes used for the single-scene figures")
    parser.add_argument("--worker-copies", type=int, default=4, help="golden set copies for the worker test")
    parser.add_argument("--top", type=int, default=12, help="cProfile entries to list")
    parser.add_argument("--json", type=Path, help="also write the figures as JSON")
    parser.add_argument("--end-to-end", action="store_true",
                        help="time the whole pdms-score command (files read and written) instead")
    parser.add_argument("--profile", action="store_true", help="with --end-to-end: cProfile one more run")
    parser.add_argument("--scene-cache", action="store_true",
                        help="with --end-to-end: pass --scene-cache (a folder filled by the warm-up run, so the "
                             "timed runs read the binary scene cache instead of the JSON)")
    args = parser.parse_args(argv)
    global _clock
    _clock = CLOCKS[args.clock]

    if args.end_to_end:
        import tempfile

        with open(args.golden / "scores.jsonl") as handle:
            official_lines = [json.loads(line) for line in itertools.islice(handle, args.scenes)]
        official = {"time_ms": 1e3 * float(np.mean([o["time_s"] for o in official_lines])),
                    "build_ms": 1e3 * float(np.mean([o["build_time_s"] for o in official_lines]))}
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        with tempfile.TemporaryDirectory(prefix="bench_pdms_") as tmp:
            figures = bench_end_to_end(args.golden, args.scenes, args.repeat, args.profile, args.top, Path(tmp),
                                       args.scene_cache)
        figures.update(repeat=args.repeat, load=load, cpus=cpus, scene_cache=args.scene_cache)
        print(report_end_to_end(figures, official, load, cpus))
        if args.json:
            args.json.write_text(json.dumps({"figures": figures, "official": official}, indent=1))
        return 0

    raw, scenarios, official_lines = load_golden(args.golden, args.scenes)
    official = {"time_ms": 1e3 * float(np.mean([o["time_s"] for o in official_lines])),
                "build_ms": 1e3 * float(np.mean([o["build_time_s"] for o in official_lines]))}
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    figures = {"scenes": len(scenarios), "repeat": args.repeat, "cpus": cpus, "load": load, "clock": args.clock}
    figures.update(bench_single(raw, scenarios, args.single, args.repeat))
    figures.update(bench_amortised(scenarios, args.repeat))
    figures.update(bench_workers(scenarios, args.worker_copies, args.repeat))
    figures["profile"] = bench_profile(scenarios, args.top)
    print(report(figures, official))
    if args.json:
        args.json.write_text(json.dumps({"figures": figures, "official": official}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
