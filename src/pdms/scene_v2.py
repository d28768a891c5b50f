"""What NAVSIM v2's extended score (EPDMS) needs of a scene beyond v1.1: :class:`SceneV2`.

A :class:`~pdms.scenario.Scene` carries it in ``scene.v2`` (``None`` for a v1.1 scene). In a v2 scene the
observation holds the logged tracks of t = 0 … 4 s (41 frames: the current and the future tracked objects,
what NAVSIM v2's non-reactive traffic policy replays); the other v2 inputs live here:

* ``red_lights``: per frame, the red traffic lights on the route as ``(token, polygon)`` pairs (the polygon
  of the lane connector whose light is red; NAVSIM tokens ``red_light_<connector id>``);
* ``human_trajectory``: the logged ego future as a candidate, (8, 3) ego-frame poses at 0.5 … 4 s
  (scored alone by the human-penalty filter; ``None`` for synthetic scenes);
* ``past_human``: the logged ego states before t0 (history comfort), see :class:`PastHuman`;
* ``log_name``, ``start_time_s``, ``frame_type``: for pairing tokens 0.5 s apart (two-frame extended comfort)
  and for the filter (only ``frame_type == "original"`` scenes are filtered);
* ``traffic_agents``: the background-traffic policy; ``"non_reactive"`` (log replay) is the only one.

The interchange form (``scene_v2_to_dict`` / ``scene_v2_from_dict``) is the ``v2`` object of
``navsim-pdm-scenario`` format version 2, documented in docs/scenario-format.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

FRAME_TYPES = ("original", "synthetic")
TRAFFIC_AGENT_POLICIES = ("non_reactive",)
V2_NUM_FRAMES = 41  # observation / red-light frames of a v2 scene (t = 0 ... 4 s)


class SceneV2Error(ValueError):
    """Invalid v2 content; the message names the token and the field."""


@dataclass(frozen=True, eq=False)
class PastHuman:
    """Logged ego states before and at t0 (NAVSIM ``past_human_trajectory``), interpolation nodes.

    ``states`` columns: rear-axle x, y [m], vx, vy [m/s] and ax, ay [m/s^2] (ego frame), tire steering angle
    [rad], heading [rad]; the angular velocity / acceleration of these states is 0, as in NAVSIM.
    """

    time_us: np.ndarray  # (N,) int64, increasing, last = t0
    states: np.ndarray  # (N, 8) x, y, vx, vy, ax, ay, steering angle, heading


@dataclass(frozen=True, eq=False)
class SceneV2:
    """The NAVSIM v2 inputs of one scene (see the module docstring)."""

    log_name: str
    start_time_s: float  # [s] t0 (NAVSIM ``metric_cache.timepoint.time_s``)
    frame_type: str  # "original" or "synthetic"
    red_lights: tuple[tuple[tuple[str, shapely.Polygon], ...], ...]  # (41,) frames of (token, polygon)
    human_trajectory: np.ndarray | None  # (8, 3) ego frame, or None
    past_human: PastHuman | None
    traffic_agents: str = "non_reactive"

    def __post_init__(self) -> None:
        if self.frame_type not in FRAME_TYPES:
            raise SceneV2Error(f"v2.frame_type must be one of {FRAME_TYPES}, got {self.frame_type!r}")
        if self.traffic_agents not in TRAFFIC_AGENT_POLICIES:
            raise SceneV2Error(f"v2.traffic_agents {self.traffic_agents!r} is not supported "
                               f"(supported: {', '.join(TRAFFIC_AGENT_POLICIES)})")
        if len(self.red_lights) != V2_NUM_FRAMES:
            raise SceneV2Error(f"v2.red_lights must have {V2_NUM_FRAMES} frames, got {len(self.red_lights)}")


# ------------------------------------------------------------------------------------ interchange form


def _ring(poly: shapely.Polygon) -> list[list[float]]:
    return [[float(x), float(y)] for x, y in np.asarray(poly.exterior.coords)[:-1]]


def scene_v2_to_dict(v2: SceneV2) -> dict:
    """The ``v2`` object of an interchange scenario (JSON-ready)."""
    out: dict[str, Any] = {
        "log_name": v2.log_name,
        "start_time_s": float(v2.start_time_s),
        "frame_type": v2.frame_type,
        "traffic_agents": v2.traffic_agents,
        "red_lights": [[{"token": tok, "polygon": _ring(poly)} for tok, poly in frame] for frame in v2.red_lights],
        "human_trajectory": None if v2.human_trajectory is None else np.asarray(v2.human_trajectory).tolist(),
        "past_human": None,
    }
    if v2.past_human is not None:
        out["past_human"] = {"time_us": [int(t) for t in v2.past_human.time_us],
                             "states": np.asarray(v2.past_human.states).tolist()}
    return out


def _floats(value: Any, shape: tuple[int | None, int], where: str, token: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneV2Error(f"scenario {token}: {where} must be a list of numbers") from None
    rows, cols = shape
    if arr.ndim != 2 or arr.shape[1] != cols or (rows is not None and arr.shape[0] != rows):
        want = f"({rows if rows is not None else 'N'}, {cols})"
        raise SceneV2Error(f"scenario {token}: {where} must have shape {want}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise SceneV2Error(f"scenario {token}: {where} has a NaN or Inf")
    return arr


def scene_v2_from_dict(d: Any, token: str) -> SceneV2:
    """Parse and validate the ``v2`` object of an interchange scenario."""
    if not isinstance(d, dict):
        raise SceneV2Error(f"scenario {token}: v2 must be an object")
    for name in ("log_name", "start_time_s", "frame_type", "red_lights"):
        if name not in d:
            raise SceneV2Error(f"scenario {token}: missing field v2.{name}")
    if not isinstance(d["log_name"], str):
        raise SceneV2Error(f"scenario {token}: v2.log_name must be a string")
    start = d["start_time_s"]
    if isinstance(start, bool) or not isinstance(start, (int, float)) or not np.isfinite(start):
        raise SceneV2Error(f"scenario {token}: v2.start_time_s must be a finite number")
    frames = d["red_lights"]
    if not isinstance(frames, list):
        raise SceneV2Error(f"scenario {token}: v2.red_lights must be a list of {V2_NUM_FRAMES} lists")
    red = []
    for f, frame in enumerate(frames):
        if not isinstance(frame, list):
            raise SceneV2Error(f"scenario {token}: v2.red_lights[{f}] must be a list")
        items = []
        for i, light in enumerate(frame):
            where = f"v2.red_lights[{f}][{i}]"
            if not isinstance(light, dict) or not isinstance(light.get("token"), str) or "polygon" not in light:
                raise SceneV2Error(f"scenario {token}: {where} must be {{token: str, polygon: [[x, y], ...]}}")
            ring = _floats(light["polygon"], (None, 2), f"{where}.polygon", token)
            if len(ring) < 3:
                raise SceneV2Error(f"scenario {token}: {where}.polygon needs at least 3 points")
            items.append((light["token"], shapely.Polygon(ring)))
        red.append(tuple(items))
    human = d.get("human_trajectory")
    human_arr = None if human is None else _floats(human, (8, 3), "v2.human_trajectory", token)
    past = d.get("past_human")
    past_obj = None
    if past is not None:
        if not isinstance(past, dict) or "time_us" not in past or "states" not in past:
            raise SceneV2Error(f"scenario {token}: v2.past_human must be {{time_us: [...], states: [...]}}")
        times = past["time_us"]
        if not isinstance(times, list) or not all(isinstance(t, int) and not isinstance(t, bool) for t in times):
            raise SceneV2Error(f"scenario {token}: v2.past_human.time_us must be a list of integers")
        states = _floats(past["states"], (len(times), 8), "v2.past_human.states", token)
        if len(times) < 2 or np.any(np.diff(times) <= 0):
            raise SceneV2Error(f"scenario {token}: v2.past_human.time_us must hold >= 2 increasing times")
        past_obj = PastHuman(np.asarray(times, dtype=np.int64), states)
    try:
        return SceneV2(log_name=d["log_name"], start_time_s=float(start), frame_type=d["frame_type"],
                       red_lights=tuple(red), human_trajectory=human_arr, past_human=past_obj,
                       traffic_agents=d.get("traffic_agents", "non_reactive"))
    except SceneV2Error as exc:
        raise SceneV2Error(f"scenario {token}: {exc}") from None
