"""Route roadblocks as PDM-Closed sees them: loading, roadblock correction, route lanes (NAVSIM v1.1).

Reproduces ``abstract_pdm_planner._load_route_dicts`` and ``utils/route_utils.route_roadblock_correction``:

1. the current frame's ``roadblock_ids`` are de-duplicated (order kept); each id is a ROADBLOCK, else a
   ROADBLOCK_CONNECTOR (an id that is neither raises :class:`RouteError`; NAVSIM crashes with AttributeError);
2. *starting block*: blocks intersecting a +-1 m square around the rear axle (else the nearest block of each of
   the two layers); for each of their lanes the closest baseline vertex gives a distance and a heading error; a
   block qualifies per lane with heading error < pi/4 and distance < 3 m; on-route qualifying blocks are preferred
   (smallest distance), then off-route qualifying ones, else the block with the smallest lane distance;
3. *fix 1*: a starting block off the route is joined by a backward BFS from the first route block to any
   candidate (depth 15, prepended), else by a forward BFS from the starting block to one of the first three
   route blocks (depth 30, spliced in place of the route up to the block it reached);
4. *fix 2*: consecutive route blocks that are not linked are joined by a forward BFS (depth 30); the
   intermediate blocks are inserted when the path found has at least 3 blocks;
5. *fix 3*: the route is cut at the first roadblock connector whose polygon overlaps an earlier connector by
   more than 1 m^2 (a loop).

The BFS is NAVSIM's level-order search with depth markers (``BreadthFirstSearchRoadBlock``), including its
path reconstruction through ``(id, depth)`` parents, so that ties resolve the same way.
"""
from __future__ import annotations

from collections import deque
from typing import Sequence

import numpy as np
import shapely

from pdms.se2 import normalize_angle

from .roadmap import BLOCK_LAYERS, ROADBLOCK_CONNECTOR, MapBlock, RoadMap

HEADING_ERROR_THRESHOLD = np.pi / 4  # rad
DISPLACEMENT_ERROR_THRESHOLD = 3.0  # m
CANDIDATE_RADIUS = 1.0  # m, half side of the query square
SEARCH_DEPTH_BACKWARD = 15
SEARCH_DEPTH_FORWARD = 30
LOOP_OVERLAP_AREA = 1.0  # m^2


class RouteError(ValueError):
    """A route roadblock id is not in the map, or the route is empty."""


def load_route(road: RoadMap, roadblock_ids: Sequence[str], token: str = "?") -> list[str]:
    """De-duplicated route block ids (order kept), each checked against the map."""
    route = list(dict.fromkeys(str(i) for i in roadblock_ids))
    if not route:
        raise RouteError(f"token {token}: empty route (roadblock_ids)")
    for block_id in route:
        if road.block(block_id) is None:
            raise RouteError(
                f"token {token}: route roadblock {block_id} is neither a roadblock nor a roadblock connector of map "
                f"{road.name}"
            )
    return route


def route_lane_ids(road: RoadMap, route: Sequence[str]) -> list[str]:
    """Interior lanes / lane connectors of the route blocks, in route order (PDM's ``_route_lane_dict`` keys)."""
    lanes: dict[str, None] = {}
    for block_id in route:
        for lane_id in road.blocks[block_id].lane_ids:
            lanes.setdefault(lane_id, None)
    return list(lanes)


# --------------------------------------------------------------------------------------------------------------
# Starting block


def _closest_vertex_errors(baseline: np.ndarray, pose: np.ndarray) -> tuple[float, float]:
    dist = np.hypot(baseline[:, 0] - pose[0], baseline[:, 1] - pose[1])
    k = int(np.argmin(dist))
    return float(dist[k]), float(abs(normalize_angle(baseline[k, 2] - pose[2])))


def starting_block_candidates(road: RoadMap, rear_axle: np.ndarray, route: Sequence[str]) -> tuple[str, list[str]]:
    """(best block id, candidate ids) for the rear-axle pose ``(3,)``."""
    x, y = float(rear_axle[0]), float(rear_axle[1])
    candidates = [i for layer in BLOCK_LAYERS for i in road.proximal(layer, x, y, CANDIDATE_RADIUS)]
    if not candidates:
        candidates = [i for layer in BLOCK_LAYERS if (i := road.nearest(layer, x, y)) is not None]
    if not candidates:
        raise RouteError(f"no roadblock anywhere near the ego at ({x:.1f}, {y:.1f}) in map {road.name}")
    on_route_set = set(route)
    on_route, on_route_err, off_route, off_route_err, block_err = [], [], [], [], []
    for block_id in candidates:
        best_dist = np.inf
        for lane in road.block_lanes(block_id):
            dist, heading_err = _closest_vertex_errors(lane.baseline, rear_axle)
            best_dist = min(best_dist, dist)
            if heading_err < HEADING_ERROR_THRESHOLD and dist < DISPLACEMENT_ERROR_THRESHOLD:
                if block_id in on_route_set:
                    on_route.append(block_id)
                    on_route_err.append(dist)
                else:
                    off_route.append(block_id)
                    off_route_err.append(dist)
        block_err.append(best_dist)
    if on_route:
        return on_route[int(np.argmin(on_route_err))], on_route
    if off_route:
        return off_route[int(np.argmin(off_route_err))], off_route
    return candidates[int(np.argmin(block_err))], candidates


# --------------------------------------------------------------------------------------------------------------
# Breadth-first search over blocks


def bfs_blocks(
    road: RoadMap, start_id: str, targets: Sequence[str], max_depth: int, forward: bool = True
) -> tuple[list[str], bool]:
    """NAVSIM's level-order BFS; returns (path ids start -> end for forward, end -> start for backward, found)."""
    start = road.block(start_id)
    if start is None:
        raise RouteError(f"route search: block {start_id} is not in map {road.name}")
    target_set = set(targets)
    queue: deque[MapBlock | None] = deque([start, None])
    parent: dict[tuple[str, int], MapBlock | None] = {(start.id, 1): None}
    end, end_depth, depth, found = start, 1, 1, False
    while queue:
        current = queue.popleft()
        if depth > max_depth:
            break
        if current is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if current.id in target_set and depth <= max_depth:
            end, end_depth, found = current, depth, True
            break
        for next_id in current.outgoing if forward else current.incoming:
            nxt = road.block(next_id)
            if nxt is None:
                continue
            queue.append(nxt)
            parent[(nxt.id, depth + 1)] = current
            end, end_depth = nxt, depth + 1
    path = [end.id]
    node, d = end, end_depth
    while parent.get((node.id, d)) is not None:
        node = parent[(node.id, d)]
        d -= 1
        path.append(node.id)
    if forward:
        path.reverse()
    return path, found


# --------------------------------------------------------------------------------------------------------------
# Correction


def _fix_start(road: RoadMap, route: list[str], start_id: str, candidate_ids: list[str]) -> list[str]:
    if start_id in route:
        return route
    path, found = bfs_blocks(road, route[0], candidate_ids, SEARCH_DEPTH_BACKWARD, forward=False)
    if found:
        return path[:-1] + route
    path, found = bfs_blocks(road, start_id, route[:3], SEARCH_DEPTH_FORWARD, forward=True)
    if found:
        end_idx = route.index(path[-1])
        return path + route[end_idx + 1 :]
    return route


def _fix_gaps(road: RoadMap, route: list[str]) -> list[str]:
    inserts: dict[int, list[str]] = {}
    for i in range(len(route) - 1):
        if route[i] in road.blocks[route[i + 1]].incoming:
            continue
        path, found = bfs_blocks(road, route[i], [route[i + 1]], SEARCH_DEPTH_FORWARD, forward=True)
        if found and len(path) >= 3:
            inserts[i] = path[1:-1]
    fixed: list[str] = []
    for i, block_id in enumerate(route):
        fixed.append(block_id)
        fixed.extend(inserts.get(i, []))
    return fixed


def remove_route_loops(road: RoadMap, route: list[str]) -> list[str]:
    """Cut the route before the first connector overlapping an earlier connector by more than 1 m^2."""
    seen: list[shapely.Geometry] = []
    for idx, block_id in enumerate(route):
        block = road.blocks[block_id]
        if block.kind != ROADBLOCK_CONNECTOR:
            continue
        if seen and idx > 0:
            overlaps = shapely.area(shapely.intersection(np.array(seen, dtype=object), block.polygon))
            if np.any(overlaps > LOOP_OVERLAP_AREA):
                return route[:idx]
        seen.append(block.polygon)
    return route


def correct_route(road: RoadMap, rear_axle: np.ndarray, route: Sequence[str]) -> list[str]:
    """The corrected route block ids (fixes 1-3) for the ego rear-axle pose ``(3,)``."""
    route = list(route)
    start_id, candidate_ids = starting_block_candidates(road, rear_axle, route)
    route = _fix_start(road, route, start_id, candidate_ids)
    route = _fix_gaps(road, route)
    route = remove_route_loops(road, route)
    return list(dict.fromkeys(route))
