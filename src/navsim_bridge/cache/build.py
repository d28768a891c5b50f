"""One scene window + its city map -> one scoring cache in the interchange form (scenario-format.md).

What each field holds (NAVSIM v1.1 ``MetricCacheProcessor.compute_metric_cache``):

* ``ego``: frame 3 (the current frame) — rear-axle pose, ``ego_dynamic_state`` vx, vy, ax, ay, timestamp;
  steering, yaw rate and their rates 0 (``EgoState.build_from_rear_axle`` with ``tire_steering_angle=0``);
* ``route_lane_ids``, ``centerline``: PDM-Closed's corrected route lanes and its Dijkstra centerline
  (``cache.route``, ``cache.centerline``);
* ``map``: the drivable map within +-100 m of the ego centre (``cache.drivable``);
* ``pdm_reference``: the PDM-Closed trajectory, 51 poses at 0.1 s (``cache.pdm_closed``);
* ``observation``: the 2 Hz annotations of frames 3...13 interpolated to 51 steps (``cache.observation``);
* ``red_lights``: red lane connectors per step (informational);
* ``candidate``: the log replay (frames 4...11 relative to frame 3), so that scoring a cache directory as
  it is gives the human's PDMS;
* ``meta``: provenance (log, map, scene token, corrected route, starting lane, chosen proposal). Never read by
  the scorer.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pdms
import shapely
from pdms.config import CANDIDATE_SAMPLING

from ..logs import frame_ego_pose, frame_objects_global
from ..scenes import SceneWindow
from .centerline import Path, centerline_poses, starting_lane
from .drivable import build_drivable_map
from .observation import NUM_KEYFRAMES, interpolate_observation, red_light_steps
from .pdm_closed import PDMClosedConfig, build_forecast, ego_centre, ego_footprint, run_pdm_closed
from .roadmap import LANE_CONNECTOR, RoadMap
from .route import correct_route, load_route, route_lane_ids

FORMAT = "navsim-pdm-scenario"
FORMAT_VERSION = 1
NUM_CANDIDATE_POSES = CANDIDATE_SAMPLING.num_poses  # 4 s at 0.5 s


class CacheBuildError(ValueError):
    """A scene cannot be turned into a scoring cache (message names the token)."""


@dataclass(frozen=True)
class CacheConfig:
    pdm_closed: PDMClosedConfig = PDMClosedConfig()
    include_red_lights: bool = True  # informational field, not read by v1.1 scoring
    include_candidate: bool = True  # log replay as the default candidate
    reference_metric: str = "pdms"  # PDM-Closed's proposal scorer: "pdms" (NAVSIM v1.1) or "epdms" (v2.2)
    metric: str = "pdms"  # the score the cache serves: "pdms" (v1.1 scenario) or "epdms" (format-2, v2 object)


def ego_dict(frame: dict[str, Any]) -> dict[str, Any]:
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
    """(lane connector id, polygon) of the current frame's red lights on route lane connectors."""
    on_route = set(route_lanes)
    out = []
    for lane_id, is_red in frame["traffic_lights"]:
        key = str(lane_id)
        lane = road.lanes.get(key)
        if bool(is_red) and key in on_route and lane is not None and lane.kind == LANE_CONNECTOR:
            out.append((key, lane.polygon))
    return out


def build_scene_cache(window: SceneWindow, road: RoadMap, config: CacheConfig = CacheConfig()) -> dict[str, Any]:
    """The interchange scenario of one scene window.

    The ``map`` entries are shared with ``road.interchange_memo`` (scenes of one city reuse them): treat the
    result as read-only, or deep-copy it before editing.
    """
    token = window.token
    if len(window.frames) - window.current_index < NUM_KEYFRAMES:
        raise CacheBuildError(f"token {token}: v1.1 caching needs 10 future frames (5 s), the window has "
                              f"{len(window.frames) - window.current_index - 1}")
    frame = window.current_frame
    ego = ego_dict(frame)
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
                            metric=config.reference_metric)

    scenario: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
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
        "observation": interpolate_observation(window.frames[window.current_index:]),
    }
    if config.include_red_lights:
        scenario["red_lights"] = red_light_steps(window.frames[window.current_index:])
    if config.include_candidate:
        human = window.get_future_trajectory(NUM_CANDIDATE_POSES)
        scenario["candidate"] = {"interval_s": 0.5, "poses": human.tolist()}
    return scenario
