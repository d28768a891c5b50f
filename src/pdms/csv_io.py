"""Trajectory CSVs in, NAVSIM-style result CSVs out.

Trajectory files hold one 8-pose candidate per token, in the ego rear-axle frame at t0 (x forward, y left,
heading relative to the ego heading; pose k at t = 0.5·k s, k = 1..8). Two layouts are accepted and told apart
by the header:

* long form: ``token,step,x,y,heading`` (one row per pose, ``step`` 1..8, rows in any order);
* wide form: ``token,x1,y1,heading1,...,x8,y8,heading8`` (one row per token, columns in any order).

A leading unnamed column (the index ``DataFrame.to_csv`` writes by default) is dropped. Header names are
case-insensitive; ``.csv.gz`` files are read transparently.

Reading never stops at a bad row: every problem (non-numeric value, NaN / Inf, step outside 1..8, a duplicate
step or token, a token without all 8 poses) is collected as a :class:`TrajectoryProblem` naming the file, the
line and the token, and that token's trajectory is rejected as a whole. Only a file that cannot be read at all
(missing, empty, unknown header) raises :class:`TrajectoryCSVError`.

Result files follow NAVSIM v1.1's ``run_pdm_score.py`` exactly: the pandas index column, the columns of
:data:`RESULT_COLUMNS` (:data:`pdms.results.PDMS`), invalid rows with NaN metrics and a final ``average`` row (numeric means skipping NaN,
``valid`` = all rows valid). With ``table=pdms.results.EPDMS`` the same functions write and read NAVSIM v2's
one-stage CSV (its columns, the ``average_all_frames`` row; a valid row may leave EC empty).
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import os
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd

from .atomic_files import atomic_write_text
from .config import CANDIDATE_SAMPLING
from .results import PDMS, ResultTable

NUM_POSES = CANDIDATE_SAMPLING.num_poses  # poses per trajectory (0.5 s .. 4.0 s)
LONG_COLUMNS = ("token", "step", "x", "y", "heading")
WIDE_COLUMNS = ("token",) + tuple(f"{c}{k}" for k in range(1, NUM_POSES + 1) for c in ("x", "y", "heading"))

RESULT_COLUMNS = PDMS.columns  # NAVSIM v1.1's result columns (token, valid, metrics)
METRIC_COLUMNS = PDMS.metric_columns
AVERAGE_TOKEN = PDMS.average_token  # token of the appended mean row, as NAVSIM writes it ("average")

_UNNAMED_INDEX = re.compile(r"^(unnamed: ?0)?$")


class TrajectoryCSVError(ValueError):
    """A trajectory or result file that cannot be read at all (missing, empty, unrecognised header)."""


@dataclass(frozen=True)
class TrajectoryProblem:
    """One problem found while reading a trajectory file; ``token`` is None when the row has no token."""

    file: str
    line: int | None  # physical line in the file (header = line 1); None for whole-token problems
    token: str | None
    message: str

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file} line {self.line}"
        who = "" if self.token is None else f" (token {self.token})"
        return f"{where}{who}: {self.message}"


@dataclass
class TrajectorySet:
    """The readable trajectories of one file plus everything that was wrong with the rest."""

    path: str
    form: str  # "long" or "wide"
    trajectories: dict[str, np.ndarray] = field(default_factory=dict)  # token -> (8, 3) float64, ego frame
    problems: list[TrajectoryProblem] = field(default_factory=list)

    @property
    def rejected_tokens(self) -> list[str]:
        """Tokens that appear in the file but whose trajectory was rejected, in first-problem order."""
        seen: dict[str, None] = {}
        for problem in self.problems:
            if problem.token is not None and problem.token not in self.trajectories:
                seen.setdefault(problem.token)
        return list(seen)

    def problems_of(self, token: str) -> list[TrajectoryProblem]:
        return [p for p in self.problems if p.token == token]


# ----------------------------------------------------------------------------------------------- reading


def _open_text(path: Path) -> IO[str]:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8-sig", newline="")
    return open(path, encoding="utf-8-sig", newline="")


def _parse_value(text: str, column: str) -> tuple[float | None, str | None]:
    """(value, None) for a finite number, else (None, reason)."""
    if text == "":
        return None, f"{column} is empty"
    try:
        value = float(text)
    except ValueError:
        return None, f"{column} is not a number: {text!r}"
    if math.isnan(value):
        return None, f"{column} is NaN"
    if math.isinf(value):
        return None, f"{column} is infinite"
    return value, None


def _parse_step(text: str) -> tuple[int | None, str | None]:
    value, reason = _parse_value(text, "step")
    if reason is not None:
        return None, reason
    if not float(value).is_integer() or not 1 <= value <= NUM_POSES:
        return None, f"step must be an integer in 1..{NUM_POSES}, got {text!r}"
    return int(value), None


def _detect_form(header: Sequence[str], name: str) -> tuple[str, dict[str, int]]:
    """Return ("long" | "wide", column -> field index) for a header row, or raise TrajectoryCSVError."""
    names = [h.strip().lower() for h in header]
    offset = 1 if names and _UNNAMED_INDEX.match(names[0]) and len(names) > 1 else 0
    names = names[offset:]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise TrajectoryCSVError(f"{name}: duplicate header column(s) {', '.join(duplicates)}")
    columns = {n: i + offset for i, n in enumerate(names)}
    for form, expected in (("long", LONG_COLUMNS), ("wide", WIDE_COLUMNS)):
        if set(names) == set(expected):
            return form, columns
    if "step" in names or "x" in names:
        expected, form = LONG_COLUMNS, "long"
    else:
        expected, form = WIDE_COLUMNS, "wide"
    missing = [c for c in expected if c not in columns]
    extra = [n for n in names if n not in expected]
    detail = []
    if missing:
        detail.append("missing " + ", ".join(missing[:6]) + (" ..." if len(missing) > 6 else ""))
    if extra:
        detail.append("unexpected " + ", ".join(repr(e) for e in extra[:6]) + (" ..." if len(extra) > 6 else ""))
    raise TrajectoryCSVError(
        f"{name}: header is neither the long form 'token,step,x,y,heading' nor the wide form "
        f"'token,x1,y1,heading1,...,x8,y8,heading8' (closest: {form} form; {'; '.join(detail)})"
    )


def read_trajectories(path: str | os.PathLike) -> TrajectorySet:
    """Read a long- or wide-form trajectory CSV; see the module docstring for the formats.

    Returns every well-formed trajectory as a (8, 3) float64 array and every problem found; raises
    TrajectoryCSVError only when the file as a whole is unusable.
    """
    path = Path(path)
    name = path.name
    if not path.is_file():
        raise TrajectoryCSVError(f"{path}: trajectory file not found")
    try:
        with _open_text(path) as handle:
            reader = csv.reader(handle)
            # Each record keeps the physical line it ends on (header = line 1), for messages.
            rows = [row + [str(reader.line_num)] for row in reader if any(f.strip() for f in row)]
    except UnicodeDecodeError as exc:
        raise TrajectoryCSVError(f"{path}: trajectory file is not UTF-8 text ({exc.reason} at byte {exc.start})"
                                 ) from None
    except zlib.error as exc:
        raise TrajectoryCSVError(f"{path}: cannot read trajectory file (corrupt gzip data: {exc})") from None
    except EOFError:
        raise TrajectoryCSVError(f"{path}: cannot read trajectory file (the gzip stream ends early)") from None
    except (OSError, csv.Error) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise TrajectoryCSVError(f"{path}: cannot read trajectory file ({reason})") from None
    if not rows:
        raise TrajectoryCSVError(f"{path}: trajectory file is empty (no header)")
    header = rows[0][:-1]
    form, columns = _detect_form(header, name)
    result = TrajectorySet(path=str(path), form=form)
    parse = _parse_long if form == "long" else _parse_wide
    parse(rows[1:], len(header), columns, name, result)
    return result


def _row_fields(row: list[str], width: int, name: str, problems: list[TrajectoryProblem],
                token_index: int) -> tuple[int, list[str] | None, str | None]:
    """Split off the line number (appended by read_trajectories) and check the field count.

    Returns (line, fields or None when the row is unusable, token or None when the row has none).
    """
    line = int(row[-1])
    fields = [f.strip() for f in row[:-1]]
    token = fields[token_index] if token_index < len(fields) and fields[token_index] else None
    if len(fields) != width:
        problems.append(TrajectoryProblem(name, line, token, f"{len(fields)} fields, header has {width}"))
        return line, None, token
    if token is None:
        problems.append(TrajectoryProblem(name, line, None, "token is empty"))
        return line, None, None
    return line, fields, token


def _parse_long(rows: list[list[str]], width: int, columns: dict[str, int], name: str,
                result: TrajectorySet) -> None:
    poses: dict[str, dict[int, tuple[float, float, float]]] = {}  # token -> step -> (x, y, heading)
    step_lines: dict[tuple[str, int], int] = {}  # (token, step) -> first line
    bad: set[str] = set()
    order: list[str] = []
    for row in rows:
        line, fields, token = _row_fields(row, width, name, result.problems, columns["token"])
        if token is not None and token not in poses:
            poses[token] = {}
            order.append(token)
        if fields is None:
            if token is not None:
                bad.add(token)
            continue
        step, reason = _parse_step(fields[columns["step"]])
        reasons = [] if reason is None else [reason]
        values = []
        for column in ("x", "y", "heading"):
            value, reason = _parse_value(fields[columns[column]], column)
            values.append(value)
            if reason is not None:
                reasons.append(reason)
        if step is not None:
            first = step_lines.setdefault((token, step), line)
            if first != line:
                reasons.append(f"duplicate step {step} (first on line {first})")
        for reason in reasons:
            result.problems.append(TrajectoryProblem(name, line, token, reason))
        if reasons:
            bad.add(token)
        else:
            poses[token][step] = (values[0], values[1], values[2])
    for token in order:
        steps = poses[token]
        if token not in bad and len(steps) != NUM_POSES:
            missing = [k for k in range(1, NUM_POSES + 1) if k not in steps]
            result.problems.append(TrajectoryProblem(
                name, None, token,
                f"{len(steps)} poses, expected steps 1..{NUM_POSES} (missing {', '.join(map(str, missing))})"))
            bad.add(token)
        if token not in bad:
            result.trajectories[token] = np.array([steps[k] for k in range(1, NUM_POSES + 1)],
                                                  dtype=np.float64)


def _parse_wide(rows: list[list[str]], width: int, columns: dict[str, int], name: str,
                result: TrajectorySet) -> None:
    first_line: dict[str, int] = {}
    duplicated: set[str] = set()
    for row in rows:
        line, fields, token = _row_fields(row, width, name, result.problems, columns["token"])
        if token is not None and token in first_line:
            result.problems.append(TrajectoryProblem(
                name, line, token, f"duplicate token (first on line {first_line[token]})"))
            duplicated.add(token)
            result.trajectories.pop(token, None)
            continue
        if token is not None:
            first_line[token] = line
        if fields is None:
            continue
        poses = np.empty((NUM_POSES, 3), dtype=np.float64)
        reasons = []
        for k in range(NUM_POSES):
            for j, column in enumerate(("x", "y", "heading")):
                label = f"{column}{k + 1}"
                value, reason = _parse_value(fields[columns[label]], label)
                if reason is None:
                    poses[k, j] = value
                else:
                    reasons.append(reason)
        for reason in reasons:
            result.problems.append(TrajectoryProblem(name, line, token, reason))
        if not reasons and token not in duplicated:
            result.trajectories[token] = poses


# ----------------------------------------------------------------------------------------------- writing


def _check_poses(token: str, poses) -> np.ndarray:
    array = np.asarray(poses, dtype=np.float64)
    if array.shape != (NUM_POSES, 3):
        raise ValueError(f"token {token}: trajectory has shape {array.shape}, expected ({NUM_POSES}, 3)")
    return array


def write_trajectories(path: str | os.PathLike, trajectories: Mapping[str, np.ndarray],
                       form: str = "long") -> None:
    """Write token -> (8, 3) ego-frame poses as a long- or wide-form CSV (no index column), atomically.

    Values are written with ``repr`` precision, so reading the file back gives the same float64 numbers.
    """
    if form not in ("long", "wide"):
        raise ValueError(f"form must be 'long' or 'wide', got {form!r}")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(LONG_COLUMNS if form == "long" else WIDE_COLUMNS)
    for token, poses in trajectories.items():
        array = _check_poses(token, poses)
        if form == "long":
            for k in range(NUM_POSES):
                writer.writerow([token, k + 1, *(repr(float(v)) for v in array[k])])
        else:
            writer.writerow([token, *(repr(float(v)) for v in array.reshape(-1))])
    atomic_write_text(Path(path), buffer.getvalue())


def results_frame(rows: Sequence[Mapping], table: ResultTable = PDMS) -> pd.DataFrame:
    """Per-token rows (dicts with ``table.columns``; metrics may be missing for invalid rows) plus the average row.

    The average row is NAVSIM's: token "average" (``table.average_token``), each metric the mean over rows
    skipping NaN, valid = all(valid). The metric columns are always present, even when every row is invalid
    (NAVSIM would then omit them).
    """
    columns = list(table.columns)
    records = [{c: row.get(c, math.nan) for c in columns} for row in rows]
    frame = pd.DataFrame.from_records(records, columns=columns)
    frame["token"] = frame["token"].astype(object)
    frame["valid"] = frame["valid"].astype(bool)
    for column in table.metric_columns:
        frame[column] = frame[column].astype(np.float64)
    average = {"token": table.average_token, "valid": bool(frame["valid"].all())}
    average.update({c: frame[c].mean(skipna=True) for c in table.metric_columns})
    average_frame = pd.DataFrame([average], columns=columns).astype(frame.dtypes.to_dict())
    return pd.concat([frame, average_frame], ignore_index=True)


def format_results_csv(rows: Sequence[Mapping], table: ResultTable = PDMS) -> str:
    """The text of a NAVSIM result CSV (index column, ``table.columns``, average row last)."""
    return results_frame(rows, table).to_csv(lineterminator="\n")


def write_results_csv(path: str | os.PathLike, rows: Sequence[Mapping], table: ResultTable = PDMS) -> None:
    """Write a NAVSIM result CSV atomically (temporary file + os.replace)."""
    atomic_write_text(Path(path), format_results_csv(rows, table))


def read_results_csv(path: str | os.PathLike, table: ResultTable = PDMS) -> list[dict]:
    """Read the per-token rows of a result CSV written by this module or by NAVSIM (average row dropped).

    ``table``: which result CSV (:data:`pdms.results.PDMS`, v1.1, or :data:`pdms.results.EPDMS`, v2 one-stage).

    Raises TrajectoryCSVError if the file is not a result CSV or any row is damaged: a row with more or fewer
    fields than the header (e.g. torn mid-row), an empty token, ``valid`` other than True / False, a metric that
    is not a number, a valid row with an empty metric, or a token listed twice. Such a file must not be
    resumed from as if its rows were scored.
    """
    path = Path(path)
    try:
        with open(path, encoding="utf-8-sig", newline="") as handle:
            records = [(line, row) for line, row in _numbered_rows(csv.reader(handle)) if any(row)]
    except UnicodeDecodeError as exc:
        raise TrajectoryCSVError(f"{path}: result file is not UTF-8 text ({exc.reason} at byte {exc.start})"
                                 ) from None
    except (OSError, csv.Error) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise TrajectoryCSVError(f"{path}: cannot read result file ({reason})") from None
    if not records:
        raise TrajectoryCSVError(f"{path}: not a result CSV (the file is empty)")
    header = [h.strip() for h in records[0][1]]
    columns = {name: i for i, name in enumerate(header) if name}
    missing = [c for c in ("token", "valid") if c not in columns]
    if missing:
        raise TrajectoryCSVError(f"{path}: not a result CSV (missing column(s) {', '.join(missing)})")
    metrics = [c for c in table.required_columns if c in columns]
    rows, first_line = [], {}
    for line, record in records[1:]:
        where = f"{path} line {line}"
        if len(record) != len(header):
            raise TrajectoryCSVError(f"{where}: {len(record)} fields, header has {len(header)} (a torn or edited "
                                     "row)")
        token = record[columns["token"]].strip()
        if not token:
            raise TrajectoryCSVError(f"{where}: token is empty")
        if token == table.average_token:
            continue
        if token in first_line:
            raise TrajectoryCSVError(f"{where}: token {token} appears twice (first on line {first_line[token]})")
        first_line[token] = line
        valid = record[columns["valid"]].strip()
        if valid not in ("True", "False"):
            raise TrajectoryCSVError(f"{where}: valid must be True or False, got {valid!r}")
        row = {"token": token, "valid": valid == "True"}
        for column in table.metric_columns:
            text = record[columns[column]].strip() if column in columns else ""
            try:
                row[column] = math.nan if text == "" else float(text)
            except ValueError:
                raise TrajectoryCSVError(f"{where} (token {token}): {column} is not a number: {text!r}") from None
            if row["valid"] and column in metrics and not math.isfinite(row[column]):
                raise TrajectoryCSVError(f"{where} (token {token}): a valid row needs a finite {column}, got "
                                         f"{text!r}")
        rows.append(row)
    return rows


def _numbered_rows(reader) -> Iterator[tuple[int, list[str]]]:
    """(physical line the record ends on, fields) of a csv.reader."""
    for row in reader:
        yield reader.line_num, row
