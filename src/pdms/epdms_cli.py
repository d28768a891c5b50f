"""``pdms-score --metric epdms``: NAVSIM v2.2's extended score and its one-stage result CSV.

Two-frame extended comfort pairs each token with its predecessor in the log, so a run scores every scene
first (in this process) and writes the CSV once at the end, atomically; there is no resume. Input
problems are handled as for the v1.1 score (``pdms.cli``): invalid rows with NaN metrics, the problems
report next to the output, exit status 1 with ``--strict``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Sequence

from .config import EPDMSConfig
from .csv_io import atomic_write_text, format_results_csv, read_trajectories
from .epdms import AVERAGE_TOKEN, add_extended_comfort, mean_row, score_epdms
from .results import EPDMS, invalid_row

SUMMARY = EPDMS.labelled()  # (label, column) of every metric, NC ... EC, EPDMS


def format_epdms_csv(rows: Sequence[dict]) -> str:
    """NAVSIM v2's one-stage result CSV: index column, :data:`pdms.epdms.COLUMNS`, ``average_all_frames`` last."""
    return format_results_csv(rows, EPDMS)


def run_epdms(args: argparse.Namespace) -> int:
    from .cli import (CLIError, Problem, _print_problems, build_config, load_loader, load_scenes, plan_run,
                      problems_path, write_problems)

    out = Path(args.out)
    report = problems_path(out)
    if args.trajectories and Path(args.trajectories).resolve() in {p.resolve() for p in (out, report)}:
        raise CLIError(f"--out {out} would overwrite the trajectory file {args.trajectories}")
    if args.resume:
        raise CLIError("--resume is not available with --metric epdms (extended comfort needs every token "
                       "scored in one run)")
    config = build_config(args, EPDMSConfig) or EPDMSConfig()
    trajectories = read_trajectories(args.trajectories) if args.trajectories else None
    plan = plan_run(load_scenes(args.scenes, load_loader(args.loader)), trajectories)
    v1_scenes = [item.token for item in plan.items if getattr(item.scene, "v2", None) is None]
    if v1_scenes:
        raise CLIError(f"--metric epdms needs NAVSIM v2 scenes (a v2.2 metric-cache folder or interchange files "
                       f"of format_version 2); {len(v1_scenes)} scene(s) are v1.1, e.g. {v1_scenes[0]}")
    problems = list(plan.problems)
    start = time.perf_counter()
    results, result_tokens, rows_of = [], [], {}
    for item in plan.items:
        try:
            result = score_epdms(item.scene, item.candidates, config)
        except (ValueError, ArithmeticError) as exc:
            problems.append(Problem(item.token, "scoring_error", f"token {item.token}: {exc}"))
            rows_of[item.token] = [invalid_row(t, EPDMS) for t in item.tokens()]
            continue
        results.append(result)
        result_tokens.append(item.tokens())
    try:
        results = add_extended_comfort(results, config)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    for result, tokens in zip(results, result_tokens):
        rows_of[result.token] = [{**row, "token": tok} for row, tok in zip(result.rows(), tokens)]
    for row in plan.invalid_rows:
        rows_of[row["token"]] = [invalid_row(row["token"], EPDMS)]
    rows = [row for token in plan.order for row in rows_of.get(token, [])]
    seconds = time.perf_counter() - start
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, format_epdms_csv(rows))
    rank = {token: i for i, token in enumerate(plan.order)}
    problems.sort(key=lambda p: rank.get(p.token, len(rank)))
    if problems:
        write_problems(report, problems)
    elif report.exists():
        report.unlink()
    _print_problems(problems, args.show_problems, report)
    print(format_summary(rows, seconds, len(results)))
    print(f"pdms-score: wrote {out}" + (f" and {report}" if problems else ""))
    return 1 if args.strict and (problems or not all(r["valid"] for r in rows)) else 0


def format_summary(rows: Sequence[dict], seconds: float, scored: int) -> str:
    valid = sum(1 for r in rows if r["valid"])
    means = mean_row(rows)
    lines = [f"pdms-score: EPDMS (NAVSIM v2.2), {len(rows)} rows ({valid} valid, {len(rows) - valid} invalid); "
             f"{scored} scenes scored in {seconds:.1f} s",
             f"  {'metric':<6} {'mean':>8}   (over valid rows; NAVSIM's {AVERAGE_TOKEN} row)"]
    lines += [f"  {label:<6} {'n/a' if math.isnan(means[c]) else f'{means[c]:.4f}':>8}" for label, c in SUMMARY]
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    from .cli import main

    sys.exit(main())
