"""The result vocabulary: every metric's attribute, NAVSIM result column and short label, written once.

A :class:`ResultTable` is one NAVSIM result CSV: :data:`PDMS` is v1.1's (``run_pdm_score.py``), :data:`EPDMS`
v2's one-stage CSV. Both list their metrics in the CSV's column order, by the attribute names of
:class:`pdms.PDMSResult` / :class:`pdms.EPDMSResult` (``nc``, ``dac``, ...), and every row of a result file is
built here (:func:`result_rows`, :func:`invalid_row`), as are the average row's values (:func:`mean_metrics`).
Summaries and pictures pick the metrics they show by attribute and take columns and labels from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np


@dataclass(frozen=True)
class Metric:
    key: str  # attribute of PDMSResult / EPDMSResult
    column: str  # column of NAVSIM's result CSV
    label: str  # short name in summaries, plot titles and papers


METRICS = {m.key: m for m in (
    Metric("nc", "no_at_fault_collisions", "NC"),
    Metric("dac", "drivable_area_compliance", "DAC"),
    Metric("ddc", "driving_direction_compliance", "DDC"),
    Metric("tlc", "traffic_light_compliance", "TLC"),
    Metric("ep", "ego_progress", "EP"),
    Metric("ttc", "time_to_collision_within_bound", "TTC"),
    Metric("lk", "lane_keeping", "LK"),
    Metric("hc", "history_comfort", "HC"),
    Metric("ec", "two_frame_extended_comfort", "EC"),
    Metric("comfort", "comfort", "C"),
    Metric("score", "score", "PDMS"),
)}


@dataclass(frozen=True)
class ResultTable:
    """One NAVSIM result CSV: its metrics in column order, the label of its score and the average row's token."""

    keys: tuple[str, ...]  # metric attributes in the CSV's column order (after token, valid)
    score_label: str  # label of the aggregate ``score`` column
    average_token: str  # token of the mean row NAVSIM appends
    optional: tuple[str, ...] = ()  # metrics a valid row may leave empty (EPDMS: EC of a token without predecessor)

    @property
    def metric_columns(self) -> tuple[str, ...]:
        return tuple(METRICS[k].column for k in self.keys)

    @property
    def columns(self) -> tuple[str, ...]:
        """All columns after the index: token, valid, the metrics."""
        return ("token", "valid") + self.metric_columns

    def label(self, key: str) -> str:
        return self.score_label if key == "score" else METRICS[key].label

    def labelled(self, keys: Sequence[str] | None = None) -> tuple[tuple[str, str], ...]:
        """(label, column) of ``keys`` (default: every metric, in column order)."""
        return tuple((self.label(k), METRICS[k].column) for k in (self.keys if keys is None else keys))


PDMS = ResultTable(("nc", "dac", "ep", "ttc", "comfort", "ddc", "score"), "PDMS", "average")  # NAVSIM v1.1
EPDMS = ResultTable(("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "score"), "EPDMS",
                    "average_all_frames", optional=("ec",))  # NAVSIM v2.2 one-stage
PDMS_SUBSCORES = ("nc", "dac", "ep", "ttc", "comfort")  # what the v1.1 PDMS aggregates (DDC has weight 0)
REPORT_KEYS = ("nc", "dac", "ttc", "comfort", "ep", "score")  # v1.1 in the order NAVSIM papers report it


def result_rows(result: Any, tokens: Sequence[str], table: ResultTable = PDMS) -> list[dict]:
    """NAVSIM result rows, one per token, from a result holding (G,) arrays of ``table``'s metrics."""
    values = {k: np.asarray(getattr(result, k), dtype=np.float64).reshape(-1) for k in table.keys}
    for key, array in values.items():
        if len(array) != len(tokens):
            raise ValueError(f"scorer returned {len(array)} values of {METRICS[key].column} for "
                             f"{len(tokens)} candidates")
    return [{"token": token, "valid": True, **{METRICS[k].column: float(values[k][g]) for k in table.keys}}
            for g, token in enumerate(tokens)]


def invalid_row(token: str, table: ResultTable = PDMS) -> dict:
    """The row NAVSIM writes for a token that could not be scored: valid=False, NaN metrics."""
    return {"token": token, "valid": False, **{c: math.nan for c in table.metric_columns}}


def mean_metrics(rows: Sequence[Mapping], table: ResultTable = PDMS) -> dict[str, float]:
    """Mean of each metric column over the rows, skipping NaN (NaN if no row has a value): the average row."""
    means = {}
    for column in table.metric_columns:
        values = [r[column] for r in rows if r.get(column) is not None and not math.isnan(r[column])]
        means[column] = float(np.mean(values)) if values else math.nan
    return means
