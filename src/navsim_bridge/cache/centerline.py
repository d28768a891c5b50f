"""Starting lane, lane-level Dijkstra and the route centerline path (NAVSIM v1.1 PDM-Closed internals).

* :func:`starting_lane` (``_get_starting_lane``): the on-route lanes / connectors of the drivable map that
  intersect the rear-axle point; the one whose closest baseline vertex has the smallest heading error wins.
  Fallback: the first route lane containing the ego centre, else the route lane whose polygon is closest to the
  ego footprint (route order, the first containing lane ends the scan as in NAVSIM).
* :func:`dijkstra_lanes` (``utils/graph_search/dijkstra.py``): from the starting lane over route lanes only,
  edge cost = the next lane's baseline length, initial cost 1, goal = a lane of the target block (the last of the
  30 route blocks from the starting lane's block); not found -> the cheapest of the deepest expanded lanes.
  Ties resolve like NAVSIM's list-based queue (first minimum in insertion order).
* :class:`Path` (``PDMPath``): the concatenated baseline discrete paths, heading unwrapped, cumulative arc
  length, ``project`` / ``interpolate`` (distance clipped to [1e-5, length]) / ``substring``.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import shapely

from pdms.se2 import normalize_angle

from .roadmap import MapLane, RoadMap

SEARCH_DEPTH = 30  # route blocks considered by the centerline search


class Path:
    """A polyline of poses ``(N, 3)`` parameterised by arc length (NAVSIM's ``PDMPath``)."""

    def __init__(self, poses: np.ndarray):
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 2:
            raise ValueError(f"a path needs (N >= 2, 3) poses, got shape {poses.shape}")
        self.discrete = poses  # as given (headings wrapped)
        self.states = poses.copy()
        self.states[:, 2] = np.unwrap(self.states[:, 2])
        step = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
        self.progress = np.concatenate([[0.0], np.cumsum(step)])
        self.linestring = shapely.LineString(poses[:, :2])

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def project(self, xy: np.ndarray) -> np.ndarray | float:
        """Arc length of the closest point for points ``(..., 2)``."""
        xy = np.asarray(xy, dtype=np.float64)
        return shapely.line_locate_point(self.linestring, shapely.points(xy))

    def interpolate(self, distances: np.ndarray | float) -> np.ndarray:
        """Poses ``(..., 3)`` at arc lengths clipped to [1e-5, length]; heading wrapped to [-pi, pi]."""
        s = np.clip(np.asarray(distances, dtype=np.float64), 1e-5, self.length)
        out = np.stack([np.interp(s, self.progress, self.states[:, c]) for c in range(3)], axis=-1)
        out[..., 2] = normalize_angle(out[..., 2])
        return out

    def substring(self, start: float, end: float) -> shapely.LineString:
        """Vertices with progress in [start, end] (NAVSIM's ``PDMPath.substring``), else shapely's substring."""
        start = float(np.clip(start, 0.0, self.length))
        end = float(np.clip(end, 0.0, self.length))
        inside = (start <= self.progress) & (self.progress <= end)
        if inside.sum() > 1:
            return shapely.LineString(self.states[inside, :2])
        from shapely.ops import substring

        return substring(self.linestring, start, end)

    def offset(self, lateral: float) -> "Path":
        """The path moved ``lateral`` metres to the left of each vertex's heading (``parallel_discrete_path``)."""
        p = self.discrete
        theta = p[:, 2] + np.pi / 2
        return Path(np.column_stack([p[:, 0] + np.cos(theta) * lateral, p[:, 1] + np.sin(theta) * lateral, p[:, 2]]))


# --------------------------------------------------------------------------------------------------------------
# Starting lane


def _heading_error_at_closest(lane: MapLane, pose: np.ndarray) -> float:
    dist = np.hypot(lane.baseline[:, 0] - pose[0], lane.baseline[:, 1] - pose[1])
    return float(abs(normalize_angle(lane.baseline[int(np.argmin(dist)), 2] - pose[2])))


def starting_lane(
    road: RoadMap,
    rear_axle: np.ndarray,
    route_lanes: Sequence[str],
    lanes_at_rear_axle: Sequence[str],
    ego_centre: shapely.Point,
    ego_footprint: shapely.Polygon,
) -> MapLane:
    """The lane PDM-Closed starts its centerline from.

    ``lanes_at_rear_axle``: drivable-map tokens whose polygon intersects the rear-axle point (drivable-map order).
    """
    route_set = set(route_lanes)
    on_route = [road.lanes[t] for t in lanes_at_rear_axle if t in route_set and t in road.lanes]
    if on_route:
        errors = [_heading_error_at_closest(lane, rear_axle) for lane in on_route]
        return on_route[int(np.argmin(errors))]
    best, best_dist = None, np.inf
    for lane_id in route_lanes:
        lane = road.lanes[lane_id]
        if lane.polygon.contains(ego_centre):
            return lane
        dist = lane.polygon.distance(ego_footprint)
        if dist < best_dist:
            best, best_dist = lane, dist
    if best is None:
        raise ValueError("no route lane to start the centerline from")
    return best


# --------------------------------------------------------------------------------------------------------------
# Dijkstra


def dijkstra_lanes(road: RoadMap, start: MapLane, candidate_ids: Sequence[str], target_block: str) -> tuple[list[MapLane], bool]:
    """Lane plan from ``start`` to a lane of ``target_block`` over the candidate lanes (NAVSIM's Dijkstra)."""
    candidates = set(candidate_ids)
    parent: dict[str, MapLane | None] = {start.id: None}
    queue: list[MapLane] = [start]
    frontier: list[str] = [start.id]
    dist: list[float] = [1.0]
    depth: list[int] = [1]
    expanded: list[MapLane] = []
    expanded_ids: set[str] = set()
    expanded_dist: list[float] = []
    expanded_depth: list[int] = []
    end, found = start, False
    while queue:
        idx = int(np.argmin(dist))  # first minimum, as min((val, idx)) over the list
        current, current_dist, current_depth = queue[idx], dist[idx], depth[idx]
        del queue[idx], frontier[idx], dist[idx], depth[idx]
        if current.block_id == target_block:
            end, found = current, True
            break
        expanded.append(current)
        expanded_ids.add(current.id)
        expanded_dist.append(current_dist)
        expanded_depth.append(current_depth)
        for next_id in current.outgoing:
            if next_id not in candidates or next_id not in road.lanes:
                continue
            nxt = road.lanes[next_id]
            alt = current_dist + nxt.length
            if next_id not in expanded_ids and next_id not in frontier:
                parent[next_id] = current
                queue.append(nxt)
                frontier.append(next_id)
                dist.append(alt)
                depth.append(current_depth + 1)
            elif next_id in frontier:
                k = frontier.index(next_id)
                if alt < dist[k]:
                    parent[next_id] = current
                    dist[k] = alt
                    depth[k] = current_depth + 1
    if not found:
        deepest = max(expanded_depth)
        at_depth = [i for i, d in enumerate(expanded_depth) if d == deepest]
        end = expanded[min(at_depth, key=lambda i: (expanded_dist[i], at_depth.index(i)))]
    plan = [end]
    while parent[plan[-1].id] is not None:
        plan.append(parent[plan[-1].id])
    plan.reverse()
    return plan, found


def centerline_poses(
    road: RoadMap, start: MapLane, route_blocks: Sequence[str], route_lanes: Sequence[str]
) -> tuple[np.ndarray, list[MapLane]]:
    """Concatenated baseline poses ``(N, 3)`` of the Dijkstra plan, and the plan itself."""
    blocks = list(route_blocks)
    start_idx = blocks.index(start.block_id) if start.block_id in blocks else 0
    window = blocks[start_idx : start_idx + SEARCH_DEPTH]
    plan, _ = dijkstra_lanes(road, start, route_lanes, window[-1])
    return np.concatenate([lane.baseline for lane in plan], axis=0), plan
