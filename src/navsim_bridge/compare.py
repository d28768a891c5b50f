"""Paired comparison of two agents' navtest scores, with a log-level bootstrap interval.

Scenes of one log share their road, their traffic and often the same mistake of an agent, so they are not
independent samples: an interval from resampling scenes would be too narrow. `paired_log_bootstrap` pairs the
two agents' scores scene by scene and resamples whole logs with replacement; the margin of a resample is the
mean over its scenes of (a - b), a log counted as often as it was drawn. The interval is the resamples'
2.5 / 97.5 percentiles (percentile bootstrap). Our choice of method; NAVSIM reports no intervals.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, Mapping

import numpy as np

from .paths import resolve_paths
from .scenes import index_scenes, load_split


@dataclass(frozen=True)
class Margin:
    mean: float  # mean over paired scenes of (a - b), in score units (PDMS in [0, 1])
    low: float  # 2.5th percentile of the resampled margins
    high: float  # 97.5th percentile
    scenes: int  # scenes both agents scored (valid rows of both)
    logs: int  # logs those scenes come from

    def format(self, scale: float = 100.0) -> str:
        return (f"{scale * self.mean:+.1f} [{scale * self.low:+.1f}, {scale * self.high:+.1f}] "
                f"(log-level bootstrap 95 %, {self.logs} logs, {self.scenes} scenes)")


def read_scores(path: str | Path, column: str = "score") -> Dict[str, float]:
    """token -> `column` of the valid per-token rows of a NAVSIM-format ``scores.csv`` (the ``average`` row and
    invalid rows are left out)."""
    out: Dict[str, float] = {}
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or not {"token", "valid", column} <= set(reader.fieldnames):
            raise ValueError(f"{path}: not a scores CSV with token, valid and {column} columns")
        for row in reader:
            if row["token"] == "average" or str(row["valid"]).strip().lower() not in ("true", "1"):
                continue
            value = float(row[column])
            if math.isfinite(value):
                out[row["token"]] = value
    return out


def split_logs(data_root: str | Path, split: str) -> Dict[str, str]:
    """token -> log name of every scene of `split` below `data_root` (reads one log at a time)."""
    paths = resolve_paths(data_root=str(data_root))
    info = load_split(split, paths.data_root, paths.devkit_root)
    return {token: entry.log_name for entry in index_scenes(paths.log_dir(info.data_split), info.scene_filter)
            for token in entry.tokens}


def paired_log_bootstrap(a: Mapping[str, float], b: Mapping[str, float], log_of: Mapping[str, str],
                         samples: int = 10_000, seed: int = 0) -> Margin:
    """Margin of `a` over `b` on the scenes both scored, with a log-level percentile bootstrap interval."""
    tokens = sorted(set(a) & set(b) & set(log_of))
    if not tokens:
        raise ValueError("the two score sets share no scene with a known log")
    logs = sorted({log_of[t] for t in tokens})
    index = {name: i for i, name in enumerate(logs)}
    which = np.array([index[log_of[t]] for t in tokens])
    diff = np.array([a[t] - b[t] for t in tokens], dtype=np.float64)
    sums = np.bincount(which, weights=diff, minlength=len(logs))  # (L,)
    counts = np.bincount(which, minlength=len(logs)).astype(np.float64)  # (L,)
    draws = np.random.default_rng(seed).integers(0, len(logs), size=(samples, len(logs)))  # (S, L)
    resampled = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)  # (S,)
    low, high = np.percentile(resampled, [2.5, 97.5])
    return Margin(float(diff.mean()), float(low), float(high), len(tokens), len(logs))


def pooled(margins_inputs: Iterable[tuple[Mapping[str, float], Mapping[str, float], Mapping[str, str]]],
           samples: int = 10_000, seed: int = 0) -> Margin:
    """One margin over several worlds: the worlds' scenes pooled (tokens and log names are unique per world)."""
    a: Dict[str, float] = {}
    b: Dict[str, float] = {}
    log_of: Dict[str, str] = {}
    for k, (sa, sb, logs) in enumerate(margins_inputs):
        a.update({f"{k}/{t}": v for t, v in sa.items()})
        b.update({f"{k}/{t}": v for t, v in sb.items()})
        log_of.update({f"{k}/{t}": f"{k}/{name}" for t, name in logs.items()})
    return paired_log_bootstrap(a, b, log_of, samples, seed)
