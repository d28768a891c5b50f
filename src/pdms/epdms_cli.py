"""``pdms-score --metric epdms``: NAVSIM v2.2's extended score and its one-stage result CSV.

The run is :func:`pdms.cli.run` (the same inputs, problems report, run record, incremental atomic result
file, resume and worker processes as the v1.1 score); this module holds what differs:

* **Work units are logs.** Two-frame extended comfort (EC) pairs each token with its predecessor in the same
  log, so the tokens of one log are scored together, by one :func:`score_epdms_chunk` call (a worker gets
  whole logs), and EC is exact whatever the number of workers. A chunk is exactly one log, always, so a
  token's numbers (whose last bits depend on which proposals share a rollout batch) are the same with any
  number of workers and after a resume.
* **Resume** keeps the rows of OUT; a log with any token still to score is scored again as a whole (its
  finished tokens only to give their successors their predecessor's simulated states; their rows are
  kept from OUT, not replaced), so the final file equals a single uninterrupted run byte for byte.
* The CSV is NAVSIM v2's one-stage file (:func:`format_epdms_csv`).
"""

from __future__ import annotations

import math
import time
from typing import Any, Sequence

import numpy as np

from .config import EPDMSConfig
from .csv_io import format_results_csv
from .epdms import AVERAGE_TOKEN, add_extended_comfort, mean_row, score_epdms, score_epdms_batch
from .parallel import ItemResult, ScoreItem, _error_text
from .results import EPDMS, invalid_row

SUMMARY = EPDMS.labelled()  # (label, column) of every metric, NC ... EC, EPDMS


def format_epdms_csv(rows: Sequence[dict]) -> str:
    """NAVSIM v2's one-stage result CSV: index column, :data:`pdms.epdms.COLUMNS`, ``average_all_frames`` last."""
    return format_results_csv(rows, EPDMS)


def log_chunks(items: Sequence[ScoreItem], done: set[str]) -> tuple[list[ScoreItem], list[tuple[int, int]]]:
    """The items of every log with a token not in ``done``, log by log (logs in order of first appearance, tokens
    in input order within a log), and each log's (start, stop) range: one chunk per log."""
    logs: dict[str, list[ScoreItem]] = {}
    for item in items:
        logs.setdefault(item.scene.v2.log_name, []).append(item)
    ordered, bounds = [], []
    for members in logs.values():
        if all(done.issuperset(item.tokens()) for item in members):
            continue
        bounds.append((len(ordered), len(ordered) + len(members)))
        ordered.extend(members)
    return ordered, bounds


def score_epdms_chunk(items: Sequence[ScoreItem], first: int, config: Any) -> list[ItemResult]:
    """Score the items of one log together (rollouts batched, EC paired among them); ``first``: index of
    ``items[0]`` in the whole input.

    If the batch raises, the items are scored one by one, so only the scenes that fail become invalid rows
    (EC then pairs the others). A pairing that NAVSIM would refuse (two tokens of a log 0 s apart, unequal
    candidate counts) raises :class:`pdms.ScenarioError`: the run stops, as for a bad scene file.
    """
    config = config or EPDMSConfig()
    start = time.perf_counter()
    pairs = [(item.scene, np.asarray(item.candidates, dtype=np.float64)) for item in items]
    try:
        results: list = score_epdms_batch(pairs, config, extended_comfort=False)
        errors: list[str | None] = [None] * len(items)
    except Exception:  # noqa: BLE001 - find the failing scenes; the others are still scored
        results, errors = [], []
        for scene, candidates in pairs:
            try:
                results.append(score_epdms(scene, candidates, config))
                errors.append(None)
            except Exception as exc:  # noqa: BLE001 - a failure of one scene must not end the run
                results.append(None)
                errors.append(_error_text(exc))
    scored = [k for k, r in enumerate(results) if r is not None]
    for k, paired in zip(scored, add_extended_comfort([results[k] for k in scored], config)):
        results[k] = paired
    share = (time.perf_counter() - start) / max(1, len(items))
    out = []
    for k, (item, result, error) in enumerate(zip(items, results, errors)):
        tokens = item.tokens()
        rows = ([invalid_row(t, EPDMS) for t in tokens] if result is None
                else [{**row, "token": t} for row, t in zip(result.rows(), tokens)])
        out.append(ItemResult(first + k, item.token, rows, error, share))
    return out


def check_v2(plan_items: Sequence[ScoreItem]) -> str | None:
    """The error message when some scene is not a v2 scene, else None."""
    v1_scenes = [item.token for item in plan_items if getattr(item.scene, "v2", None) is None]
    if v1_scenes:
        return (f"--metric epdms needs NAVSIM v2 scenes (a v2.2 metric-cache folder or interchange files of "
                f"format_version 2); {len(v1_scenes)} scene(s) are v1.1, e.g. {v1_scenes[0]}")
    return None


def format_summary(rows: Sequence[dict], seconds: float, scored: int, workers: int = 1) -> str:
    valid = sum(1 for r in rows if r["valid"])
    means = mean_row(rows)
    lines = [f"pdms-score: EPDMS (NAVSIM v2.2), {len(rows)} rows ({valid} valid, {len(rows) - valid} invalid); "
             f"{scored} scenes scored in this run in {seconds:.1f} s ({workers} worker{'s' if workers != 1 else ''})",
             f"  {'metric':<6} {'mean':>8}   (over valid rows; NAVSIM's {AVERAGE_TOKEN} row)"]
    lines += [f"  {label:<6} {'n/a' if math.isnan(means[c]) else f'{means[c]:.4f}':>8}" for label, c in SUMMARY]
    return "\n".join(lines)
