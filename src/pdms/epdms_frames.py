"""Two-frame extended comfort (EC) for runs that score tokens apart: what EC needs of a token, kept on disk.

EC pairs each token with the token of its log 0.5 s earlier (:func:`pdms.epdms.predecessors`), so a driver
that scores tokens in worker processes or over several resumed runs (``pdms-eval --metric epdms``) cannot
compute it token by token. Instead every scored token yields its one-stage row with EC empty (the score then
without EC's weight, as :func:`pdms.epdms.score_epdms` returns it) and an :class:`ECFrame`: the pairing keys (log,
start time, frame type) and the inputs of its simulation (ego pose, timestamp, initial state). When the run has
every row, :func:`add_extended_comfort_rows` simulates each paired token's trajectory again from its frame (the
scorer's LQR + bicycle rollout), compares the two plans on their overlap as
:func:`pdms.epdms.add_extended_comfort` does, and recomputes every row's score from its sub-scores, so the
result does not depend on the order or the number of runs that scored the tokens.

The frames file is a CSV (:data:`FRAME_COLUMNS`, floats written with ``repr``: they read back bit for bit).
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .api import simulate
from .config import EPDMSConfig
from .atomic_files import atomic_write_text
from .epdms import _weighted_average, predecessors
from .interpolation import candidate_poses_to_global
from .metrics.comfort import extended_comfort_rms
from .results import METRICS
from .scenario import ScenarioError, Scene
from .se2 import STATE_DIM

FRAME_COLUMNS = ("token", "log_name", "start_time_s", "frame_type", "timestamp_us", "x", "y", "heading",
                 *(f"state{i}" for i in range(STATE_DIM)))
_COLUMN = {k: METRICS[k].column for k in ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "score")}


@dataclass(frozen=True)
class ECFrame:
    """What EC needs of one scored token besides its trajectory."""

    token: str
    log_name: str
    start_time_s: float  # [s] the token's start time (pairing key)
    frame_type: str  # "original" tokens are paired, synthetic ones are not
    timestamp_us: int  # [us] ego timestamp at t0
    rear_axle: tuple[float, float, float]  # global ego rear-axle pose at t0 [m, m, rad]
    initial_state: tuple[float, ...]  # (11,) the simulation's state at step 0

    @classmethod
    def of(cls, scene: Scene) -> "ECFrame":
        """The frame of a v2 scene."""
        if scene.v2 is None:
            raise ScenarioError(f"scene {scene.token}: extended comfort needs a NAVSIM v2 scene")
        return cls(scene.token, scene.v2.log_name, float(scene.v2.start_time_s), scene.v2.frame_type,
                   int(scene.ego.timestamp_us), tuple(float(v) for v in scene.ego.rear_axle),
                   tuple(float(v) for v in scene.initial_state))

    def states(self, poses: np.ndarray, config: EPDMSConfig = EPDMSConfig()) -> np.ndarray:
        """(41, 11) simulated states of one ego-frame trajectory (8, 3)."""
        glob = candidate_poses_to_global(np.asarray(self.rear_axle), self.timestamp_us,
                                         np.asarray(poses, dtype=np.float64)[None])
        return simulate(np.asarray(self.initial_state), glob, config)[0]


def write_ec_frames(path: str | os.PathLike, frames: Mapping[str, ECFrame]) -> None:
    """Write the frames atomically, one line per token."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(FRAME_COLUMNS)
    for f in frames.values():
        writer.writerow([f.token, f.log_name, repr(f.start_time_s), f.frame_type, f.timestamp_us,
                         *(repr(v) for v in f.rear_axle), *(repr(v) for v in f.initial_state)])
    atomic_write_text(Path(path), buffer.getvalue())


def read_ec_frames(path: str | os.PathLike) -> dict[str, ECFrame]:
    """token -> frame of a frames file; {} when it is missing or unreadable (its tokens are then scored again)."""
    path = Path(path)
    if not path.is_file():
        return {}
    frames = {}
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            reader = csv.reader(fh)
            if tuple(next(reader, ())) != FRAME_COLUMNS:
                return {}
            for row in reader:
                if len(row) != len(FRAME_COLUMNS):
                    continue  # a torn line: that token is scored again
                token, log, start, kind, stamp, *numbers = row
                values = [float(v) for v in numbers]
                if not all(math.isfinite(v) for v in values):
                    continue
                frames[token] = ECFrame(token, log, float(start), kind, int(stamp), tuple(values[:3]),
                                        tuple(values[3:]))
    except (OSError, ValueError, UnicodeDecodeError, csv.Error):
        return {}
    return frames


def add_extended_comfort_rows(rows: Sequence[dict], frames: Mapping[str, ECFrame],
                              trajectories: Mapping[str, np.ndarray],
                              config: EPDMSConfig = EPDMSConfig()) -> list[dict]:
    """The one-stage rows with EC and the final score filled in (new dicts; invalid rows as they are).

    Valid rows with a frame and a trajectory take part in the pairing (a token whose predecessor is invalid or
    not in ``rows`` gets no EC, as in NAVSIM); every valid row's score is recomputed from its sub-scores.
    """
    paired = [r for r in rows if r["valid"] and r["token"] in frames and r["token"] in trajectories]
    chain = [frames[r["token"]] for r in paired]
    bounds = config.extended_comfort
    limits = np.array([bounds.max_rms_acceleration, bounds.max_rms_jerk, bounds.max_rms_yaw_rate,
                       bounds.max_rms_yaw_accel])
    states: dict[int, np.ndarray] = {}

    def states_of(i: int) -> np.ndarray:
        if i not in states:
            states[i] = chain[i].states(trajectories[chain[i].token], config)
        return states[i]

    ec = {}
    for cur, prev in predecessors(chain, config.extended_comfort_max_gap_s).items():
        gap = chain[cur].start_time_s - chain[prev].start_time_s
        if not 0.0 < gap < config.extended_comfort_max_gap_s:
            raise ScenarioError(f"tokens {chain[prev].token} and {chain[cur].token} of log {chain[cur].log_name}: "
                                f"start times {gap:.3f} s apart, expected 0 < gap < 0.55 s")
        k = round(gap / config.interval_s)
        rms = extended_comfort_rms(states_of(cur)[None, :-k], states_of(prev)[None, k:], config.interval_s)
        ec[chain[cur].token] = float((rms <= limits).all(axis=1)[0])
    out = []
    for row in rows:
        row = dict(row)
        if row["valid"]:
            v = {k: np.array([row[c]], dtype=np.float64) for k, c in _COLUMN.items()}
            v["ec"] = np.array([ec.get(row["token"], math.nan)])
            score = (v["nc"] * v["dac"] * v["ddc"] * v["tlc"]) * _weighted_average(
                v["ep"], v["ttc"], v["lk"], v["hc"], v["ec"], config.weights)
            row[_COLUMN["ec"]], row[_COLUMN["score"]] = float(v["ec"][0]), float(score[0])
        out.append(row)
    return out


__all__ = ["ECFrame", "FRAME_COLUMNS", "add_extended_comfort_rows", "read_ec_frames", "write_ec_frames"]
