"""What a driver sees and does in a scene, read from the logs and the map: the ground truth of the mini-VLM's QA.

`scene_facts(window, road)` reads one scene window (any OpenScene-format log: the synthetic world's or a real
one) and the city's road map, and returns `SceneFacts`: plain numbers and labels, no text. The text (questions
and answers) is written by `diffadapter_agent.pretrain.qa`.

Definitions (all choices of this project; distances in metres, speeds in m/s, angles in radians):

* **route path**: PDM-Closed's centerline (`cache.centerline`): the baselines of the lanes and lane connectors
  the route takes from the ego's starting lane. ``s_ego`` is the rear axle's projection on it.
* **road ahead**: the heading change of the route path over [s_ego, s_ego + 20] (near) and
  [s_ego + 20, s_ego + 50] (far); positive = to the left.
* **route ahead** (numbers): the route path's poses at `ROUTE_AHEAD` metres of arc past ``s_ego``, in the ego's
  rear-axle frame (x forward, y left, heading); a path that ends sooner holds its last pose.
* **junction ahead**: the first lane connector of the route path that starts within `JUNCTION_RANGE` ahead
  (or the connector the ego is on: distance 0); its turn is the heading change along its baseline; it is
  signalised when the frame's ``traffic_lights`` list it, and then ``light_red`` is its ``is_red`` flag.
* **in path**: an annotated object whose centre lies within `PATH_HALF_WIDTH` + half its width of the route path,
  ahead of the ego's front bumper and within `OBJECT_RANGE` (gap = arc length of its centre minus the front
  bumper minus half its length, floored at 0).
* **lead vehicle**: the nearest vehicle in path; **closing** when the ego is faster than its speed along the path
  by more than `CLOSING_SPEED`; its **closing speed** is the ego's speed minus the lead's speed along the path
  (negative when it pulls away). **stopped object**: the nearest object in path (vehicle, bicycle or static
  object) moving slower than `STOPPED_SPEED`.
* **lanes**: the lanes of the starting lane's roadblock, ordered left to right by their lateral offset at the
  ego; 0 lanes when the ego is on a lane connector (inside a junction).
* **pedestrians / cyclists**: annotated pedestrians / bicycles within `NEAR_RANGE` of the rear axle and inside
  the front camera's horizontal field of view (|bearing| < `CAMERA_HALF_FOV`).
* **meta-action** of the logged (expert) future over 4 s: longitudinal "stop" (ends below `STOPPED_SPEED`,
  starts above it), "wait" (below at both ends), "slow down" / "speed up" (end speed differs from the current
  speed by more than `SPEED_CHANGE`), else "keep speed"; lateral "turn left/right" (the route's junction turn,
  when the future pose at 4 s has passed that connector's start), "change lane left/right" (the future pose at
  4 s lies more than `LANE_CHANGE_OFFSET` beside the route path), else "follow lane".
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import shapely

from pdms.config import CANDIDATE_SAMPLING, PACIFICA
from pdms.se2 import global_to_local, normalize_angle

from .cache.centerline import Path, centerline_poses, starting_lane
from .cache.drivable import build_drivable_map
from .cache.pdm_closed import ego_centre, ego_footprint
from .cache.roadmap import LANE_CONNECTOR, RoadMap
from .cache.route import correct_route, load_route, route_lane_ids
from .logs import frame_ego_pose, frame_objects_global
from .scenes import SceneWindow

__all__ = ["SceneFacts", "scene_facts", "EGO_REAR_TO_FRONT"]

EGO_REAR_TO_FRONT = PACIFICA.front_length  # [m] rear axle -> front bumper
PATH_HALF_WIDTH = 1.2  # [m] half width of the ego's corridor along the route path (plus the object's half width)
OBJECT_RANGE = 60.0  # [m] farthest gap of a lead vehicle / stopped object
JUNCTION_RANGE = 60.0  # [m] farthest junction entry reported
NEAR_RANGE = 40.0  # [m] pedestrians / cyclists counted within this distance
CAMERA_HALF_FOV = 0.556  # [rad] half the horizontal field of view of CAM_F0 (63.7 deg)
CLOSING_SPEED = 1.0  # [m/s]
ROUTE_AHEAD = (5.0, 10.0, 20.0, 30.0, 40.0)  # [m] arc lengths past the ego at which the route's poses are read
STOPPED_SPEED = 0.5  # [m/s]
SPEED_CHANGE = 1.5  # [m/s] over the 4 s horizon
LANE_CHANGE_OFFSET = 1.75  # [m] half a lane
FUTURE_POSES = CANDIDATE_SAMPLING.num_poses  # 4 s at 2 Hz
STATIC_KINDS = ("traffic_cone", "barrier", "czone_sign", "generic_object")


@dataclass(frozen=True)
class SceneFacts:
    """Ground truth of one scene (current frame), see the module docstring for each definition."""

    token: str
    speed: float  # [m/s] current ego speed
    lead_gap: float | None  # [m] gap to the lead vehicle; None: no vehicle in path within range
    lead_closing: bool  # ego faster than the lead by more than CLOSING_SPEED
    road_near: float  # [rad] heading change of the route path over the next 20 m (+ left)
    road_far: float  # [rad] ... over 20-50 m ahead
    junction_gap: float | None  # [m] arc length to the next junction connector (0: inside one); None: none
    junction_turn: float  # [rad] heading change through that connector (0 when none)
    signalised: bool  # the junction connector has a traffic light in this frame
    light_red: bool  # ... and it is red
    num_lanes: int  # lanes of the ego's roadblock (0 inside a junction)
    ego_lane: int  # 1-based from the left (0 inside a junction)
    pedestrians: int  # in the camera's view within NEAR_RANGE
    cyclists: int
    stopped_gap: float | None  # [m] gap to the nearest stopped object in path; None: none
    stopped_kind: str  # "vehicle" | "obstacle" | "" (none)
    longitudinal: str  # "keep speed" | "slow down" | "speed up" | "stop" | "wait"
    lateral: str  # "follow lane" | "turn left" | "turn right" | "change lane left" | "change lane right"
    # (len(ROUTE_AHEAD), 3) route path poses (x [m], y [m], heading [rad]) in the ego frame; () when not read
    route_ahead: tuple = ()
    lead_closing_speed: float | None = None  # [m/s] ego speed - lead speed along the path; None: no lead

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _route_path(window: SceneWindow, road: RoadMap) -> tuple[Path, list, np.ndarray]:
    """The route centerline (PDM-Closed's), its lanes, and the rear-axle pose."""
    frame = window.current_frame
    rear_axle = frame_ego_pose(frame)
    route = correct_route(road, rear_axle, load_route(road, frame["roadblock_ids"], window.token))
    lanes = route_lane_ids(road, route)
    centre = ego_centre(rear_axle)
    drivable = build_drivable_map(road, float(centre[0]), float(centre[1]), 60.0)
    start = starting_lane(road, rear_axle, lanes, drivable.intersects_point(rear_axle[0], rear_axle[1]),
                          shapely.Point(centre), ego_footprint(rear_axle))
    poses, plan = centerline_poses(road, start, route, lanes)
    return Path(poses), plan, rear_axle


def _heading_change(path: Path, s0: float, s1: float) -> float:
    a, b = path.interpolate(np.array([s0, s1]))
    return float(normalize_angle(b[2] - a[2]))


def _lateral(path: Path, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and signed lateral offset (+ left) of points (N, 2) from the path."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(path.project(xy), dtype=np.float64).reshape(-1)
    foot = path.interpolate(s)
    d = xy - foot[:, :2]
    lat = -np.sin(foot[:, 2]) * d[:, 0] + np.cos(foot[:, 2]) * d[:, 1]
    return s, lat


def _lanes_of_block(road: RoadMap, lane, rear_axle: np.ndarray) -> tuple[int, int]:
    if lane.kind == LANE_CONNECTOR:
        return 0, 0
    lanes = road.block_lanes(lane.block_id)
    c, s = np.cos(rear_axle[2]), np.sin(rear_axle[2])
    offsets = []
    for candidate in lanes:
        xy = candidate.baseline[:, :2]
        k = int(np.argmin(np.hypot(xy[:, 0] - rear_axle[0], xy[:, 1] - rear_axle[1])))
        dx, dy = xy[k] - rear_axle[:2]
        offsets.append(-s * dx + c * dy)  # + left
    order = [lanes[i].id for i in np.argsort(offsets)[::-1]]
    return len(lanes), order.index(lane.id) + 1


def scene_facts(window: SceneWindow, road: RoadMap) -> SceneFacts:
    """The ground truth of `window`'s current frame (module docstring); `road` is the frame's city map."""
    frame = window.current_frame
    path, plan, rear_axle = _route_path(window, road)
    s_ego = float(path.project(rear_axle[:2]))
    speed = float(np.hypot(*np.asarray(frame["ego_dynamic_state"][:2], dtype=np.float64)))
    road_near = _heading_change(path, s_ego, s_ego + 20.0)
    road_far = _heading_change(path, s_ego + 20.0, s_ego + 50.0)
    ahead = global_to_local(path.interpolate(s_ego + np.asarray(ROUTE_AHEAD)), rear_axle)  # (5, 3)
    route_ahead = tuple(tuple(float(v) for v in pose) for pose in ahead)

    # junction: the first lane connector of the plan ending after the ego and starting within range
    lights = {str(lane_id): bool(red) for lane_id, red in frame.get("traffic_lights", [])}
    junction_gap, junction_turn, junction_start, signalised, light_red = None, 0.0, None, False, False
    start_s = 0.0
    for lane in plan:
        end_s = start_s + lane.length
        if lane.kind == LANE_CONNECTOR and end_s > s_ego and start_s - s_ego <= JUNCTION_RANGE:
            junction_gap = max(0.0, start_s - s_ego)
            junction_start = start_s
            junction_turn = float(normalize_angle(np.unwrap(lane.baseline[:, 2])[-1] - lane.baseline[0, 2]))
            signalised = lane.id in lights
            light_red = lights.get(lane.id, False)
            break
        start_s = end_s
    num_lanes, ego_lane = _lanes_of_block(road, plan[0], rear_axle)

    # objects
    objects = frame_objects_global(frame)
    lead_gap, lead_closing, lead_closing_speed, stopped_gap, stopped_kind = None, False, None, None, ""
    pedestrians = cyclists = 0
    if len(objects):
        s_obj, lat = _lateral(path, objects.poses[:, :2])
        heading = path.interpolate(s_obj)[:, 2]
        along = objects.velocities[:, 0] * np.cos(heading) + objects.velocities[:, 1] * np.sin(heading)
        moving = np.hypot(objects.velocities[:, 0], objects.velocities[:, 1])
        gaps = s_obj - s_ego - EGO_REAR_TO_FRONT - objects.sizes[:, 0] / 2
        in_path = ((np.abs(lat) < PATH_HALF_WIDTH + objects.sizes[:, 1] / 2) & (s_obj > s_ego + EGO_REAR_TO_FRONT)
                   & (gaps < OBJECT_RANGE) & (s_obj < path.length - 1e-3))
        names = np.asarray(objects.names)
        vehicles = np.flatnonzero(in_path & (names == "vehicle"))
        if len(vehicles):
            i = vehicles[np.argmin(gaps[vehicles])]
            lead_gap = float(max(gaps[i], 0.0))
            lead_closing_speed = float(speed - along[i])
            lead_closing = bool(lead_closing_speed > CLOSING_SPEED)
        still = np.flatnonzero(in_path & (moving < STOPPED_SPEED) & (names != "pedestrian"))
        if len(still):
            i = still[np.argmin(gaps[still])]
            stopped_gap = float(max(gaps[i], 0.0))
            stopped_kind = "obstacle" if names[i] in STATIC_KINDS else "vehicle"
        c, s = np.cos(rear_axle[2]), np.sin(rear_axle[2])
        d = objects.poses[:, :2] - rear_axle[:2]
        x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        seen = (x > 0) & (np.abs(np.arctan2(y, x)) < CAMERA_HALF_FOV) & (np.hypot(x, y) < NEAR_RANGE)
        pedestrians = int(np.sum(seen & (names == "pedestrian")))
        cyclists = int(np.sum(seen & (names == "bicycle")))

    # the expert's meta-action over the next 4 s
    future = window.get_future_trajectory(FUTURE_POSES)  # (8, 3) relative to the rear axle
    end_speed = float(np.hypot(*(future[-1, :2] - future[-2, :2]))) / 0.5
    if end_speed < STOPPED_SPEED:
        longitudinal = "wait" if speed < STOPPED_SPEED else "stop"
    elif end_speed < speed - SPEED_CHANGE:
        longitudinal = "slow down"
    elif end_speed > speed + SPEED_CHANGE:
        longitudinal = "speed up"
    else:
        longitudinal = "keep speed"
    c, s = np.cos(rear_axle[2]), np.sin(rear_axle[2])
    end_xy = rear_axle[:2] + np.array([c * future[-1, 0] - s * future[-1, 1], s * future[-1, 0] + c * future[-1, 1]])
    s_end, lat_end = _lateral(path, end_xy[None])
    lateral = "follow lane"
    if junction_start is not None and s_end[0] > junction_start and abs(junction_turn) > 0.5:
        lateral = "turn left" if junction_turn > 0 else "turn right"
    elif abs(lat_end[0]) > LANE_CHANGE_OFFSET:
        lateral = "change lane left" if lat_end[0] > 0 else "change lane right"
    return SceneFacts(token=window.token, speed=speed, lead_gap=lead_gap, lead_closing=lead_closing,
                      road_near=road_near, road_far=road_far, junction_gap=junction_gap,
                      junction_turn=junction_turn, signalised=signalised, light_red=light_red,
                      num_lanes=num_lanes, ego_lane=ego_lane, pedestrians=pedestrians, cyclists=cyclists,
                      stopped_gap=stopped_gap, stopped_kind=stopped_kind, longitudinal=longitudinal,
                      lateral=lateral, route_ahead=route_ahead, lead_closing_speed=lead_closing_speed)
