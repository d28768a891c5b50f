"""`pdms-eval`: run an agent on a split, score every scene with `pdms`, write NAVSIM's result CSV.

Pipeline (per log, in one process, a pool of worker processes, or Ray actors):

    split -> scene windows of the log -> AgentInput (sensors the agent asks for) ──► agent (batched) ──► (B, 8, 3)
                                     └─► scoring cache (pdms.Scene; built first where missing) ──► pdms.score ──► row

This module is the driver: it plans per-log tasks, runs them on a backend (`eval_workers`: the per-process
`Worker`, a process pool or Ray actors) and keeps the result files. The scoring caches are read by
`cache.reader.ScoringCache` and built by `cache.runner.build_caches`; the rows and the metric names come from
`pdms.results`; incremental writing, run records and resuming from `pdms.resume`; `bev` draws the pictures
that `render_plots` scores.

Outputs in `--out` (default `<exp_root or .>/pdms_eval/<agent>-<split>`, `<agent>-<split>-epdms` for EPDMS):

    scores.csv         NAVSIM v1.1's result CSV (index column, token, valid, 7 metrics, `average` row last), or
                       with --metric epdms NAVSIM v2's one-stage CSV (10 metrics, `average_all_frames` row last)
    trajectories.csv   the agent's poses per token (long form; `pdms-score` can rescore it)
    failures.csv       token, log, stage, error of every token that could not be scored (valid=False rows)
    ec_frames.csv      EPDMS only: what two-frame extended comfort needs of every scored token (see below)
    summary.json       the metric set, means of NC, DAC, TTC, C, EP, PDMS (EPDMS: NC ... EC, EPDMS) and counts
    run.json           what produced the folder (agent, checkpoint, split, metric); a resume must match it
    bev/*.png          BEV pictures (with --plots / --plot-token)

Metric sets: `pdms` (NAVSIM v1.1, the default) scores each token on its own. `epdms` (NAVSIM v2.2's one-stage
EPDMS) needs v2 scenes (a NAVSIM v2.2 metric-cache folder, or the bridge's v2 caches) and pairs tokens of one
log 0.5 s apart for two-frame extended comfort (EC): the workers write each row with EC empty (its score
without EC's weight) and the token's `pdms.epdms_frames.ECFrame`; when every task is done the driver pairs the
scored tokens, computes EC (re-simulating each paired trajectory from its frame) and rewrites `scores.csv`
with EC and the final scores. A resumed run does this over all its rows, so workers and resumes give the
table one uninterrupted run gives; until a run ends, `scores.csv` may hold rows without EC.

Caches: `--cache-dir` is the project's scoring-cache folder (missing caches are built into it; default
`<exp_root>/metric_cache/<split>`, `metric_cache_v2/<split>` for EPDMS) or a folder written by NAVSIM's own
`run_metric_caching.py` (v1.1, or v2.2 for EPDMS), read through `cache.reader.ScoringCache` and never written:
the run scores the split's tokens that the folder holds, as NAVSIM's `run_pdm_score.py` does.

Resuming: rows are kept in memory and the CSVs are rewritten atomically (temporary file + `os.replace`) every
few seconds and at the end, the side files (trajectories, failures) before `scores.csv`. A restarted run keeps
the rows of `scores.csv` that are whole and have their side-file entry (`pdms.resume.read_resume_state`) and
scores the rest, so a kill at any moment loses no finished token and scores none twice. Failed tokens stay failed (their
rows are kept) - delete the folder to retry.

The agent is imported by name only inside the process that runs it (see `agent_registry`), so this module
needs neither torch nor the model package.
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pdms.atomic_files import atomic_write_text
from pdms.csv_io import write_results_csv, write_trajectories
from pdms.epdms import score_epdms
from pdms.epdms_frames import add_extended_comfort_rows, read_ec_frames, write_ec_frames
from pdms.results import EPDMS, PDMS, REPORT_KEYS, TABLES, ResultTable, invalid_row, mean_metrics
from pdms.resume import (IncrementalResults, ResumeError, check_run_identity, read_resume_state,
                         write_failures)
from pdms.scenario import ScenarioError

from .agent_registry import AgentSpec
from .bev import render_bev
from .cache.store import CacheStoreError, check_format
from .cache.build import CacheConfig
from .cache.reader import ScoringCache, ScoringSceneError, check_scoring_scene, check_serves_metric
from .cache.runner import build_caches
from .eval_workers import EvaluationError, LocalPool, LogTask, iter_local, iter_ray, score_trajectory
from .paths import DataPaths, resolve_paths
from .scenes import SceneLoader, load_split

METRIC_SETS = tuple(TABLES)  # "pdms" (NAVSIM v1.1), "epdms" (NAVSIM v2.2 one-stage)
SUMMARY_COLUMNS = {  # metric set -> (short name, result column) of the summary
    "pdms": PDMS.labelled(REPORT_KEYS),  # NC, DAC, TTC, C, EP, PDMS
    "epdms": EPDMS.labelled(),  # NC, DAC, DDC, TLC, EP, TTC, LK, HC, EC, EPDMS
}


@dataclass(frozen=True)
class EvalConfig:
    split: str = "navtest"  # split name (project or NAVSIM scene filter) or a split YAML
    agent: str = "constant_velocity"  # short name, entry point or 'module:Class'
    checkpoint: str | None = None  # passed to the agent as checkpoint_path
    agent_kwargs: Mapping[str, Any] = field(default_factory=dict)  # further constructor arguments
    device: str | None = None  # passed to agents that take a `device` argument ("cpu", "cuda", "cuda:1")
    data_root: str | None = None  # OPENSCENE_DATA_ROOT
    maps_root: str | None = None  # NUPLAN_MAPS_ROOT
    exp_root: str | None = None  # NAVSIM_EXP_ROOT
    metric: str = "pdms"  # "pdms" (NAVSIM v1.1) or "epdms" (NAVSIM v2.2 one-stage EPDMS)
    cache_dir: str | None = None  # scoring caches or a NAVSIM metric-cache folder; default see default_cache_dir
    out: str | None = None  # output folder; default <exp_root or .>/pdms_eval/<agent>-<split>
    workers: int = 1  # local processes (1 = this process)
    ray_address: str | None = None  # Ray cluster address or "auto"; overrides `workers`
    ray_timeout_s: float = 60.0  # [s] to reach the Ray head node before giving up with an error
    gpus: tuple[str, ...] = ()  # local workers: worker k sees only GPU gpus[k % len] (CUDA_VISIBLE_DEVICES)
    gpus_per_worker: float = 0.0  # Ray: GPUs reserved per actor (Ray then sets each actor's CUDA_VISIBLE_DEVICES)
    batch_size: int = 16  # scenes per agent call
    max_scenes: int | None = None  # evaluate at most this many scenes (first ones of the split)
    build_missing_caches: bool = True  # build absent scoring caches before evaluating
    plots: int = 0  # BEV pictures of the K best and K worst tokens
    plot_tokens: tuple[str, ...] = ()  # BEV pictures of these tokens
    flush_interval_s: float = 5.0  # [s] between rewrites of the CSVs
    progress: bool | None = None  # tqdm bar (None = when stderr is a terminal)

    def __post_init__(self) -> None:
        if self.metric not in METRIC_SETS:
            raise EvaluationError(f"metric must be one of {', '.join(METRIC_SETS)}, got {self.metric!r}")
        if self.workers < 1:
            raise EvaluationError(f"workers must be >= 1, got {self.workers}")
        if self.batch_size < 1:
            raise EvaluationError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.plots < 0:
            raise EvaluationError(f"plots must be >= 0, got {self.plots}")
        if not self.ray_timeout_s > 0 or not math.isfinite(self.ray_timeout_s):
            raise EvaluationError(f"ray timeout must be a positive number of seconds, got {self.ray_timeout_s}")
        if self.max_scenes is not None and self.max_scenes < 1:
            raise EvaluationError(f"max_scenes must be >= 1, got {self.max_scenes}")


@dataclass
class EvalResult:
    out_dir: Path
    csv_path: Path
    rows: list[dict]
    summary: dict[str, Any]
    plots: list[Path]
    skipped: int  # tokens found done in an earlier run


# ------------------------------------------------------------------------------------------------ driver


def default_out_dir(cfg: EvalConfig, paths: DataPaths) -> Path:
    base = paths.exp_root if paths.exp_root is not None else Path.cwd()
    agent = cfg.agent.replace(":", "_").replace("/", "_").replace(".", "_")
    split = Path(cfg.split).stem
    suffix = "" if cfg.metric == "pdms" else f"-{cfg.metric}"
    return base / "pdms_eval" / f"{agent}-{split}{suffix}"


def plan_tasks(per_log: Mapping[str, Sequence[str]], done: set[str], chunk: int) -> list[LogTask]:
    """Per-log tasks of the tokens not yet done, each at most `chunk` tokens (so an interruption loses little)."""
    tasks = []
    for log_name, tokens in per_log.items():
        todo = [t for t in tokens if t not in done]
        for i in range(0, len(todo), chunk):
            tasks.append(LogTask(log_name, tuple(todo[i:i + chunk])))
    return tasks


def _run_identity(cfg: EvalConfig, spec: AgentSpec) -> dict[str, Any]:
    identity = {"agent": spec.path, "agent_kwargs": {k: v for k, v in sorted(spec.kwargs.items()) if k != "device"},
                "split": cfg.split, "max_scenes": cfg.max_scenes}
    if cfg.metric != "pdms":  # PDMS folders keep the record of earlier versions, so they still resume
        identity["metric"] = cfg.metric
    return identity


def summarize(rows: Sequence[Mapping], metric: str = "pdms") -> dict[str, Any]:
    """Means of the metrics over the valid rows (NAVSIM's average row), plus counts."""
    means = mean_metrics(rows, TABLES[metric])
    return {
        "metric": metric,
        "scenes": len(rows),
        "valid": int(sum(bool(r["valid"]) for r in rows)),
        **{short: means[col] for short, col in SUMMARY_COLUMNS[metric]},
    }


def format_summary_table(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    """A plain-text table, one line per named summary, metrics in percent (as NAVSIM papers report them).
    Every summary must be of the same metric set."""
    names = list(summaries)
    metrics = {summaries[n].get("metric", "pdms") for n in names} or {"pdms"}
    if len(metrics) > 1:
        raise ValueError(f"summaries of different metric sets ({', '.join(sorted(metrics))}) in one table")
    columns = SUMMARY_COLUMNS[metrics.pop()]
    width = max([len("agent")] + [len(n) for n in names])
    head = f"{'agent':<{width}}  " + "  ".join(f"{s:>6}" for s, _ in columns) + "  scenes"
    lines = [head, "-" * len(head)]
    for name in names:
        s = summaries[name]
        cells = "  ".join(f"{100 * s[k]:6.1f}" if not math.isnan(s[k]) else f"{'nan':>6}" for k, _ in columns)
        lines.append(f"{name:<{width}}  {cells}  {s['valid']}/{s['scenes']}")
    return "\n".join(lines)


def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise EvaluationError(f"--out {out} exists and is not a directory")


def evaluate(cfg: EvalConfig, pool: LocalPool | None = None) -> EvalResult:
    """Run the whole evaluation described by `cfg` (resuming in `out` if it holds an unfinished run).

    `pool`: worker processes shared with other evaluations (`eval_workers.LocalPool`), which then run the agent
    instead of `cfg.workers` processes of this evaluation's own; ignored with `cfg.ray_address`."""
    from tqdm import tqdm

    paths = resolve_paths(cfg.data_root, cfg.maps_root, cfg.exp_root)
    split = load_split(cfg.split, paths.data_root, paths.devkit_root)
    if cfg.max_scenes is not None:
        split = replace(split, scene_filter=replace(split.scene_filter, max_scenes=cfg.max_scenes))
    spec = AgentSpec.from_name(cfg.agent, checkpoint=cfg.checkpoint, device=cfg.device, **dict(cfg.agent_kwargs))
    out = Path(cfg.out) if cfg.out else default_out_dir(cfg, paths)
    _check_out_dir(out)
    table = TABLES[cfg.metric]
    cache_dir = Path(cfg.cache_dir) if cfg.cache_dir else paths.default_cache_dir(split.name, cfg.metric)
    reader = ScoringCache(cache_dir, strict=not cfg.build_missing_caches)
    if not reader.is_navsim:
        try:
            check_format(cache_dir, cfg.metric)  # a v1 folder is never read, or added to, as v2
        except CacheStoreError as err:
            raise EvaluationError(str(err)) from None

    per_log = SceneLoader(paths.log_dir(split.data_split), split.scene_filter).get_tokens_list_per_log()
    if not any(per_log.values()):
        raise EvaluationError(f"split {split.name!r} selects no scenes")
    if reader.is_navsim:
        per_log = navsim_tokens(reader, per_log, split.name)
    order = [t for tokens in per_log.values() for t in tokens]
    csv_path, traj_path, fail_path = out / "scores.csv", out / "trajectories.csv", out / "failures.csv"
    frames_path = out / "ec_frames.csv"
    try:
        check_run_identity(out, _run_identity(cfg, spec))
        frames = read_ec_frames(frames_path) if cfg.metric == "epdms" else {}
        resume = read_resume_state(csv_path, traj_path, fail_path, set(order), table,
                                   valid_needs=set(frames) if cfg.metric == "epdms" else None)
    except ResumeError as err:
        raise EvaluationError(str(err)) from None
    if resume.dropped:
        print(f"pdms-eval: {len(resume.dropped)} row(s) of {csv_path} are torn or lack their trajectory/failure "
              f"entry (e.g. {resume.dropped[0]}); they are scored again", file=sys.stderr)
    done = {r["token"] for r in resume.rows}
    todo = {log: [t for t in tokens if t not in done] for log, tokens in per_log.items()}
    todo = {log: tokens for log, tokens in todo.items() if tokens}

    missing = reader.missing(todo)
    cache_failures: dict[str, str] = {}
    if missing:
        if not cfg.build_missing_caches:
            raise EvaluationError(f"{len(missing)} scoring caches missing in {cache_dir} (e.g. {missing[0]}); "
                                  f"build them with: navsim-bridge cache --split {cfg.split}")
        cache_failures = build_caches(paths, split, cache_dir, missing, workers=cfg.workers, progress=cfg.progress,
                                      config=CacheConfig(metric=cfg.metric))
    check_metric_fits(ScoringCache(cache_dir, log_capacity=1), todo, cache_failures, cfg.metric)

    trajectories = resume.trajectories
    failures = resume.failures
    frames = {t: f for t, f in frames.items() if t in trajectories}
    log_of = {t: log for log, tokens in per_log.items() for t in tokens}
    failed_rows = []
    for token, reason in cache_failures.items():  # scored invalid here, with the caching error as the reason
        failed_rows.append(invalid_row(token, table))
        failures.append({"token": token, "log_name": log_of.get(token, ""), "stage": "cache", "error": reason})

    def write_side_files() -> None:
        write_trajectories(traj_path, trajectories)
        write_failures(fail_path, failures)
        if cfg.metric == "epdms":
            write_ec_frames(frames_path, frames)

    # side files first: a resume trusts scores.csv only where they agree with it (see pdms.resume)
    store = IncrementalResults(csv_path, order, resume.rows, cfg.flush_interval_s, before_flush=write_side_files,
                               table=table)
    if failed_rows:
        store.add(failed_rows)
    skip = done | set(cache_failures)
    tasks = plan_tasks(per_log, skip, chunk=4 * cfg.batch_size)
    make_worker = (spec, split, paths, cache_dir, cfg.batch_size, cfg.metric)
    if cfg.ray_address:
        backend = iter_ray(tasks, make_worker, cfg.ray_address, cfg.workers, cfg.gpus_per_worker, cfg.ray_timeout_s)
    elif pool is not None:
        backend = pool.run(tasks, make_worker)
    else:
        backend = iter_local(tasks, make_worker, cfg.workers, cfg.gpus)
    bar = tqdm(total=len(order), initial=len(skip), unit="scene", desc=f"pdms-eval {split.name}",
               disable=None if cfg.progress is None else not cfg.progress, dynamic_ncols=True)
    try:
        for result in backend:
            trajectories.update(result.trajectories)
            failures.extend(result.failures)
            frames.update(result.frames)
            store.add(result.rows)
            bar.update(len(result.rows))
    finally:
        bar.close()
        store.flush()
    rows = store.rows()
    if cfg.metric == "epdms":  # EC pairs tokens across tasks and runs: computed once every row is there
        try:
            rows = add_extended_comfort_rows(rows, frames, trajectories)
        except ScenarioError as err:
            raise EvaluationError(str(err)) from None
        write_results_csv(csv_path, rows, table)
    summary = summarize(rows, cfg.metric)
    summary_path = out / "summary.json"
    atomic_write_text(summary_path, json.dumps({"agent": spec.path, "split": split.name, **summary}, indent=2) + "\n")
    plots = []
    if cfg.plots or cfg.plot_tokens:
        plots = render_plots(out / "bev", rows, trajectories, ScoringCache(cache_dir, log_capacity=1), per_log,
                             cfg.plots, cfg.plot_tokens, title=f"{cfg.agent} on {split.name}", table=table)
    return EvalResult(out, csv_path, rows, summary, plots, skipped=len(done))


def navsim_tokens(reader: ScoringCache, per_log: Mapping[str, Sequence[str]], split_name: str
                  ) -> dict[str, list[str]]:
    """The split's tokens that a NAVSIM metric-cache folder holds (NAVSIM's ``run_pdm_score.py`` scores the
    intersection of the scene loader's and the metric-cache loader's tokens); the others are named on stderr."""
    have = reader.navsim_files()
    kept = {log: [t for t in tokens if t in have] for log, tokens in per_log.items()}
    kept = {log: tokens for log, tokens in kept.items() if tokens}
    absent = [t for tokens in per_log.values() for t in tokens if t not in have]
    if not kept:
        raise EvaluationError(f"the NAVSIM metric-cache folder {reader.cache_dir} holds none of the "
                              f"{len(absent)} tokens of split {split_name!r}")
    if absent:
        print(f"pdms-eval: {len(absent)} token(s) of split {split_name!r} have no metric cache in "
              f"{reader.cache_dir} (e.g. {absent[0]}); they are not scored", file=sys.stderr)
    return kept


def check_metric_fits(reader: ScoringCache, todo: Mapping[str, Sequence[str]], failed: Mapping[str, str],
                      metric: str) -> None:
    """EvaluationError unless the first cache to score serves ``metric`` (``cache.reader.check_serves_metric``)."""
    for log_name, tokens in todo.items():
        token = next((t for t in tokens if t not in failed), None)
        if token is None:
            continue
        try:
            check_serves_metric(reader, token, metric, log_name)
        except ScoringSceneError as err:
            raise EvaluationError(f"--metric {metric}: {err}") from None
        except ValueError:  # MissingCacheError, an unreadable cache, ...: the worker reports this token's problem
            pass
        return


# ------------------------------------------------------------------------------------------------ pictures


def pick_plot_tokens(rows: Sequence[Mapping], k: int, chosen: Sequence[str] = ()) -> list[tuple[str, str]]:
    """(token, label) pairs: the chosen tokens, then the k best and the k worst valid tokens by score."""
    picked: dict[str, str] = {t: "chosen" for t in chosen}
    valid = [r for r in rows if r["valid"] and not math.isnan(r["score"])]
    ranked = sorted(valid, key=lambda r: (r["score"], r["token"]))
    for label, group in (("worst", ranked[:k]), ("best", ranked[::-1][:k])):
        for r in group:
            picked.setdefault(r["token"], label)
    return list(picked.items())


def render_plots(folder: Path, rows: Sequence[Mapping], trajectories: Mapping[str, np.ndarray], cache: ScoringCache,
                 per_log: Mapping[str, Sequence[str]], k: int, chosen: Sequence[str], title: str,
                 table: ResultTable = PDMS) -> list[Path]:
    """BEV pictures of the chosen, best and worst tokens, each re-scored with details from its saved trajectory
    (the simulated states are drawn; the scores are the rows', EC included for EPDMS)."""
    log_of = {t: log for log, tokens in per_log.items() for t in tokens}
    unknown = [t for t in chosen if t not in log_of]
    if unknown:
        raise EvaluationError(f"--plot-token {unknown[0]} is not a token of this split")
    by_token = {r["token"]: r for r in rows}
    written = []
    for rank, (token, label) in enumerate(pick_plot_tokens(rows, k, chosen)):
        if token not in trajectories:
            continue  # failed token: nothing to draw
        scenario = cache.scenario(token, log_of[token])
        scene = check_scoring_scene(cache.scene(token, log_of[token]))
        poses = np.asarray(trajectories[token], dtype=np.float64)
        row = by_token[token]
        scores = {key: row[column] for key, column in zip(table.keys, table.metric_columns)}
        if table is EPDMS:
            simulated = score_epdms(scene, poses[None]).candidate_states[0]
        else:
            result = score_trajectory(scene, poses, details=True)
            simulated = result.details.sim_states[-1] if result.details is not None else None  # candidate = last
        path = folder / f"{rank:02d}_{label}_{token}.png"
        render_bev(path, scenario, poses, simulated, scores, title=f"{title} · {label} · {token}", table=table)
        written.append(path)
    return written
