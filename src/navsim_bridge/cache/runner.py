"""Build the scoring caches of a split: parallel over logs, resumable, with a per-token failure report.

* The split's scenes are listed in the parent process, one log at a time (``scenes.index_scenes``; this
  also surfaces corrupt pickles and missing logs before any work starts), and every city map the split uses is loaded once (missing map
  files, layers or columns fail here, not once per token).
* One job per log. A job reads the log's existing cache file, skips the tokens already in it, builds the rest
  and rewrites the file atomically every ``flush_every`` new scenes and at the end; an interrupted run loses
  at most the scenes since the last flush, and a rerun picks up from there.
* A scene that raises is recorded as ``(token, log, "<ErrorType>: message")``; the run goes on. The failures of
  the run are written to ``failures.tsv`` in the cache directory.
* ``workers > 1`` uses a ``multiprocessing`` pool (logs are independent); ``workers = 1`` runs in-process.
"""
from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from pdms.parallel import die_with_parent

from ..paths import DataPaths
from ..scenes import SceneFilter, Split, SplitError, UnknownTokenError, index_scenes, split_windows
from ..logs import load_log
from . import store
from .build import CacheConfig, build_scene_cache
from .mapview import load_road_map


@dataclass
class LogJob:
    log_path: Path
    log_name: str
    tokens: list[str]
    map_name: str


@dataclass
class LogResult:
    log_name: str
    built: int = 0
    skipped: int = 0
    failures: list[tuple[str, str, str]] = field(default_factory=list)
    seconds: float = 0.0  # wall time spent building (not skipping)


@dataclass
class CacheRunSummary:
    cache_dir: Path
    total: int
    built: int
    skipped: int
    failures: list[tuple[str, str, str]]
    seconds: float
    build_seconds: float

    @property
    def scenes_per_second(self) -> float:
        return self.built / self.seconds if self.seconds > 0 and self.built else 0.0

    def line(self) -> str:
        rate = f", {self.scenes_per_second:.2f} scenes/s" if self.built else ""
        return (f"{self.cache_dir}: {self.built} built, {self.skipped} already cached, {len(self.failures)} failed "
                f"of {self.total} scenes in {self.seconds:.1f} s{rate}")


def plan_jobs(split: Split, log_dir: Path, tokens: Iterable[str] | None = None) -> list[LogJob]:
    """One job per log with the split's tokens (optionally restricted to ``tokens``; unknown ones raise).

    Logs are read one at a time (only tokens are kept), so planning a large split needs little memory.
    """
    index = index_scenes(log_dir, split.scene_filter)
    wanted = None if tokens is None else list(dict.fromkeys(tokens))
    if wanted is not None:
        known = {t for entry in index for t in entry.tokens}
        missing = [t for t in wanted if t not in known]
        if missing:
            raise UnknownTokenError(
                f"unknown token {missing[0]!r} for split {split.name}"
                + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
            )
    keep = None if wanted is None else set(wanted)
    jobs = []
    for entry in index:
        selected = [t for t in entry.tokens if keep is None or t in keep]
        if selected:
            jobs.append(LogJob(entry.path, entry.log_name, selected, entry.map_name))
    return jobs


def run_log_job(job: LogJob, maps_root: str, cache_dir: str, scene_filter: SceneFilter,
                config: CacheConfig = CacheConfig(), flush_every: int = 25,
                on_scene: Callable[[], None] | None = None) -> LogResult:
    """Build the missing caches of one log (runs in a worker process)."""
    result = LogResult(job.log_name)
    existing = store.cached_lines(Path(cache_dir), job.log_name)
    todo = [t for t in job.tokens if t not in existing]
    result.skipped = len(job.tokens) - len(todo)
    if not todo:
        return result
    start = time.perf_counter()
    road = load_road_map(maps_root, job.map_name)
    only = dataclasses.replace(scene_filter, max_scenes=None, log_names=None, tokens=tuple(todo))
    windows = {w.token: w for w in split_windows(load_log(job.log_path), only)}
    done: dict[str, str] = dict(existing)  # token -> encoded JSON line
    pending = 0
    for token in todo:
        try:
            done[token] = store.encode(build_scene_cache(windows[token], road, config))
            result.built += 1
            pending += 1
        except Exception as err:  # noqa: BLE001 - a failed scene must not stop the run
            result.failures.append((token, job.log_name, f"{type(err).__name__}: {err}"))
        if pending >= flush_every:
            _flush(cache_dir, job, done)
            pending = 0
        if on_scene is not None:
            on_scene()
    _flush(cache_dir, job, done)
    result.seconds = time.perf_counter() - start
    return result


def _flush(cache_dir: str, job: LogJob, done: dict[str, str]) -> None:
    listed = set(job.tokens)
    order = [t for t in job.tokens if t in done] + [t for t in done if t not in listed]
    store.write_log(Path(cache_dir), job.log_name, [done[t] for t in order])


def _pool_job(args: tuple) -> LogResult:
    return run_log_job(*args)


def build_split_cache(
    split: Split,
    log_dir: Path,
    maps_root: Path,
    cache_dir: Path,
    workers: int = 1,
    tokens: Iterable[str] | None = None,
    config: CacheConfig = CacheConfig(),
    progress: bool = True,
) -> CacheRunSummary:
    """Build (or complete) the caches of ``split`` into ``cache_dir``."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    jobs = plan_jobs(split, Path(log_dir), tokens)
    if not jobs:
        logs = sum(1 for p in Path(log_dir).iterdir() if p.suffix == ".pkl") if Path(log_dir).is_dir() else 0
        raise SplitError(f"split {split.name!r} selects no scenes in {log_dir} ({logs} log file(s) there); "
                         f"nothing to cache")
    for map_name in sorted({job.map_name for job in jobs}):
        load_road_map(maps_root, map_name)  # preflight: map errors are reported once, before any work
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    total = sum(len(job.tokens) for job in jobs)
    results: list[LogResult] = []
    bar = tqdm(total=total, desc=f"caching {split.name}", unit="scene", disable=not progress)
    args = [(job, str(maps_root), str(cache_dir), split.scene_filter, config) for job in jobs]
    if workers <= 1 or len(jobs) <= 1:
        for job_args in args:
            result = run_log_job(*job_args, on_scene=lambda: bar.update(1))
            bar.update(result.skipped)
            results.append(result)
    else:
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
        with ctx.Pool(min(workers, len(jobs)), initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            for result in pool.imap_unordered(_pool_job, args):
                bar.update(result.built + result.skipped + len(result.failures))
                results.append(result)
    bar.close()
    failures = [f for r in results for f in r.failures]
    store.write_failures(cache_dir, failures)
    summary = CacheRunSummary(
        cache_dir=cache_dir,
        total=total,
        built=sum(r.built for r in results),
        skipped=sum(r.skipped for r in results),
        failures=failures,
        seconds=time.perf_counter() - t0,
        build_seconds=sum(r.seconds for r in results),
    )
    store.write_info(cache_dir, {
        "split": split.name,
        "data_split": split.data_split,
        "scenes": total,
        "built": summary.built,
        "already_cached": summary.skipped,
        "failed": len(failures),
        "seconds": round(summary.seconds, 3),
        "workers": workers,
    })
    return summary


def build_caches(paths: DataPaths, split: Split, cache_dir: Path, tokens: Sequence[str], workers: int,
                 progress: bool | None = None, config: CacheConfig = CacheConfig()) -> dict[str, str]:
    """Build the scoring caches of ``tokens`` (those a ``ScoringCache.missing`` found) before a run reads them.

    Returns token -> reason for every scene whose cache could not be built (a run scores it as invalid).
    """
    if Path(cache_dir).exists() and not Path(cache_dir).is_dir():
        raise store.CacheStoreError(f"scoring-cache folder {cache_dir} is not a directory")
    summary = build_split_cache(split, paths.log_dir(split.data_split), paths.require_maps_root(), cache_dir,
                                workers=workers, tokens=list(tokens), config=config, progress=progress is not False)
    if summary.failures:
        token, log_name, error = summary.failures[0]
        print(f"scoring cache: {len(summary.failures)} scene(s) could not be cached (evaluation scores them as "
              f"invalid, training leaves them out), e.g. {token} ({log_name}): {error}")
    return {token: error for token, _, error in summary.failures}
