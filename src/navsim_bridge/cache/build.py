"""One scene window + its city map -> one scoring cache in the interchange form (scenario-format.md).

What each field holds (``MetricCacheProcessor.compute_metric_cache``; ``CacheConfig.metric`` picks NAVSIM
v1.1's cache, format version 1, or NAVSIM v2.2's, format version 2):

* ``ego``: frame 3 (the current frame) — rear-axle pose, ``ego_dynamic_state`` vx, vy, ax, ay, timestamp;
  steering, yaw rate and their rates 0 (``EgoState.build_from_rear_axle`` with ``tire_steering_angle=0``);
* ``route_lane_ids``, ``centerline``: PDM-Closed's corrected route lanes and its Dijkstra centerline
  (``cache.route``, ``cache.centerline``);
* ``map``: the drivable map within +-100 m of the ego centre (``cache.drivable``);
* ``pdm_reference``: the PDM-Closed trajectory, 51 poses at 0.1 s (``cache.pdm_closed``), its proposal chosen
  with the v1.1 scorer (``metric="pdms"``) or the v2.2 scorer (``metric="epdms"``);
* ``observation``: the 2 Hz annotations of frames 3...13 interpolated to 51 steps (``cache.observation``);
  v2.2: frames 3...11 to 41 steps (t = 0 ... 4 s);
* ``red_lights`` (v1 only): red lane connectors per step (informational);
* ``v2`` (v2.2 only, ``v2_dict``): per-step red lights on the route with their connector polygons, the
  human trajectory, the past human states, log name, start time, frame type, traffic-agent policy;
* ``candidate``: the log replay (frames 4...11 relative to frame 3), so that scoring a cache directory as
  it is gives the human's score;
* ``meta``: provenance (log, map, scene token, corrected route, starting lane, chosen proposal). Never read by
  the scorer.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pdms
import shapely
from pdms.config import CANDIDATE_SAMPLING, PACIFICA

from pdms.scene_v2 import V2_NUM_FRAMES

from ..logs import frame_ego_pose, frame_objects_global
from ..scenes import SceneWindow
from .centerline import Path, centerline_poses, starting_lane
from .drivable import build_drivable_map
from .observation import HORIZON_S, V2_HORIZON_S, interpolate_observation, keyframe_times, red_light_steps
from .pdm_closed import RED_LIGHT_PREFIX, PDMClosedConfig, build_forecast, ego_centre, ego_footprint, run_pdm_closed
from .roadmap import RoadMap
from .route import correct_route, load_route, route_lane_ids

FORMAT = "navsim-pdm-scenario"
METRICS = ("pdms", "epdms")  # CacheConfig.metric
FORMAT_VERSIONS = {"pdms": 1, "epdms": 2}  # interchange format version written per metric
FORMAT_VERSION = FORMAT_VERSIONS["pdms"]
NUM_CANDIDATE_POSES = CANDIDATE_SAMPLING.num_poses  # 4 s at 0.5 s
PAST_HUMAN_FRAMES = 4  # NAVSIM v2.2 get_ego_past_trajectory(0, 1.5): t = -1.5, -1.0, -0.5, 0 s
SYNTHETIC_TOKEN_LENGTH = 17  # NAVSIM v2.2 treats tokens of this length as synthetic scenes


class CacheBuildError(ValueError):
    """A scene cannot be turned into a scoring cache (message names the token)."""


@dataclass(frozen=True)
class CacheConfig:
    """What a scoring cache holds. ``metric`` is the one switch between NAVSIM versions:

    * ``"pdms"``: NAVSIM v1.1's metric cache (format version 1), PDM-Closed selected with the v1.1 scorer;
    * ``"epdms"``: NAVSIM v2.2's metric cache (format version 2 with the ``v2`` object: 41 logged frames, red
      lights, human and past-human trajectories), PDM-Closed selected with the v2.2 (EPDMS-style) scorer.
    """

    pdm_closed: PDMClosedConfig = PDMClosedConfig()
    metric: str = "pdms"  # "pdms" (NAVSIM v1.1, format 1) or "epdms" (NAVSIM v2.2, format 2)
    include_red_lights: bool = True  # format 1's informational red_lights field (format 2 always has v2.red_lights)
    include_candidate: bool = True  # log replay as the default candidate

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise ValueError(f"CacheConfig.metric must be 'pdms' or 'epdms', got {self.metric!r}")

    @property
    def format_version(self) -> int:
        """Interchange format version of the scenarios this configuration writes."""
        return FORMAT_VERSIONS[self.metric]


def nuplan_rear_axle(pose: np.ndarray) -> np.ndarray:
    """The rear axle (3,) a nuPlan ``EgoState`` built from the rear-axle pose (3,) reports.

    ``CarFootprint.build_from_rear_axle`` keeps the box centre (``translate_longitudinally`` by rear-axle-to-centre)
    and ``CarFootprint.rear_axle`` translates it back; at UTM magnitudes the round trip may move x, y by an ulp.
    """
    x, y, heading = (np.float64(v) for v in pose)
    distance = float(PACIFICA.rear_axle_to_center)
    cx, cy = x + distance * np.cos(heading), y + distance * np.sin(heading)
    return np.array([cx + (-distance) * np.cos(heading), cy + (-distance) * np.sin(heading), heading])


def navsim_ego_state(frame: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rear axle (3,), velocity (2,), acceleration (2,)) of a frame as NAVSIM v2.2's ``EgoState`` holds them.

    ``Scene._build_ego_status`` stores ``ego_dynamic_state`` as float32, ``ego_status_to_ego_state`` builds the
    state from the rear axle (:func:`nuplan_rear_axle`).
    """
    dynamic = np.asarray(frame["ego_dynamic_state"], dtype=np.float32).astype(np.float64)
    return nuplan_rear_axle(frame_ego_pose(frame)), dynamic[0:2], dynamic[2:4]


def ego_dict(frame: dict[str, Any], navsim_v2: bool = False) -> dict[str, Any]:
    """Interchange ``ego`` of the current frame; ``navsim_v2``: as NAVSIM v2.2 builds it (:func:`navsim_ego_state`).

    Format-1 caches keep the log's float64 pose and dynamics.
    """
    if navsim_v2:
        pose, (vx, vy), (ax, ay) = navsim_ego_state(frame)
    else:
        pose = frame_ego_pose(frame)
        vx, vy, ax, ay = (float(v) for v in frame["ego_dynamic_state"])
    return {
        "timestamp_us": int(frame["timestamp"]),
        "rear_axle": [float(v) for v in pose],
        "velocity": [vx, vy],
        "acceleration": [ax, ay],
        "tire_steering_angle": 0.0,
    }


def red_light_geometries(road: RoadMap, frame: dict[str, Any], route_lanes: list[str]) -> list[tuple[str, Any]]:
    """(lane connector id, polygon) of a frame's red lights whose id is one of ``route_lanes``, in the frame's order.

    PDM's ``_get_traffic_light_geometries``: status red and the id a key of the route-lane dict (lanes and lane
    connectors of the route blocks; traffic lights name lane connectors), polygon = that lane's polygon.
    """
    on_route = set(route_lanes)
    out = []
    for lane_id, is_red in frame["traffic_lights"]:
        key = str(lane_id)
        if bool(is_red) and key in on_route:
            out.append((key, road.lanes[key].polygon))
    return out


def _ring(polygon: Any) -> list[list[float]]:
    """Exterior ring of a polygon as interchange ``[[x, y], ...]``, not closed."""
    return np.asarray(polygon.exterior.coords)[:-1].tolist()


def _se2_matrix(pose: np.ndarray) -> np.ndarray:
    """nuPlan ``matrix_from_pose``: the 3x3 SE(2) matrix of one pose (scalar numpy cos / sin)."""
    x, y, heading = (np.float64(v) for v in pose)
    return np.array([[np.cos(heading), -np.sin(heading), x], [np.sin(heading), np.cos(heading), y], [0, 0, 1]])


def human_trajectory(window: SceneWindow) -> np.ndarray:
    """The logged future as 8 ego-frame poses (8, 3) at 0.5 ... 4 s, as NAVSIM v2.2 caches it.

    ``MetricCacheProcessor._extract_ego_future_trajectory``: the rear axles (:func:`nuplan_rear_axle`) of frames
    3 ... 11 through nuPlan's ``absolute_to_relative_poses`` (inverse of the first 3x3 matrix times each matrix,
    heading ``arctan2`` of the product). Not the bits of ``window.get_future_trajectory`` (NAVSIM's element-wise
    conversion).
    """
    start = window.current_index
    if start + NUM_CANDIDATE_POSES >= len(window.frames):
        raise CacheBuildError(f"token {window.token}: the human trajectory needs {NUM_CANDIDATE_POSES} future frames")
    frames = window.frames[start:start + NUM_CANDIDATE_POSES + 1]
    matrices = np.array([_se2_matrix(nuplan_rear_axle(frame_ego_pose(f))) for f in frames])
    relative = np.linalg.inv(matrices[0]) @ matrices
    return np.stack([relative[1:, 0, 2], relative[1:, 1, 2], np.arctan2(relative[1:, 1, 0], relative[1:, 0, 0])],
                    axis=1)


def past_human(window: SceneWindow) -> dict[str, Any]:
    """The logged ego states of frames 0 ... 3 (t = -1.5 ... 0 s), NAVSIM v2.2's ``past_human_trajectory``.

    ``ego_status_to_ego_state`` of each frame (:func:`navsim_ego_state`), steering angle 0. Interchange
    ``past_human``.
    """
    start = window.current_index - (PAST_HUMAN_FRAMES - 1)
    if start < 0:
        raise CacheBuildError(f"token {window.token}: the past human trajectory needs {PAST_HUMAN_FRAMES - 1} "
                              f"history frames")
    times, states = [], []
    for frame in window.frames[start:window.current_index + 1]:
        (x, y, heading), velocity, acceleration = navsim_ego_state(frame)
        times.append(int(frame["timestamp"]))
        states.append([float(x), float(y), *velocity.tolist(), *acceleration.tolist(), 0.0, float(heading)])
    return {"time_us": times, "states": states}


def v2_red_lights(road: RoadMap, window: SceneWindow) -> list[list[dict[str, Any]]]:
    """41 steps of ``{token, polygon}`` red lights on the (uncorrected) route, NAVSIM v2.2's ``_occupancy_maps_tl``.

    Step ``k`` uses the traffic lights of key frame ``3 + k // 5`` (``_interpolate_traffic_light_status``); the
    route is the current frame's ``roadblock_ids`` as given (``_load_route_dicts`` of the metric cache, not
    PDM-Closed's corrected route).
    """
    frames = window.frames[window.current_index:]
    lanes = route_lane_ids(road, load_route(road, window.current_frame["roadblock_ids"], window.token))
    per_frame: dict[int, list[dict[str, Any]]] = {}
    steps = []
    for k in range(V2_NUM_FRAMES):
        key = k // 5
        if key not in per_frame:
            per_frame[key] = [{"token": f"{RED_LIGHT_PREFIX}_{lane_id}", "polygon": _ring(polygon)}
                              for lane_id, polygon in red_light_geometries(road, frames[key], lanes)]
        steps.append(per_frame[key])
    return steps


def v2_dict(window: SceneWindow, road: RoadMap) -> dict[str, Any]:
    """The interchange ``v2`` object of a scene (NAVSIM v2.2 ``MetricCache`` fields beyond v1.1)."""
    synthetic = len(window.token) == SYNTHETIC_TOKEN_LENGTH
    return {
        "log_name": window.log_name,
        "start_time_s": int(window.current_frame["timestamp"]) * 1e-6,  # TimePoint.time_s
        "frame_type": "synthetic" if synthetic else "original",
        "traffic_agents": "non_reactive",
        "red_lights": v2_red_lights(road, window),
        "human_trajectory": None if synthetic else human_trajectory(window).tolist(),
        "past_human": past_human(window),
    }


def build_scene_cache(window: SceneWindow, road: RoadMap, config: CacheConfig = CacheConfig()) -> dict[str, Any]:
    """The interchange scenario of one scene window.

    The ``map`` entries are shared with ``road.interchange_memo`` (scenes of one city reuse them): treat the
    result as read-only, or deep-copy it before editing.
    """
    token = window.token
    v2 = config.metric == "epdms"
    horizon_s = V2_HORIZON_S if v2 else HORIZON_S
    future = window.frames[window.current_index:]
    if len(future) < len(keyframe_times(horizon_s)):
        raise CacheBuildError(f"token {token}: {'v2.2' if v2 else 'v1.1'} caching needs "
                              f"{len(keyframe_times(horizon_s)) - 1} future frames ({horizon_s:g} s), the window has "
                              f"{len(future) - 1}")
    frame = window.current_frame
    ego = ego_dict(frame, navsim_v2=v2)
    rear_axle = np.asarray(ego["rear_axle"])

    route = correct_route(road, rear_axle, load_route(road, frame["roadblock_ids"], token))
    lanes = route_lane_ids(road, route)
    centre = ego_centre(rear_axle)
    drivable = build_drivable_map(road, float(centre[0]), float(centre[1]), config.pdm_closed.map_radius)
    footprint = ego_footprint(rear_axle)
    start = starting_lane(
        road, rear_axle, lanes, drivable.intersects_point(rear_axle[0], rear_axle[1]),
        shapely.Point(centre), footprint,
    )
    centerline_xyh, plan = centerline_poses(road, start, route, lanes)
    centerline = Path(centerline_xyh)

    scoring_base = {
        "token": token,
        "ego": ego,
        "centerline": centerline_xyh.tolist(),
        "route_lane_ids": lanes,
        "map": drivable.to_interchange(road.interchange_memo),
        "observation": {"interval_s": 0.1, "frames": [[] for _ in range(51)]},
        "pdm_reference": {"interval_s": 0.1, "poses": [ego["rear_axle"], ego["rear_axle"]]},
    }
    base_scene = pdms.scene_from_dict(scoring_base)
    forecast = build_forecast(frame_objects_global(frame), rear_axle, red_light_geometries(road, frame, lanes),
                              config.pdm_closed)
    closed = run_pdm_closed(centerline, start.speed_limit_mps, forecast, ego, base_scene, config.pdm_closed,
                            metric=config.metric)

    scenario: dict[str, Any] = {
        "format": FORMAT,
        "format_version": config.format_version,
        "token": token,
        "meta": {
            "generator": "navsim_bridge.cache",
            "log_name": window.log_name,
            "map_name": window.map_name,
            "scene_token": frame["scene_token"],
            "route_roadblock_ids": route,
            "starting_lane": start.id,
            "centerline_lanes": [lane.id for lane in plan],
            "pdm_closed_proposal": closed.best,
        },
        "ego": ego,
        "pdm_reference": {"interval_s": 0.1, "poses": closed.poses.tolist()},
        "centerline": scoring_base["centerline"],
        "route_lane_ids": lanes,
        "map": scoring_base["map"],
        "observation": interpolate_observation(future, horizon_s),
    }
    if v2:
        scenario["v2"] = v2_dict(window, road)
    elif config.include_red_lights:
        scenario["red_lights"] = red_light_steps(future)
    if config.include_candidate:
        human = window.get_future_trajectory(NUM_CANDIDATE_POSES)
        scenario["candidate"] = {"interval_s": 0.5, "poses": human.tolist()}
    return scenario
