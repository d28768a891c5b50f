"""Score many scenes in worker processes, in input order, and keep the results on disk as they come.

The unit of work is one *scene* with all its candidates (:class:`ScoreItem`): the reference and the G
candidates of a scene are simulated together and share the scene's map and observation look-ups, so a scene is
never split across workers. Consecutive scenes form chunks; a chunk is scored by one ``pdms.score_batch`` call,
which also batches the rollouts across its scenes (about 3x less time per scene than one ``pdms.score`` call
each, identical numbers). With the ``fork`` start method (Linux) the workers inherit the items; only index
ranges and result rows cross process boundaries.

A scene whose scoring raises becomes ``valid=False`` rows (NaN metrics, as NAVSIM writes a failed token) and an
error message in :attr:`ItemResult.error` (a failing chunk is rescored scene by scene to find it); one bad scene
never aborts a run.

:func:`pdms.results.result_rows` turns each result into NAVSIM rows; writing them and resuming is
:mod:`pdms.resume`'s job.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from .results import invalid_row, result_rows

ScoreFn = Callable[..., Any]  # score(scene, candidates (G, 8, 3), config=...) -> object with (G,) arrays
BatchFn = Callable[..., Sequence[Any]]  # score_batch([(scene, candidates), ...], config=...) -> one result each


class ScoringAborted(RuntimeError):
    """The worker pool died (e.g. a worker was killed); results so far are kept."""


@dataclass(frozen=True)
class ScoreItem:
    """One scene and the candidates to score against it."""

    token: str  # scene token
    scene: Any  # pdms.Scene
    candidates: np.ndarray  # (G, 8, 3) float64, ego rear-axle frame at t0
    row_tokens: tuple[str, ...] | None = None  # token of each result row; default (token,) or token_g

    def tokens(self) -> tuple[str, ...]:
        if self.row_tokens is not None:
            return self.row_tokens
        count = len(self.candidates)
        return (self.token,) if count == 1 else tuple(f"{self.token}_{g}" for g in range(count))


@dataclass(frozen=True)
class ItemResult:
    """The rows of one scored item (one per candidate) or, when scoring failed, invalid rows and the error."""

    index: int  # position in the input sequence
    token: str
    rows: list[dict]
    error: str | None
    seconds: float  # wall time of the score call in the worker (batched chunk: this scene's equal share)


def _default_score_fn() -> ScoreFn:
    from pdms import score  # imported lazily so that this module works without the scorer core loaded

    return score


def _default_batch_fn() -> BatchFn:
    from pdms import score_batch

    return score_batch


def _error_text(exc: BaseException) -> str:
    frame = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
    where = f" at {Path(frame[0].filename).name}:{frame[0].lineno}" if frame else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _with_config(config: Any) -> dict:
    return {} if config is None else {"config": config}


def score_one(item: ScoreItem, index: int, score_fn: ScoreFn | None = None, config: Any = None) -> ItemResult:
    """Score one item in this process; any exception becomes invalid rows plus the error text."""
    fn = score_fn or _default_score_fn()
    tokens = item.tokens()
    start = time.perf_counter()
    try:
        result = fn(item.scene, np.asarray(item.candidates, dtype=np.float64), **_with_config(config))
        rows, error = result_rows(result, tokens), None
    except Exception as exc:  # a failure of one scene must not end the run
        rows, error = [invalid_row(t) for t in tokens], _error_text(exc)
    return ItemResult(index, item.token, rows, error, time.perf_counter() - start)


def score_chunk(items: Sequence[ScoreItem], first: int, batch_fn: BatchFn | None = None,
                config: Any = None) -> list[ItemResult]:
    """Score consecutive items with one batch call (rollouts batched across scenes).

    If the batch call raises, the chunk is scored again one scene at a time, so that only the scenes that fail
    become invalid rows. ``seconds`` of each result is its share of the batch call. ``first``: index of
    ``items[0]`` in the whole input.
    """
    fn = batch_fn or _default_batch_fn()

    def call(pairs: list, **kwargs) -> Sequence[Any]:
        results = fn(pairs, **kwargs)
        if len(results) != len(pairs):
            raise ValueError(f"batch scorer returned {len(results)} results for {len(pairs)} scenes")
        return results

    def single(scene, candidates, **kwargs):
        return call([(scene, candidates)], **kwargs)[0]

    start = time.perf_counter()
    try:
        results = call([(item.scene, np.asarray(item.candidates, dtype=np.float64)) for item in items],
                       **_with_config(config))
        rows = [result_rows(result, item.tokens()) for result, item in zip(results, items)]
    except Exception:
        return [score_one(item, first + k, single, config) for k, item in enumerate(items)]
    share = (time.perf_counter() - start) / max(1, len(items))
    return [ItemResult(first + k, item.token, r, None, share) for k, (item, r) in enumerate(zip(items, rows))]


ChunkFn = Callable[[Sequence[ScoreItem], int, Any], list[ItemResult]]  # (items, index of items[0], config)


def _score_bounds(items: Sequence[ScoreItem], bounds: tuple[int, int], score_fn: ScoreFn | None,
                  batch_fn: BatchFn | None, config: Any, chunk_fn: ChunkFn | None = None) -> list[ItemResult]:
    start, stop = bounds
    if chunk_fn is not None:
        return chunk_fn(items[start:stop], start, config)
    if score_fn is not None:
        return [score_one(items[i], i, score_fn, config) for i in range(start, stop)]
    return score_chunk(items[start:stop], start, batch_fn, config)


PR_SET_PDEATHSIG = 1  # linux/prctl.h
PARENT_POLL_S = 1.0  # [s] how often a worker checks that its parent is still alive (portable fallback)


def die_with_parent(parent_pid: int, poll_s: float = PARENT_POLL_S) -> None:
    """Make this (worker) process end when the process ``parent_pid`` ends, however it ends (SIGKILL included).

    On Linux the kernel delivers SIGKILL to this process when its parent dies (``prctl(PR_SET_PDEATHSIG)``);
    everywhere, a daemon thread also polls ``os.getppid()`` every ``poll_s`` seconds and exits the process
    once the parent is gone (the process was re-parented). Call it first thing in a worker initializer;
    ``parent_pid`` is the pid of the process that created the pool, read there (if the parent died before
    this call, the process exits at once).
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no usable libc: the watchdog below still works
            pass
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="pdms-parent-watchdog", daemon=True).start()


# Worker-process state, set once per worker by _init_worker.
_WORKER: dict[str, Any] = {}


def _init_worker(items: Sequence[ScoreItem], score_fn: ScoreFn | None, batch_fn: BatchFn | None,
                 config: Any, parent_pid: int | None = None, chunk_fn: ChunkFn | None = None) -> None:
    if parent_pid is not None:  # a killed parent must not leave workers behind
        die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group: let only the parent react (it saves results, ends the workers).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER.update(items=items, score_fn=score_fn, batch_fn=batch_fn, config=config, chunk_fn=chunk_fn)


def _score_range(bounds: tuple[int, int]) -> list[ItemResult]:
    w = _WORKER
    return _score_bounds(w["items"], bounds, w["score_fn"], w["batch_fn"], w["config"], w["chunk_fn"])


def _chunks(count: int, size: int) -> list[tuple[int, int]]:
    return [(start, min(start + size, count)) for start in range(0, count, size)]


def resolve_workers(workers: int) -> int:
    """``workers`` as given, or the number of usable CPUs for 0."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers == 0:
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return workers


def iter_scores(items: Sequence[ScoreItem], *, workers: int = 1, config: Any = None,
                score_fn: ScoreFn | None = None, batch_fn: BatchFn | None = None, chunk_size: int | None = None,
                progress: bool | None = False, chunk_fn: ChunkFn | None = None,
                bounds: Sequence[tuple[int, int]] | None = None) -> Iterator[ItemResult]:
    """Yield one ItemResult per item, in input order, scoring with ``workers`` processes (1 = in this process).

    By default each chunk of consecutive scenes is scored with one ``pdms.score_batch`` call (``batch_fn``
    replaces it); with ``score_fn`` (e.g. ``pdms.score``) every scene is scored by its own call instead; with
    ``chunk_fn(items, first, config) -> [ItemResult]`` a chunk is scored by that function (e.g. EPDMS, whose
    extended comfort pairs the scenes of a chunk). Under the ``spawn`` start method these functions must be
    module-level. ``chunk_size``: scenes per chunk (default ``count // (8 * workers)`` clipped to 1..32);
    ``bounds``: the chunks as (start, stop) index ranges instead, covering the items in order. ``progress``: a
    tqdm bar on stderr (None = only when stderr is a terminal).
    """
    from tqdm import tqdm

    workers = resolve_workers(workers)
    count = len(items)
    if bounds is None:
        if chunk_size is None:
            chunk_size = max(1, min(32, count // max(1, 8 * workers)))
        bounds = _chunks(count, chunk_size)
    else:
        bounds = [(int(a), int(b)) for a, b in bounds]
        stops = [0] + [b for _, b in bounds]
        if any(a != stop or b <= a for (a, b), stop in zip(bounds, stops)) or stops[-1] != count:
            raise ValueError(f"bounds must cover the {count} items in order with non-empty chunks")
    bar = tqdm(total=count, unit="scene", desc="pdms-score", disable=None if progress is None else not progress,
               dynamic_ncols=True)
    try:
        if workers == 1 or len(bounds) <= 1:
            for chunk_bounds in bounds:
                chunk = _score_bounds(items, chunk_bounds, score_fn, batch_fn, config, chunk_fn)
                yield from chunk
                bar.update(len(chunk))
            return
        methods = mp.get_all_start_methods()
        context = mp.get_context("fork" if "fork" in methods else "spawn")
        pool = ProcessPoolExecutor(max_workers=min(workers, len(bounds)), mp_context=context,
                                   initializer=_init_worker,
                                   initargs=(items, score_fn, batch_fn, config, os.getpid(), chunk_fn))
        try:
            # Own futures rather than pool.map: map cancels its futures when abandoned, which races with
            # terminating the workers on Python < 3.12.
            futures = [pool.submit(_score_range, chunk_bounds) for chunk_bounds in bounds]
            for future in futures:
                chunk = future.result()
                yield from chunk
                bar.update(len(chunk))
        except BrokenProcessPool as exc:
            raise ScoringAborted(f"a scoring worker process died ({exc})") from exc
        except BaseException:  # interrupted, or the consumer stopped early: stop the workers now
            _terminate(pool)
            raise
        finally:
            pool.shutdown(wait=True)
    finally:
        bar.close()


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Cancel pending chunks and end the worker processes (ProcessPoolExecutor.terminate_workers, 3.14+)."""
    if hasattr(pool, "terminate_workers"):
        pool.terminate_workers()
        return
    # Older Pythons: end the processes; the pool then marks pending chunks broken and shuts down cleanly.
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()


def score_items(items: Sequence[ScoreItem], **kwargs) -> list[ItemResult]:
    """All results of :func:`iter_scores` as a list (input order)."""
    return list(iter_scores(items, **kwargs))
