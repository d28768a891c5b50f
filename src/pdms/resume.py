"""Long runs that survive a kill: the result CSV kept on disk while rows arrive, run records, finished rows.

Both drivers that write NAVSIM result CSVs use this module, ``pdms-score`` (:mod:`pdms.cli`) and ``pdms-eval``
(:mod:`navsim_bridge.evaluate`):

* :class:`IncrementalResults` rewrites the result CSV atomically (temporary file + ``os.replace``) every few
  seconds while rows arrive, so an interrupted run always leaves a valid CSV behind;
* a *run record* is a JSON document next to the results naming the inputs that produced them; a restarted run
  keeps the rows only when its own record is the same (:func:`check_resume` for ``pdms-score``'s
  ``<out>.run``, :func:`check_run_identity` for ``pdms-eval``'s ``run.json``);
* :func:`read_resume_state` decides which rows of a result CSV with side files (trajectories, failures) count
  as finished: the side files are written before the CSV, so a row is finished only where they agree with it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .atomic_files import atomic_path, atomic_write_bytes, atomic_write_text
from .csv_io import TrajectoryCSVError, read_results_csv, read_trajectories, write_results_csv
from .results import PDMS, ResultTable

FAILURE_COLUMNS = ("token", "log_name", "stage", "error")  # pdms-eval's failures.csv


class ResumeError(ValueError):
    """An existing result file cannot be resumed safely (unknown or different inputs, damaged files)."""


class IncrementalResults:
    """A NAVSIM result CSV kept on disk while rows arrive.

    ``order``: the tokens in the order the final file should list them (tokens not in it go last, in arrival
    order). ``existing``: rows kept from an earlier run. Every :meth:`add` stores rows; the file is rewritten
    atomically when ``flush_interval_s`` has passed since the last write (and at least 20 times the last write's
    duration, so that rewriting a large file never takes more than about 5 % of a run; 0 = at every add), and
    always by :meth:`flush`.
    ``before_flush`` is called before each write (e.g. side files that a resume checks the CSV against),
    ``on_flush`` after it (e.g. to write a problems report alongside). ``table``: which NAVSIM CSV (v1.1 or
    v2's one-stage).
    """

    def __init__(self, path: str | os.PathLike, order: Sequence[str], existing: Sequence[Mapping] = (),
                 flush_interval_s: float = 5.0, on_flush: Callable[[], None] | None = None,
                 before_flush: Callable[[], None] | None = None, table: ResultTable = PDMS):
        self.path = Path(path)
        self.table = table
        self.flush_interval_s = flush_interval_s  # s between automatic rewrites
        self.on_flush = on_flush
        self.before_flush = before_flush
        self._rank = {token: i for i, token in enumerate(order)}
        self._rows: dict[str, dict] = {}
        for row in existing:
            self._rows[row["token"]] = dict(row)
        self._last_flush = time.monotonic()
        self._last_write_s = 0.0  # [s] duration of the last write
        self.writes = 0

    def __contains__(self, token: str) -> bool:
        return token in self._rows

    def add(self, rows: Sequence[Mapping]) -> None:
        for row in rows:
            if row["token"] in self._rows:
                raise ValueError(f"token {row['token']}: scored twice in one result file")
            self._rows[row["token"]] = dict(row)
        wait = self.flush_interval_s and max(self.flush_interval_s, 20.0 * self._last_write_s)  # 0: every add
        if time.monotonic() - self._last_flush >= wait:
            self.flush()

    def rows(self) -> list[dict]:
        """The rows in final order: tokens of ``order`` first (in that order), then the others."""
        arrival = {token: i for i, token in enumerate(self._rows)}
        late = len(self._rank)
        return sorted(self._rows.values(),
                      key=lambda r: (self._rank.get(r["token"], late), arrival[r["token"]]))

    def flush(self) -> None:
        if self.before_flush is not None:
            self.before_flush()
        start = time.monotonic()
        write_results_csv(self.path, self.rows(), self.table)
        self._last_flush = time.monotonic()
        self._last_write_s = self._last_flush - start
        self.writes += 1
        if self.on_flush is not None:
            self.on_flush()


# ----------------------------------------------------------------------------------------------- run records


def read_record(path: Path) -> Any:
    """The JSON run record at ``path``; None when there is none; ResumeError naming it when it is unreadable."""
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        raise ResumeError(f"{path} is corrupt") from None


def write_record(path: Path, record: Mapping, indent: int = 1, sort_keys: bool = False) -> None:
    atomic_write_text(Path(path), json.dumps(record, indent=indent, sort_keys=sort_keys) + "\n")


def run_record_path(out: str | os.PathLike) -> Path:
    """The sidecar that records which inputs produced ``out`` (``results.csv`` -> ``results.csv.run``, a JSON
    document; not named ``.json`` so that a scene loader reading the same folder does not take it for a scene)."""
    out = Path(out)
    return out.with_name(out.name + ".run")


def fingerprint(scene_paths: Sequence[str], tokens: Sequence[str], trajectories: str | None, config: Any,
                loader: str) -> dict:
    """What a ``pdms-score`` run's results depend on: the scene paths and the tokens loaded from them (in order),
    the content of the trajectory file, the scorer config and the scene loader.

    Scene files are identified by their tokens, not by content or modification time: caches are big, and
    unrelated files in a scene folder (logs, this run's own outputs) must not block a resume.
    """
    traj = None
    if trajectories is not None:
        traj_path = Path(trajectories).resolve()
        traj = {"path": str(traj_path), "sha256": hashlib.sha256(traj_path.read_bytes()).hexdigest()}
    token_digest = hashlib.sha256("\n".join(tokens).encode()).hexdigest()
    return {"format": "pdms-score-run", "version": 1, "scenes": [str(Path(p).resolve()) for p in scene_paths],
            "scene_count": len(tokens), "scene_tokens_sha256": token_digest, "trajectories": traj,
            "config": repr(config), "loader": loader}


def write_fingerprint(out: str | os.PathLike, stamp: dict) -> None:
    write_record(run_record_path(out), stamp)


def check_resume(out: str | os.PathLike, stamp: dict, mode: bool | None) -> bool:
    """Whether to keep the rows of an existing ``out`` (``pdms-score``).

    mode True: keep them whenever ``out`` exists; False: never; None: keep them if the run record next to
    ``out`` matches ``stamp``, raise ResumeError if ``out`` exists without a matching record.
    """
    out = Path(out)
    if not out.exists() or mode is False:
        return False
    if mode:
        return True
    try:
        previous = read_record(run_record_path(out))
    except ResumeError:  # unreadable or not a run record
        previous = None
    if previous == stamp:
        return True
    why = "has no run record" if previous is None else "was produced from other inputs or settings"
    raise ResumeError(f"{out} exists and {why}; pass --resume to keep its rows or --no-resume to overwrite it")


def check_run_identity(folder: Path, identity: dict) -> None:
    """``pdms-eval``: write ``folder/run.json`` for a new folder, or raise ResumeError unless it equals ``identity``."""
    record = folder / "run.json"
    try:
        previous = read_record(record)
    except ResumeError:
        raise ResumeError(f"{record} is corrupt; delete {folder} to start over") from None
    if previous is None:
        folder.mkdir(parents=True, exist_ok=True)
        write_record(record, identity, indent=2, sort_keys=True)
    elif previous != identity:
        diff = {k: (previous.get(k), identity.get(k)) for k in identity if previous.get(k) != identity.get(k)}
        raise ResumeError(f"{folder} holds results of another run (differs in {diff}); "
                          f"use another --out or delete the folder")


# ----------------------------------------------------------------------------------------------- finished rows


@dataclass
class ResumeState:
    """What an earlier run in the same folder finished: rows, trajectories and failures of the same tokens."""

    rows: list[dict]  # NAVSIM result rows of finished tokens
    trajectories: dict[str, np.ndarray]  # token -> (8, 3) of every valid finished row
    failures: list[dict]  # one entry per invalid finished row
    dropped: list[str]  # tokens found in the result CSV but not finished consistently (scored again)


def read_failures(path: Path) -> list[dict]:
    """The entries of a failures file (FAILURE_COLUMNS), [] when there is none."""
    if not path.exists():
        return []
    import pandas as pd

    return pd.read_csv(path, dtype=str, keep_default_na=False).to_dict("records")


def write_failures(path: Path, failures: Sequence[dict]) -> None:
    import pandas as pd

    with atomic_path(path) as tmp:
        pd.DataFrame(list(failures), columns=list(FAILURE_COLUMNS)).to_csv(tmp, index=False)


def strip_torn_line(path: Path) -> str | None:
    """Cut a last line that has no newline (a file torn while written by something else); returns that line."""
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return None
    cut = data.rfind(b"\n") + 1
    atomic_write_bytes(path, data[:cut])
    return data[cut:].decode("utf-8", "replace")


def read_resume_state(csv_path: Path, traj_path: Path, fail_path: Path, wanted: set[str],
                      table: ResultTable = PDMS, valid_needs: set[str] | None = None) -> ResumeState:
    """The finished tokens of a result CSV (restricted to ``wanted``) with their trajectories and failures.

    A row of the CSV counts as finished only when it is whole and its side-file entry exists: a valid row
    needs finite metrics (``table.optional`` ones may be empty) and a trajectory in ``traj_path`` (and, when
    ``valid_needs`` is given, its token in it: the entries of a further side file), an invalid row a line in
    ``fail_path``. Any
    other row (torn, NaN metrics, side entry missing) is dropped and scored again; side entries of tokens
    that are not finished are dropped too, so the rewritten files hold each token once.
    """
    folder = csv_path.parent
    dropped: list[str] = []
    rows: list[dict] = []
    if csv_path.exists():
        if not csv_path.is_file():
            raise ResumeError(f"{csv_path} is not a file")
        torn = strip_torn_line(csv_path)
        torn_token = torn.split(",")[1] if torn and torn.count(",") >= 1 else torn
        if torn_token and torn_token != table.average_token:
            dropped.append(torn_token)
        try:
            rows = ([r for r in read_results_csv(csv_path, table) if r["token"] in wanted]
                    if csv_path.stat().st_size else [])
        except TrajectoryCSVError as err:
            raise ResumeError(f"cannot resume from {csv_path}: {err}; delete {folder} to start over") from None
    trajectories: dict[str, np.ndarray] = {}
    if traj_path.exists():
        try:
            trajectories = dict(read_trajectories(traj_path).trajectories)
        except TrajectoryCSVError:
            trajectories = {}  # unreadable: every valid row is scored again
    try:
        failures = {f["token"]: f for f in read_failures(fail_path)}
    except Exception:  # noqa: BLE001 - an unreadable side file only means those tokens are scored again
        failures = {}
    kept: list[dict] = []
    for row in rows:
        if row["valid"]:
            whole = all(not math.isnan(row[c]) for c in table.required_columns)
            ok = whole and row["token"] in trajectories and (valid_needs is None or row["token"] in valid_needs)
        else:
            ok = row["token"] in failures
        (kept if ok else dropped).append(row if ok else row["token"])
    done = {r["token"] for r in kept}
    return ResumeState(
        rows=kept,
        trajectories={t: p for t, p in trajectories.items() if t in done},
        failures=[failures[r["token"]] for r in kept if not r["valid"]],
        dropped=[t for t in dropped if t],
    )
