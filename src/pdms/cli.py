"""``pdms-score``: score trajectories offline against stored scenes and write NAVSIM's result CSV.

Input problems are never dropped silently and never scored as 0:

* a scene with no trajectory, or whose trajectory was rejected (NaN, non-numeric, wrong number of poses, a
  duplicate step/token), gets a ``valid=False`` row with NaN metrics — it stays in the scene count, and the
  NaN metrics are skipped by the average row, as NAVSIM does for a failed token;
* a scene whose scoring raises gets the same kind of row;
* a trajectory for a token that is not among the scenes gets no row (there is nothing to score it against);
* every one of these is listed in the problems report ``<out>.problems.csv`` (token, kind, message), counted in
  the summary, and the first few are printed to stderr.

Exit status: 0 when the run completed (even with invalid rows), 1 with ``--strict`` if there was any problem,
2 for unusable input (one line on stderr, no traceback), 130 when interrupted (the results so far are on disk).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import importlib
import io
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from pdms import epdms_cli
from pdms.config import EPDMSConfig, PDMSConfig
from pdms.atomic_files import atomic_write_text
from pdms.csv_io import AVERAGE_TOKEN, TrajectoryCSVError, TrajectorySet, read_results_csv, read_trajectories
from pdms.parallel import ScoreItem, ScoringAborted, iter_scores, resolve_workers
from pdms.results import EPDMS, PDMS, invalid_row, mean_metrics
from pdms.scenario import ScenarioError
from pdms.scene_cache import load_scenarios_cached
from pdms.resume import (IncrementalResults, ResumeError, check_resume, fingerprint, run_record_path,
                         write_fingerprint)

PROBLEM_KINDS = {
    "unknown_token": "trajectory for an unknown token (no row)",
    "unnamed_row": "trajectory row without a token (no row)",
    "missing_trajectory": "scene without a trajectory (invalid row)",
    "invalid_trajectory": "rejected trajectory (invalid row)",
    "scoring_error": "scoring raised (invalid row)",
}
CONFIG_ALIASES = {"ep_weight": "progress_weight", "dd_weight": "driving_direction_weight"}
SUMMARY_METRICS = PDMS.labelled(("nc", "dac", "ddc", "ttc", "comfort", "ep", "score"))  # (label, result column)


class CLIError(Exception):
    """Unusable input or arguments: reported as one line, exit status 2."""


@dataclass(frozen=True)
class Problem:
    token: str | None
    kind: str  # a key of PROBLEM_KINDS
    message: str

    def __str__(self) -> str:
        return f"{self.kind}: {self.message}"


@dataclass
class Plan:
    """What a run will do: the items to score, the invalid rows decided up front, and the problems found."""

    order: list[str]  # scene tokens in input order
    items: list[ScoreItem]
    invalid_rows: list[dict]
    problems: list[Problem]


# ----------------------------------------------------------------------------------------------- input


def load_loader(spec: str) -> Callable[[str], Sequence[Any]]:
    """Resolve ``module:function`` (or ``module.function``) to the scene loader callable."""
    module_name, sep, attr = spec.partition(":")
    if not sep:
        module_name, _, attr = spec.rpartition(".")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError, ValueError) as exc:
        raise CLIError(f"--loader {spec}: cannot import ({exc})") from exc


DEFAULT_LOADER = "pdms:load_scenarios"


def scene_loader(args: argparse.Namespace) -> Callable[[str], Sequence[Any]]:
    """The ``--loader`` callable, or with ``--scene-cache DIR`` the default loader through that cache."""
    if args.scene_cache is None:
        return load_loader(args.loader)
    if args.loader != DEFAULT_LOADER:
        raise CLIError(f"--scene-cache works with the default loader ({DEFAULT_LOADER}), not --loader {args.loader}")
    folder = Path(args.scene_cache)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"--scene-cache {folder}: cannot create the folder ({exc.strerror or exc})") from None
    if not os.access(folder, os.W_OK):
        raise CLIError(f"--scene-cache {folder}: the folder is not writable")
    return functools.partial(load_scenarios_cached, cache_dir=folder)


def scenario_token(scenario: Any) -> str:
    token = getattr(scenario, "token", None)
    if token is None:
        token = getattr(getattr(scenario, "scene", None), "token", None)
    if not isinstance(token, str):
        raise CLIError(f"scene loader returned an item without a string token: {type(scenario).__name__}")
    return token


def load_scenes(paths: Sequence[str], loader: Callable[[str], Sequence[Any]]) -> list[tuple[str, Any]]:
    """(token, scenario) for every scenario of every path, in order; duplicate tokens are an error."""
    scenes: list[tuple[str, Any]] = []
    where: dict[str, str] = {}
    for path in paths:
        if not Path(path).exists():
            raise CLIError(f"{path}: no such file or directory")
        try:
            scenarios = list(loader(path))
        except (ValueError, OSError, KeyError, TypeError) as exc:
            text = str(exc)
            raise CLIError(text if str(Path(path)) in text else f"{path}: cannot load scenes ({text})") from exc
        except RecursionError:
            raise CLIError(f"{path}: cannot load scenes (nested too deeply)") from None
        except Exception as exc:  # a custom --loader may raise anything: still one line, no traceback
            raise CLIError(f"{path}: the scene loader raised {type(exc).__name__}: {exc}") from exc
        for scenario in scenarios:
            token = scenario_token(scenario)
            if token == AVERAGE_TOKEN:
                raise CLIError(f"{path}: token {AVERAGE_TOKEN!r} is reserved for the result file's mean row")
            if token in where:
                raise CLIError(f"{path}: token {token} appears twice (also in {where[token]})")
            where[token] = path
            scenes.append((token, scenario))
    if not scenes:
        raise CLIError(f"no scenes found in {', '.join(paths)}")
    return scenes


def plan_run(scenes: Sequence[tuple[str, Any]], trajectories: TrajectorySet | None) -> Plan:
    """Match scenes with trajectories (from the CSV, or each scenario's stored candidate when None)."""
    order = [token for token, _ in scenes]
    items, invalid, problems = [], [], []
    known = set(order)
    for token, scenario in scenes:
        if trajectories is None:
            poses = getattr(scenario, "candidate", None)
            missing = "the scenario has no stored candidate"
        else:
            poses = trajectories.trajectories.get(token)
            missing = f"no trajectory in {Path(trajectories.path).name}"
        found = [] if poses is None else [np.asarray(poses, dtype=np.float64)]
        if found and found[0].shape == (8, 3):
            items.append(ScoreItem(token, getattr(scenario, "scene", scenario), found[0][None]))
            continue
        invalid.append(invalid_row(token))
        rejected = trajectories.problems_of(token) if trajectories is not None else []
        if found:  # only a custom loader can hand over a stored candidate of another shape
            rejected = [f"token {token}: stored candidate has shape {found[0].shape}, expected (8, 3)"]
        if rejected:
            problems.extend(Problem(token, "invalid_trajectory", str(p)) for p in rejected)
        else:
            problems.append(Problem(token, "missing_trajectory", f"token {token}: {missing}"))
    if trajectories is not None:
        unknown: dict[str, None] = {}
        for token in list(trajectories.trajectories) + trajectories.rejected_tokens:
            if token not in known:
                unknown.setdefault(token)
        problems.extend(Problem(t, "unknown_token", f"token {t}: trajectory given, but no such scene")
                        for t in unknown)
        problems.extend(Problem(None, "unnamed_row", str(p)) for p in trajectories.problems if p.token is None)
    return Plan(order, items, invalid, problems)


def build_config(args: argparse.Namespace, config_cls: Any = None) -> Any:
    """PDMSConfig (or ``config_cls``, e.g. EPDMSConfig) with the command-line overrides, or None for defaults."""
    overrides = dict(_parse_set(s) for s in args.set)
    if args.ep_weight is not None:
        overrides["progress_weight"] = str(args.ep_weight)
    if not overrides:
        return None
    if config_cls is None:
        config_cls = PDMSConfig
    defaults = config_cls()
    values = {f.name: getattr(defaults, f.name) for f in dataclasses.fields(config_cls)}
    scalars = {name: type(v) for name, v in values.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    typed: dict[str, Any] = {}
    for name, text in overrides.items():
        name = CONFIG_ALIASES.get(name, name)
        if name not in scalars:
            raise CLIError(f"--set {name}: not a numeric {config_cls.__name__} field; "
                           f"known: {', '.join(sorted(scalars))}")
        try:
            value = float(text) if scalars[name] is float else int(text)
        except ValueError as exc:
            raise CLIError(f"--set {name}={text}: expected {scalars[name].__name__}") from exc
        typed[name] = value
    try:
        return dataclasses.replace(defaults, **typed)
    except (TypeError, ValueError) as exc:
        raise CLIError(f"invalid scorer configuration: {exc}") from exc


def _parse_set(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip():
        raise CLIError(f"--set {text}: expected NAME=VALUE")
    return name.strip().replace("-", "_"), value.strip()


# ----------------------------------------------------------------------------------------------- output


def problems_path(out: Path) -> Path:
    return out.with_name(out.stem + ".problems.csv")


def write_problems(path: Path, problems: Sequence[Problem]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["token", "kind", "message"])
    for p in problems:
        writer.writerow(["" if p.token is None else p.token, p.kind, p.message])
    atomic_write_text(path, buffer.getvalue())


def read_problems(path: Path) -> list[Problem]:
    if not path.is_file():
        return []
    with open(path, encoding="utf-8", newline="") as handle:
        return [Problem(r["token"] or None, r["kind"], r["message"]) for r in csv.DictReader(handle)]


def format_summary(rows: Sequence[dict], problems: Sequence[Problem], seconds: float, scored_now: int,
                   workers: int) -> str:
    """The table printed at the end of a run."""
    valid = [r for r in rows if r["valid"]]
    means = mean_metrics(rows)
    rate = f"{scored_now / seconds:.1f} scenes/s, " if seconds > 0 and scored_now else ""
    lines = [f"pdms-score: {len(rows)} rows ({len(valid)} valid, {len(rows) - len(valid)} invalid); "
             f"{scored_now} scenes scored in this run in {seconds:.1f} s "
             f"({rate}{workers} worker{'s' if workers != 1 else ''})",
             f"  {'metric':<6} {'mean':>8}   (over valid rows; NAVSIM's average row)"]
    lines += [f"  {label:<6} {_fmt(means[column]):>8}" for label, column in SUMMARY_METRICS]
    counts = {kind: sum(1 for p in problems if p.kind == kind) for kind in PROBLEM_KINDS}
    invalid_tokens = {kind: len({p.token for p in problems if p.kind == kind}) for kind in PROBLEM_KINDS}
    lines.append("  problems:")
    for kind, text in PROBLEM_KINDS.items():
        tokens = invalid_tokens[kind] if kind not in ("unnamed_row",) else counts[kind]
        lines.append(f"    {text:<45} {tokens:>6}")
    return "\n".join(lines)


def _fmt(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.4f}"


def _print_problems(problems: Sequence[Problem], limit: int, path: Path) -> None:
    for p in problems[:limit]:
        print(f"pdms-score: {p}", file=sys.stderr)
    if len(problems) > limit:
        print(f"pdms-score: ... and {len(problems) - limit} more problems, see {path}", file=sys.stderr)


# ----------------------------------------------------------------------------------------------- main


EPILOG = """\
trajectory CSV (--trajectories): one 8-pose trajectory per token in the ego rear-axle frame at t0
(x forward, y left, heading relative to the ego heading, pose k at t = 0.5*k s), either
  long form  token,step,x,y,heading                        (8 rows per token, step 1..8)
  wide form  token,x1,y1,heading1,...,x8,y8,heading8       (1 row per token)
An unnamed leading index column (pandas to_csv) is ignored; .csv.gz is accepted.

output: OUT is NAVSIM v1.1's result CSV (index column; token, valid, no_at_fault_collisions,
drivable_area_compliance, ego_progress, time_to_collision_within_bound, comfort,
driving_direction_compliance, score; last row 'average'). With --metric epdms it is NAVSIM v2's one-stage
CSV (token, valid, no_at_fault_collisions, drivable_area_compliance, driving_direction_compliance,
traffic_light_compliance, ego_progress, time_to_collision_within_bound, lane_keeping, history_comfort,
two_frame_extended_comfort, score; last row 'average_all_frames'). Scenes that could not be scored are
valid=False rows with empty metrics; every problem is listed in a report next to OUT (results.csv ->
results.problems.csv), and OUT.run (results.csv.run) records the inputs so that an interrupted run can be
resumed.

examples:
  pdms-score golden/scenarios.jsonl.gz --out golden_scores.csv
  pdms-score caches/ --trajectories my_agent.csv --out my_agent_scores.csv --workers 8
  pdms-score caches/ --trajectories my_agent.csv --out reward_scores.csv --no-resume --ep-weight 10
  pdms-score navsim_exp/metric_cache/ --trajectories my_agent.csv --metric epdms --out epdms.csv
  python -m pdms scenes.jsonl --trajectories traj.csv --strict
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pdms-score", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description="Score 8-pose trajectories with the NAVSIM v1.1 PDM score or NAVSIM v2.2's extended score\n"
                    "(EPDMS), on interchange files or NAVSIM's own metric-cache folders (no nuplan needed).")
    parser.add_argument("scenes", nargs="+", metavar="SCENES",
                        help="scene files or directories: anything the scene loader accepts (by default "
                             "pdms.load_scenarios: .json, .jsonl, .jsonl.gz interchange files and folders of them, "
                             "and folders written by NAVSIM's run_metric_caching.py, v1.1 or v2.2)")
    parser.add_argument("--metric", choices=("pdms", "epdms"), default="pdms",
                        help="pdms: NAVSIM v1.1 PDM score (default); epdms: NAVSIM v2.2 extended score with "
                             "NAVSIM v2's one-stage CSV (needs v2 scenes: a v2.2 metric cache or format_version 2 "
                             "files; the tokens of one log are scored together, for extended comfort)")
    parser.add_argument("--trajectories", "-t", metavar="FILE.csv",
                        help="trajectory CSV (long or wide form, see below); without it, the candidate stored "
                             "in each scenario is scored")
    parser.add_argument("--out", "-o", default="results.csv", metavar="FILE.csv",
                        help="result CSV in NAVSIM's format (default: %(default)s); rewritten atomically every "
                             "--flush-every seconds while scoring")
    parser.add_argument("--workers", "-j", type=int, default=1, metavar="N",
                        help="worker processes (default: %(default)s = score in this process; 0 = one per CPU)")
    parser.add_argument("--chunk-size", type=int, default=None, metavar="K",
                        help="scenes per task sent to a worker (default: chosen from the scene count; with "
                             "--metric epdms a task is always one log)")
    resume = parser.add_mutually_exclusive_group()
    resume.add_argument("--resume", dest="resume", action="store_true", default=None,
                        help="keep the rows already in OUT and score only the missing tokens, even if OUT's "
                             ".run record is absent or names other inputs")
    resume.add_argument("--no-resume", dest="resume", action="store_false",
                        help="ignore an existing OUT and score everything again. Default: resume when OUT "
                             "exists and its .run record names the same inputs, otherwise stop and ask")
    parser.add_argument("--ep-weight", type=float, default=None, metavar="W",
                        help="weight of ego progress in the weighted average (NAVSIM v1.1: 5; an RL reward "
                             "may use 10)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a numeric PDMSConfig field (repeatable), e.g. --set ttc_weight=5 or "
                             "--set static_collision_score=0.5")
    parser.add_argument("--loader", default=DEFAULT_LOADER, metavar="MODULE:FUNC",
                        help="callable that turns one SCENES path into scenarios with .scene, .candidate and a "
                             "token (default: %(default)s); lets other cache formats plug in")
    parser.add_argument("--scene-cache", metavar="DIR", default=None,
                        help="keep parsed interchange files as binary .npz entries in DIR (named by the SHA-256 "
                             "of each file's bytes; no pickle) and read them from there next time: the same "
                             "scenes, several times faster to load (default loader only)")
    parser.add_argument("--flush-every", type=float, default=5.0, metavar="SECONDS",
                        help="how often OUT is rewritten while scoring (default: %(default)s)")
    parser.add_argument("--strict", action="store_true",
                        help="exit with status 1 if any problem was found (invalid rows, unknown tokens)")
    parser.add_argument("--progress", dest="progress", action="store_true", default=None,
                        help="always show the progress bar (default: only when stderr is a terminal)")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="never show it")
    parser.add_argument("--show-problems", type=int, default=10, metavar="N",
                        help="print at most N problems to stderr (default: %(default)s; all are in the report)")
    return parser


def check_paths(args: argparse.Namespace, out: Path) -> None:
    """Refuse outputs that are folders or that would overwrite an input."""
    written = (out, problems_path(out), run_record_path(out))
    if out.is_dir():
        raise CLIError(f"--out {out} is a directory; give a file name such as {out / 'results.csv'}")
    targets = {p.resolve(): p for p in written}
    if args.trajectories:
        trajectories = Path(args.trajectories)
        if trajectories.is_dir():
            raise CLIError(f"--trajectories {trajectories} is a directory, expected a .csv or .csv.gz file")
        if trajectories.resolve() in targets:
            raise CLIError(f"--out {out} would overwrite the trajectory file {args.trajectories}")
    for scene in args.scenes:
        if Path(scene).resolve() in targets:
            raise CLIError(f"--out {out} would overwrite the scene file {scene}")


def run(args: argparse.Namespace) -> int:
    epdms = args.metric == "epdms"
    table = EPDMS if epdms else PDMS
    out = Path(args.out)
    report = problems_path(out)
    if args.workers < 0:
        raise CLIError(f"--workers must be >= 0, got {args.workers}")
    workers = resolve_workers(args.workers)
    check_paths(args, out)
    if args.chunk_size is not None and args.chunk_size < 1:
        raise CLIError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    if not (math.isfinite(args.flush_every) and args.flush_every >= 0):
        raise CLIError(f"--flush-every must be a finite number of seconds >= 0, got {args.flush_every}")
    if args.show_problems < 0:
        raise CLIError(f"--show-problems must be >= 0, got {args.show_problems}")
    config = (build_config(args, EPDMSConfig) or EPDMSConfig()) if epdms else build_config(args)
    trajectories = read_trajectories(args.trajectories) if args.trajectories else None
    scenes = load_scenes(args.scenes, scene_loader(args))
    plan = plan_run(scenes, trajectories)
    if epdms:
        refused = epdms_cli.check_v2(plan.items)
        if refused:
            raise CLIError(refused)
    else:
        v2 = [token for token, scenario in scenes
              if getattr(getattr(scenario, "scene", scenario), "v2", None) is not None]
        if v2:
            raise CLIError(f"{len(v2)} scene(s) are NAVSIM v2 scenes (e.g. {v2[0]}, a v2.2 metric cache or "
                           "format_version 2): score them with --metric epdms")

    stamp = fingerprint(args.scenes, plan.order, args.trajectories, config, args.loader)
    existing = []
    if check_resume(out, stamp, args.resume):
        try:
            existing = read_results_csv(out, table)
        except TrajectoryCSVError as exc:
            raise CLIError(f"cannot resume: {exc}; repair or remove it, or pass --no-resume to score all again"
                           ) from None
        print(f"pdms-score: resuming {out}: keeping {len(existing)} rows (--no-resume to score all again)",
              file=sys.stderr)
    done = {row["token"] for row in existing}
    old_problems = [p for p in read_problems(report) if p.kind == "scoring_error" and p.token in done]
    problems = list(dict.fromkeys(old_problems + plan.problems))
    if epdms:  # whole logs (EC pairs tokens of one log), one chunk each; finished tokens' rows are kept
        items, bounds = epdms_cli.log_chunks(plan.items, done)
        scoring = dict(chunk_fn=epdms_cli.score_epdms_chunk, bounds=bounds)
    else:
        items = [item for item in plan.items if not done.intersection(item.tokens())]
        scoring = dict(chunk_size=args.chunk_size)
    rank = {token: i for i, token in enumerate(plan.order)}

    def write_report() -> None:
        ordered = sorted(problems, key=lambda p: rank.get(p.token, len(rank)))  # scene order, stable
        write_problems(report, ordered)

    results = IncrementalResults(out, plan.order, existing, args.flush_every, on_flush=write_report,
                                 table=table)
    results.add([invalid_row(row["token"], table) for row in plan.invalid_rows if row["token"] not in done])
    write_fingerprint(out, stamp)

    start = time.perf_counter()
    interrupted = False
    scored_now = 0
    try:
        for result in iter_scores(items, workers=workers, config=config, progress=args.progress, **scoring):
            rows = [row for row in result.rows if row["token"] not in done]
            if not rows:  # a finished token of a log scored again for its successors' EC
                continue
            if result.error is not None:
                problems.append(Problem(result.token, "scoring_error", f"token {result.token}: {result.error}"))
            results.add(rows)
            scored_now += 1
    except KeyboardInterrupt:
        interrupted = True
    except ScoringAborted as exc:
        results.flush()
        raise CLIError(f"{exc}; the rows so far are in {out}, run again to resume") from exc
    except ScenarioError as exc:  # EPDMS: a pairing NAVSIM refuses (the whole run stops, as for a bad scene)
        results.flush()
        raise CLIError(str(exc)) from exc
    results.flush()
    seconds = time.perf_counter() - start
    rows = results.rows()
    problems.sort(key=lambda p: rank.get(p.token, len(rank)))
    _print_problems(problems, args.show_problems, report)
    if interrupted:
        print(f"pdms-score: interrupted; {len(rows)} rows are in {out}, run the same command to resume",
              file=sys.stderr)
        return 130
    if epdms:
        print(epdms_cli.format_summary(rows, seconds, scored_now, workers))
    else:
        print(format_summary(rows, problems, seconds, scored_now, workers))
    print(f"pdms-score: wrote {out}" + (f" and {report}" if problems else ""))
    return 1 if args.strict and (problems or not all(r["valid"] for r in rows)) else 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (CLIError, TrajectoryCSVError, ResumeError) as exc:
        print(f"pdms-score: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. OUT's folder is not writable
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"pdms-score: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pdms-score: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
