"""The metric cache's ground-truth observation: 2 Hz annotations -> 10 Hz states (NAVSIM v1.1 and v2.2).

Reproduces ``MetricCacheProcessor._interpolate_gt_observation``; its horizon is the proposal horizon: 5 s in
v1.1 (11 key frames -> 51 steps), 4 s in v2.2 (9 key frames -> 41 steps, ``V2_HORIZON_S``):

* the annotations of the current frame and the following key frames (t = 0, 0.5, ..., horizon) are taken to the
  global frame with *their own* frame's ego pose (box centre rotated by the ego yaw plus the rear axle, heading
  + ego yaw; agent velocity rotated by the ego yaw, static objects get velocity 0);
* per track token the observed states ``(t, x, y, heading, vx, vy)`` are collected (heading unwrapped) and
  linearly interpolated at ``t = 0.1 k`` (k = 0...50, v2.2: 0...40); no extrapolation: a track is absent outside
  ``[t_first, t_last]``;
* a track observed at a single 2 Hz frame is present, unmoved, at **every** 10 Hz step;
* box size (and type) come from the track's first observation;
* objects per step in NAVSIM's order: first appearance over the key frames, stably sorted by nuPlan type
  (each step is a nuPlan ``TrackedObjects``, which sorts by type);
* all objects of all types, no radius limit, no red lights; annotations named ``ego`` are written as
  ``vehicle`` (nuPlan's EGO type is an agent type and the v1.1 scorer treats it exactly like a vehicle).

Time values are computed with exactly NAVSIM's float expressions (``arange(11) * 0.5`` and ``arange(51) * 0.1``,
v2.2: ``arange(9) * 0.5`` and ``arange(41) * 0.1``)
and the presence test is NAVSIM's inclusive ``t_first <= t <= t_last``; for these values ``5k * 0.1 == k * 0.5``
holds exactly in binary floating point, so a track observed last at 1.5 s is present at step 15.

The result is the interchange ``observation`` object (``interval_s`` 0.1, 51 (v2.2: 41) frames of
``{token, type, pose, size[, velocity]}``), objects in order of first appearance.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from pdms.se2 import normalize_angle

from ..logs import AGENT_NAMES, TYPE_ORDER, Frame, frame_objects_global

HORIZON_S = 5.0  # [s] v1.1 observation horizon
V2_HORIZON_S = 4.0  # [s] v2.2 observation horizon (the logged tracks a non-reactive policy replays)
RESOLUTION_S = 0.5  # annotation spacing
INTERPOLATE_S = 0.1  # output spacing
NUM_STEPS = int(HORIZON_S / INTERPOLATE_S) + 1  # 51
NUM_KEYFRAMES = int(HORIZON_S / RESOLUTION_S) + 1  # 11


@dataclass
class _Track:
    name: str
    size: np.ndarray  # (3,)
    times: list[float]
    states: list[np.ndarray]  # (5,) x, y, heading, vx, vy


def keyframe_times(horizon_s: float = HORIZON_S) -> np.ndarray:
    """Relative times of the annotation frames (11 for 5 s), NAVSIM's expression."""
    return np.arange(0, (horizon_s * 1 / RESOLUTION_S) + 1, 1, dtype=float) * RESOLUTION_S


def step_times(horizon_s: float = HORIZON_S) -> np.ndarray:
    """Relative times of the output steps (51 for 5 s), NAVSIM's expression."""
    return np.arange(0, int(horizon_s / INTERPOLATE_S) + 1, 1, dtype=float) * INTERPOLATE_S


def collect_tracks(frames: Sequence[Frame], horizon_s: float = HORIZON_S) -> dict[str, _Track]:
    """Per-track observed states over the key frames (frame i at ``keyframe_times(horizon_s)[i]``)."""
    tracks: dict[str, _Track] = {}
    for time_s, frame in zip(keyframe_times(horizon_s), frames):
        objs = frame_objects_global(frame)
        for i, token in enumerate(objs.track_tokens):
            state = np.concatenate([objs.poses[i], objs.velocities[i]])
            track = tracks.get(token)
            if track is None:
                tracks[token] = _Track(objs.names[i], objs.sizes[i].copy(), [float(time_s)], [state])
            else:
                track.times.append(float(time_s))
                track.states.append(state)
    return tracks


def interpolate_track(track: _Track, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States ``(S, 5)`` at the query times and a presence mask ``(S,)``; single-frame tracks are constant."""
    times = np.asarray(track.times)
    states = np.stack(track.states)
    if times[0] == times[-1]:
        return np.repeat(states[:1], len(query), axis=0), np.ones(len(query), dtype=bool)
    states = states.copy()
    states[:, 2] = np.unwrap(states[:, 2])
    present = (times[0] <= query) & (query <= times[-1])
    out = np.zeros((len(query), 5))
    for col in range(5):
        out[:, col] = np.interp(query, times, states[:, col])
    out[:, 2] = normalize_angle(out[:, 2])
    return out, present


def interpolate_observation(frames: Sequence[Frame], horizon_s: float = HORIZON_S) -> dict[str, Any]:
    """Interchange ``observation`` from the current frame and the following frames (11 for 5 s, 9 for 4 s).

    ``frames[0]`` is the current frame (t = 0). Too few frames is an error (NAVSIM v1.1 needs 10 future
    frames for its 5 s observation).
    """
    keyframes = len(keyframe_times(horizon_s))
    if len(frames) < keyframes:
        token = frames[0]["token"] if frames else "?"
        raise ValueError(f"token {token}: the {horizon_s:g} s observation needs {keyframes} frames from the current "
                         f"one, got {len(frames)}")
    tracks = collect_tracks(frames[:keyframes], horizon_s)
    # each step is a nuPlan TrackedObjects: first-appearance order, stably sorted by type
    tracks = dict(sorted(tracks.items(), key=lambda item: TYPE_ORDER[item[1].name]))
    query = step_times(horizon_s)
    steps: list[list[dict[str, Any]]] = [[] for _ in range(len(query))]
    for token, track in tracks.items():
        states, present = interpolate_track(track, query)
        is_agent = track.name in AGENT_NAMES
        type_name = "vehicle" if track.name == "ego" else track.name  # NAVSIM scores EGO boxes as vehicles
        size = [float(v) for v in track.size]
        for k in np.flatnonzero(present):
            obj: dict[str, Any] = {
                "token": token,
                "type": type_name,
                "pose": [float(states[k, 0]), float(states[k, 1]), float(states[k, 2])],
                "size": size,
            }
            if is_agent:
                obj["velocity"] = [float(states[k, 3]), float(states[k, 4])]
            steps[k].append(obj)
    return {"interval_s": INTERPOLATE_S, "frames": steps}


def red_light_steps(frames: Sequence[Frame]) -> list[list[str]]:
    """Red lane-connector ids per 10 Hz step (informational): 2 Hz statuses, each held for 5 steps.

    Step k uses the traffic lights of key frame ``k // 5`` (k = 50 -> the last key frame). NAVSIM v1.1 scoring
    never reads traffic lights; main repeats its 2 Hz statuses the same way.
    """
    per_frame = [
        sorted({str(lane_id) for lane_id, is_red in frame["traffic_lights"] if bool(is_red)})
        for frame in frames[:NUM_KEYFRAMES]
    ]
    return [list(per_frame[min(k // 5, len(per_frame) - 1)]) for k in range(NUM_STEPS)]
