"""Footprints, the map index, the observation object table, ego areas and bulk overlap queries.

Geometry follows nuPlan / NAVSIM exactly where a boundary decision depends on it:

* box corners are ``centre + lat * (cos(h + pi/2), sin(h + pi/2)) + lon * (cos h, sin h)`` in the order
  front-left, rear-left, rear-right, front-right (then the centre), polygons ring FL -> RL -> RR -> FR;
* point-in-polygon is strict (GEOS ``contains``: a point on an edge is outside);
* overlaps are GEOS ``intersects`` (touching counts).

Bulk queries replace NAVSIM's per-step STRtree loops: bounding boxes are compared in numpy for every
(footprint, object-of-the-same-frame) or (state, map polygon) pair at once; the surviving pairs are decided
by exact numpy tests (separating axes for two rectangles, half-planes of an enclosing convex quad for a
point) unless they lie within 1e-6 m of the boundary, and only those undecided pairs go to GEOS. Results
are GEOS's in every case (tests/pdms/test_geometry.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
import shapely

from .config import AGENT_TYPES, DRIVABLE_TYPES, LANE_TYPES, PACIFICA, RED_LIGHT_MARKER
from .se2 import POINT, StateIndex

if TYPE_CHECKING:  # pragma: no cover
    from .scenario import MapObject, Observation

FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = range(5)
MULTIPLE_LANES, NON_DRIVABLE_AREA, ONCOMING_TRAFFIC = range(3)


def box_coords(centers: np.ndarray, headings: np.ndarray, half_length, half_width) -> np.ndarray:
    """Corners and centre (..., 5, 2) of boxes with centres (..., 2) and headings (...)."""
    half_length = np.asarray(half_length, dtype=np.float64)[..., None]
    half_width = np.asarray(half_width, dtype=np.float64)[..., None]
    cos, sin = np.cos(headings)[..., None], np.sin(headings)[..., None]
    lat_dir = np.stack([np.cos(headings + np.pi / 2.0), np.sin(headings + np.pi / 2.0)], axis=-1)
    lon_dir = np.concatenate([cos, sin], axis=-1)

    def corner(lon_sign: float, lat_sign: float) -> np.ndarray:
        return centers + ((lat_sign * half_width) * lat_dir + (lon_sign * half_length) * lon_dir)

    return np.stack([corner(1, 1), corner(-1, 1), corner(-1, -1), corner(1, -1), centers], axis=-2)


def ego_coords(states: np.ndarray) -> np.ndarray:
    """Ego footprint corners and centre (P, T, 5, 2) of rear-axle states (P, T, >=3)."""
    headings = states[..., StateIndex.HEADING]
    offset = PACIFICA.rear_axle_to_center
    centers = states[..., POINT] + np.stack([offset * np.cos(headings), offset * np.sin(headings)], axis=-1)
    return box_coords(centers, headings, PACIFICA.half_length, PACIFICA.half_width)


def closed_ring(coords: np.ndarray) -> np.ndarray:
    """(..., 5, 2) ring FL, RL, RR, FR, FL from corners-and-centre coordinates."""
    ring = coords.copy()
    ring[..., CENTER, :] = ring[..., FRONT_LEFT, :]
    return ring


def _reduce_points(points: np.ndarray, ufunc) -> np.ndarray:
    """``ufunc.reduce`` over axis -2 of (..., n, 2) with n small, as n - 1 elementwise calls.

    (numpy reductions over a short trailing axis cost ~100 ns per outer element; this is ~100x faster.)
    """
    out = points[..., 0, :]
    for k in range(1, points.shape[-2]):
        out = ufunc(out, points[..., k, :])
    return out


def ring_bounds(ring: np.ndarray) -> np.ndarray:
    """(..., 4) xmin, ymin, xmax, ymax of rings (..., n, 2)."""
    return np.concatenate([_reduce_points(ring, np.minimum), _reduce_points(ring, np.maximum)], axis=-1)


# --------------------------------------------------------------------------------------------- map


@dataclass(frozen=True, eq=False)
class MapIndex:
    """Map polygons with their roles in v1.1 scoring, for one scene or several merged ones.

    Scene s owns polygons ``offsets[s] ... offsets[s] + counts[s] - 1``; points are only ever tested against
    polygons of their own scene.
    """

    polygons: np.ndarray  # (M,) shapely polygons (prepared for GEOS on first query)
    bounds: np.ndarray  # (M, 4)
    drivable: np.ndarray  # (M,) bool: ROADBLOCK, INTERSECTION, DRIVABLE_AREA, CARPARK_AREA
    lane: np.ndarray  # (M,) bool: LANE, LANE_CONNECTOR
    on_route: np.ndarray  # (M,) bool: lanes whose token is a route lane id
    intersection: np.ndarray  # (M,) bool: INTERSECTION
    offsets: np.ndarray  # (S,) first polygon of each scene
    counts: np.ndarray  # (S,) polygons of each scene
    half_planes: np.ndarray  # (M, 4, 3) unit normals and offsets of an enclosing convex quad
    exact_quad: np.ndarray  # (M,) bool: the polygon *is* that convex quad (no holes)

    @classmethod
    def build(cls, objects: Sequence["MapObject"], route_lane_ids: Sequence[str]) -> "MapIndex":
        return cls.build_many([(objects, route_lane_ids)])[0]

    @classmethod
    def build_many(cls, maps: Sequence[tuple[Sequence["MapObject"], Sequence[str]]]) -> list["MapIndex"]:
        """One index per (map objects, route lane ids), computed with one set of bulk calls for all of them
        (every quantity is per polygon, so the values equal separate builds)."""
        if not maps:
            return []
        counts = np.array([len(objects) for objects, _ in maps], dtype=np.int64)
        objects = [m for objs, _ in maps for m in objs]
        types = [m.type for m in objects]
        lane = np.array([t in LANE_TYPES for t in types], dtype=bool)
        on_route = np.array([m.token in route for objs, ids in maps for route in (set(ids),) for m in objs],
                            dtype=bool)
        polygons = np.empty(len(objects), dtype=object)
        polygons[:] = [m.polygon for m in objects]  # prepared for GEOS when first queried (_contains_xy)
        columns = dict(
            polygons=polygons,
            bounds=shapely.bounds(polygons).reshape(-1, 4),
            drivable=np.array([t in DRIVABLE_TYPES for t in types], dtype=bool),
            lane=lane,
            on_route=lane & on_route,
            intersection=np.array([t == "INTERSECTION" for t in types], dtype=bool),
            **_enclosing_quads(polygons),
        )
        ends = np.cumsum(counts)
        return [cls(offsets=np.zeros(1, dtype=np.int64), counts=counts[s : s + 1],
                    **{name: value[e - n : e] for name, value in columns.items()})
                for s, (n, e) in enumerate(zip(counts, ends))]

    @classmethod
    def merge(cls, indices: Sequence["MapIndex"]) -> "MapIndex":
        """One index over several scenes' maps (scene s = ``indices[s]``)."""
        if len(indices) == 1:
            return indices[0]
        sizes = np.array([len(i.polygons) for i in indices])
        offsets = np.cumsum(sizes) - sizes
        cat = lambda name: np.concatenate([getattr(i, name) for i in indices])  # noqa: E731
        return cls(polygons=cat("polygons"), bounds=np.concatenate([i.bounds for i in indices]).reshape(-1, 4),
                   drivable=cat("drivable"), lane=cat("lane"), on_route=cat("on_route"),
                   intersection=cat("intersection"), offsets=offsets, counts=sizes,
                   half_planes=np.concatenate([i.half_planes for i in indices]).reshape(-1, 4, 3),
                   exact_quad=cat("exact_quad"))

    @cached_property
    def bounds_by_column(self) -> np.ndarray:
        """(4, M) contiguous xmin, ymin, xmax, ymax."""
        return np.ascontiguousarray(self.bounds.T)

    @cached_property
    def planes_by_row(self) -> np.ndarray:
        """(12, M) contiguous copy of ``half_planes`` (edge-major: nx, ny, c per edge) for fast gathers."""
        return np.ascontiguousarray(self.half_planes.reshape(-1, 12).T)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N, M) bool: polygon m strictly contains point n, for points (N, 2) (single-scene index)."""
        inside = np.zeros((len(points), len(self.polygons)), dtype=bool)
        if len(points) == 0 or len(self.polygons) == 0:
            return inside
        x, y = points[:, 0:1], points[:, 1:2]
        b = self.bounds
        pi, mi = np.nonzero((x >= b[:, 0]) & (x <= b[:, 2]) & (y >= b[:, 1]) & (y <= b[:, 3]))
        inside[pi, mi] = _contains_xy(self.polygons[mi], points[pi, 0], points[pi, 1])
        return inside


def _contains_xy(polygons: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """GEOS strict containment, polygons prepared on first use (preparing is kept on the geometry object, and
    only the polygons that reach GEOS need it; the answer is the same prepared or not)."""
    shapely.prepare(polygons)
    return shapely.contains_xy(polygons, x, y)


HALF_PLANE_TOLERANCE = 1e-6  # [m] closer to an edge line than this: decided by GEOS


def _enclosing_quads(polygons: np.ndarray) -> dict:
    """Per polygon, 4 inward half-planes ``n . p >= c`` of a convex quad containing it (numpy only).

    A strictly convex 4-vertex polygon without holes is its own quad (``exact_quad``). Any other polygon
    gets the rectangle along the principal axis of its exterior vertices, each plane through the extreme
    vertex and then moved out by the tolerance: an outer bound only (no point outside the hull of a ring is
    inside it, valid polygon or not).
    """
    num = len(polygons)
    planes = np.zeros((num, 4, 3))
    planes[:, :, 2] = -np.inf  # "no constraint": n . p >= -inf
    exact = np.zeros(num, dtype=bool)
    if num == 0:
        return {"half_planes": planes, "exact_quad": exact}
    rings = shapely.get_exterior_ring(polygons)
    coords, which = shapely.get_coordinates(rings, return_index=True)
    counts = np.bincount(which, minlength=num)  # including the closing vertex

    # strictly convex quads: consecutive edge cross products all of one sign, clearly non-zero
    quad = (counts == 5) & (shapely.get_num_interior_rings(polygons) == 0)
    qidx = np.flatnonzero(quad)
    starts = np.cumsum(counts) - counts
    ring = coords[starts[qidx, None] + np.arange(4)[None, :]]  # (Q, 4, 2)
    edges = np.roll(ring, -1, axis=1) - ring
    lengths = np.hypot(edges[..., 0], edges[..., 1])
    nxt = np.roll(edges, -1, axis=1)
    cross = edges[..., 0] * nxt[..., 1] - edges[..., 1] * nxt[..., 0]
    scale = lengths * np.roll(lengths, -1, axis=1)
    ccw = (cross > 1e-9 * scale).all(axis=1)
    cw = (cross < -1e-9 * scale).all(axis=1)
    ok = ccw | cw
    ring = np.where(cw[:, None, None], ring[:, ::-1], ring)[ok]
    edges = np.roll(ring, -1, axis=1) - ring
    normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)
    normals /= np.hypot(normals[..., 0], normals[..., 1])[..., None]  # inward for counter-clockwise rings
    planes[qidx[ok], :, :2] = normals
    planes[qidx[ok], :, 2] = (normals * ring).sum(axis=-1)
    exact[qidx[ok]] = True

    # everything else: principal-axis rectangle through the extreme exterior vertices
    rest = ~exact & (counts > 0)
    # per-polygon sums over all vertices (those of the exact quads too: their results are not used), each
    # coordinate on its own, so that no (V, k) temporaries are made (V: hundreds of thousands in v2.2 maps)
    x, y, owner = coords[:, 0], coords[:, 1], which
    safe_n = np.maximum(counts.astype(np.float64), 1.0)
    dx = x - (np.bincount(owner, x, num) / safe_n)[owner]
    dy = y - (np.bincount(owner, y, num) / safe_n)[owner]
    sxx = np.bincount(owner, dx * dx, num)
    sxy = np.bincount(owner, dx * dy, num)
    syy = np.bincount(owner, dy * dy, num)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    cos, sin = np.cos(angle), np.sin(angle)
    u = np.stack([cos, sin], axis=1)
    v = np.stack([-sin, cos], axis=1)
    axes = np.stack([u, v, -u, -v], axis=1)  # (M, 4, 2) inward normals of the four sides
    # each vertex projected on its polygon's axes u and v (on -u, -v: the negatives, so their minima are
    # minus the maxima); owner is sorted (coordinates come polygon by polygon): segmented minima and maxima
    pu = cos[owner] * x + sin[owner] * y
    pv = -sin[owner] * x + cos[owner] * y
    lowest = np.full((num, 4), np.inf)
    if len(owner):
        first = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        at = owner[first]
        lowest[at, 0] = np.minimum.reduceat(pu, first)
        lowest[at, 1] = np.minimum.reduceat(pv, first)
        lowest[at, 2] = -np.maximum.reduceat(pu, first)
        lowest[at, 3] = -np.maximum.reduceat(pv, first)
    ridx = np.flatnonzero(rest & np.isfinite(lowest).all(axis=1))
    planes[ridx, :, :2] = axes[ridx]
    planes[ridx, :, 2] = lowest[ridx] - HALF_PLANE_TOLERANCE
    return {"half_planes": planes, "exact_quad": exact}


def _points_in_map(index: MapIndex, points: np.ndarray, polys: np.ndarray) -> np.ndarray:
    """Strict containment of points (H, 2) in polygons ``polys`` (H,): half-plane tests, GEOS when unsure."""
    px, py = points[:, 0], points[:, 1]
    planes = index.planes_by_row  # (12, M)
    lowest = None
    for k in range(4):
        dist = planes[3 * k][polys] * px + planes[3 * k + 1][polys] * py - planes[3 * k + 2][polys]
        lowest = dist if lowest is None else np.minimum(lowest, dist)
    outside = lowest < -HALF_PLANE_TOLERANCE
    inside = index.exact_quad[polys] & (lowest > HALF_PLANE_TOLERANCE)
    unsure = np.flatnonzero(~outside & ~inside)
    if len(unsure):
        inside[unsure] = _contains_xy(index.polygons[polys[unsure]], points[unsure, 0], points[unsure, 1])
    return inside


def ego_areas(
    coords: np.ndarray, states: np.ndarray, index: MapIndex, scene_of: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Ego-area flags (P, T, 3) and "rear axle in an intersection" (P, T) for footprints (P, T, 5, 2).

    Flags: multiple lanes (>= 2 lane polygons hold a corner and none holds all four), non-drivable area
    (a corner in no drivable polygon), oncoming traffic (centre in no on-route lane polygon).
    ``scene_of`` (P,) gives each proposal's scene in a merged index (default: all scene 0).

    Only the needed tests run: (state, polygon) pairs whose bounding boxes overlap, then per point and role
    (corners vs drivable and lane polygons, centre vs on-route lanes, rear axle vs intersections) the
    half-plane prefilter of :func:`_points_in_map` with GEOS for the undecided pairs; the flags are
    reduced from the sparse hits.
    """
    num_p, num_t = coords.shape[:2]
    num_s = num_p * num_t
    scene_of = np.zeros(num_p, dtype=np.int64) if scene_of is None else scene_of
    corners = coords[:, :, :4].reshape(num_s, 4, 2)
    centers = coords[:, :, CENTER].reshape(num_s, 2)
    rears = states[..., POINT].reshape(num_s, 2)
    multiple = np.zeros(num_s, dtype=bool)
    oncoming = np.ones(num_s, dtype=bool)
    in_intersection = np.zeros(num_s, dtype=bool)

    # (state, polygon) pairs whose bounding boxes overlap; the corners' box covers centre and rear axle
    lo, hi = _reduce_points(corners, np.minimum), _reduce_points(corners, np.maximum)
    bx0, by0, bx1, by1 = index.bounds_by_column
    state_scene = np.repeat(scene_of, num_t)
    si_parts, mi_parts = [], []
    for s in np.unique(state_scene) if len(index.polygons) else ():
        states_s = np.flatnonzero(state_scene == s) if len(index.offsets) > 1 else np.arange(num_s)
        first, count = int(index.offsets[s]), int(index.counts[s])
        cols = slice(first, first + count)
        l, h = lo[states_s], hi[states_s]
        near = (l[:, 0:1] <= bx1[cols]) & (h[:, 0:1] >= bx0[cols]) & (l[:, 1:2] <= by1[cols]) & (h[:, 1:2] >= by0[cols])
        a, b = np.nonzero(near)
        si_parts.append(states_s[a])
        mi_parts.append(b + first)
    si = np.concatenate(si_parts) if si_parts else np.zeros(0, dtype=np.int64)
    mi = np.concatenate(mi_parts) if mi_parts else np.zeros(0, dtype=np.int64)

    # corners vs drivable + lane polygons, centres vs on-route lanes, rear axles vs intersections
    sel = index.drivable[mi] | index.lane[mi]
    c_s, c_m = np.repeat(si[sel], 4), np.repeat(mi[sel], 4)
    c_k = np.tile(np.arange(4), int(sel.sum()))
    sel = index.on_route[mi]
    o_s, o_m = si[sel], mi[sel]
    sel = index.intersection[mi]
    r_s, r_m = si[sel], mi[sel]
    pts = np.concatenate([corners[c_s, c_k], centers[o_s], rears[r_s]]).reshape(-1, 2)
    inside = _points_in_map(index, pts, np.concatenate([c_m, o_m, r_m]).astype(np.int64))
    n_c, n_o = len(c_s), len(o_s)
    c_in, o_in, r_in = inside[:n_c], inside[n_c : n_c + n_o], inside[n_c + n_o :]

    hit = c_in & index.drivable[c_m]
    covered = np.zeros((num_s, 4), dtype=bool)
    covered[c_s[hit], c_k[hit]] = True
    non_drivable = ~(covered[:, 0] & covered[:, 1] & covered[:, 2] & covered[:, 3])
    hit = c_in & index.lane[c_m]
    if hit.any():
        keys, counts = np.unique(c_s[hit] * len(index.polygons) + c_m[hit], return_counts=True)
        key_state = keys // len(index.polygons)
        lanes_touched = np.bincount(key_state, minlength=num_s)
        lanes_full = np.bincount(key_state, weights=(counts == 4), minlength=num_s)
        multiple = (lanes_touched > 1) & (lanes_full == 0)
    oncoming[o_s[o_in]] = False
    in_intersection[r_s[r_in]] = True
    areas = np.stack([multiple, non_drivable, oncoming], axis=-1).reshape(num_p, num_t, 3)
    return areas, in_intersection.reshape(num_p, num_t)


# ------------------------------------------------------------------------------------- observation


@dataclass(frozen=True, eq=False)
class ObjectTable:
    """Observation rows as geometry plus NAVSIM's "unique object" (first occurrence) properties.

    May hold several scenes' observations merged: scene s owns frames ``frame_offset[s] ...
    frame_offset[s] + num_frames[s] - 1`` of ``frame_rows``; unique-object ids are global.
    """

    rings: np.ndarray  # (K, 5, 2) closed box rings of the rows (FL, RL, RR, FR, FL)
    bounds: np.ndarray  # (4, K) xmin, ymin, xmax, ymax
    boxes: np.ndarray  # (6, K) centre x, y, cos h, sin h, half length, half width
    uid: np.ndarray  # (K,) unique-object id of each row
    usable: np.ndarray  # (K,) bool: not a red-light marker, not in the initial ignore list
    frame_rows: np.ndarray  # (F, R) row indices per frame, -1 padded
    frame_offset: np.ndarray  # (S,) first frame of each scene
    num_frames: np.ndarray  # (S,) frames of each scene
    unique_is_agent: np.ndarray  # (U,) bool: first occurrence is a vehicle / pedestrian / bicycle
    unique_speed: np.ndarray  # (U,) |velocity| of the first occurrence [m/s]
    given_polygons: np.ndarray | None = None  # (K,) exact footprints given by the observation (NAVSIM caches)

    def polygons_of(self, rows: np.ndarray) -> np.ndarray:
        """Shapely polygons of ``rows`` (the observation's own footprints when it has them; otherwise built from
        the rings, only for the few rows whose contacts need GEOS)."""
        if self.given_polygons is not None:
            return self.given_polygons[rows]
        return shapely.polygons(self.rings[rows]) if len(rows) else np.empty(0, dtype=object)

    @cached_property
    def polygons(self) -> np.ndarray:
        """(K,) shapely polygons of all rows (the observation's own, or built from the rings on first use)."""
        if self.given_polygons is not None:
            return self.given_polygons
        return self.polygons_of(np.arange(len(self.uid)))

    @cached_property
    def frame_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Row bounds laid out per frame: xmin, ymin, xmax, ymax, each (F, R); empty or unusable slots get
        bounds that overlap nothing."""
        valid = self.frame_rows >= 0
        safe = np.where(valid, self.frame_rows, 0)
        if not len(self.uid):  # no rows at all
            empty = np.full(self.frame_rows.shape, np.inf)
            return empty, empty, -empty, -empty
        ok = valid & self.usable[safe]
        bounds = self.bounds
        return (np.where(ok, bounds[0][safe], np.inf), np.where(ok, bounds[1][safe], np.inf),
                np.where(ok, bounds[2][safe], -np.inf), np.where(ok, bounds[3][safe], -np.inf))

    @classmethod
    def build(cls, obs: "Observation") -> "ObjectTable":
        return cls.build_many([obs])[0]

    @classmethod
    def build_many(cls, observations: Sequence["Observation"]) -> list["ObjectTable"]:
        """One table per observation; the row geometry of all of them is computed with one set of bulk calls
        (it is per row, so the values equal separate builds)."""
        if not observations:
            return []
        rows = np.array([len(obs.tokens) for obs in observations], dtype=np.int64)
        poses = np.concatenate([obs.poses for obs in observations]).reshape(-1, 3)
        sizes = np.concatenate([obs.sizes for obs in observations]).reshape(-1, 3)
        num_rows = len(poses)
        coords = box_coords(poses[:, :2], poses[:, 2], sizes[:, 0] / 2.0, sizes[:, 1] / 2.0)
        ring = closed_ring(coords.reshape(num_rows, 5, 2))
        bounds = np.ascontiguousarray(ring_bounds(ring).T) if num_rows else np.zeros((4, 0))
        boxes = np.stack([poses[:, 0], poses[:, 1], np.cos(poses[:, 2]), np.sin(poses[:, 2]),
                          sizes[:, 0] / 2.0, sizes[:, 1] / 2.0]).reshape(6, num_rows)
        ends = np.cumsum(rows)
        return [cls._from_rows(obs, ring[e - n : e], np.ascontiguousarray(bounds[:, e - n : e]),
                               np.ascontiguousarray(boxes[:, e - n : e]))
                for obs, n, e in zip(observations, rows, ends)]

    @classmethod
    def _from_rows(cls, obs: "Observation", rings: np.ndarray, bounds: np.ndarray,
                   boxes: np.ndarray) -> "ObjectTable":
        """The table of one observation given its rows' rings (K, 5, 2), bounds (4, K) and boxes (6, K)."""
        num_rows = len(obs.tokens)
        exact = obs.polygons is not None and num_rows > 0  # NAVSIM caches carry the footprints themselves
        if exact:
            bounds = np.ascontiguousarray(shapely.bounds(obs.polygons).T)
        uid_of: dict[str, int] = {}
        first_rows: list[int] = []
        uid = np.empty(num_rows, dtype=np.int64)
        for k, tok in enumerate(obs.tokens):
            if tok not in uid_of:
                uid_of[tok] = len(first_rows)
                first_rows.append(k)
            uid[k] = uid_of[tok]
        first = np.asarray(first_rows, dtype=np.int64)
        ignored = set(obs.collided_track_ids)
        usable = np.array([RED_LIGHT_MARKER not in t and t not in ignored for t in obs.tokens], dtype=bool)
        counts = np.bincount(obs.frame, minlength=obs.num_frames) if num_rows else np.zeros(obs.num_frames, int)
        frame_rows = np.full((obs.num_frames, max(int(counts.max(initial=0)), 1)), -1, dtype=np.int64)
        order = np.argsort(obs.frame, kind="stable")
        slot = np.arange(num_rows) - np.repeat(np.cumsum(counts) - counts, counts)
        frame_rows[obs.frame[order], slot] = order
        return cls(
            rings=rings,
            bounds=bounds,
            boxes=boxes,
            uid=uid,
            usable=usable,
            frame_rows=frame_rows,
            frame_offset=np.zeros(1, dtype=np.int64),
            num_frames=np.array([obs.num_frames], dtype=np.int64),
            unique_is_agent=np.array([obs.types[k] in AGENT_TYPES for k in first], dtype=bool),
            unique_speed=np.hypot(obs.velocities[first, 0], obs.velocities[first, 1]) if len(first) else np.zeros(0),
            given_polygons=obs.polygons if exact else None,
        )

    @classmethod
    def merge(cls, tables: Sequence["ObjectTable"]) -> "ObjectTable":
        """One table over several scenes' observations (scene s = ``tables[s]``)."""
        if len(tables) == 1:
            return tables[0]
        rows = np.array([len(t.uid) for t in tables])
        uniques = np.array([len(t.unique_speed) for t in tables])
        frames = np.array([t.frame_rows.shape[0] for t in tables])
        width = max(t.frame_rows.shape[1] for t in tables)
        row_off, uid_off = np.cumsum(rows) - rows, np.cumsum(uniques) - uniques
        frame_rows = np.full((int(frames.sum()), width), -1, dtype=np.int64)
        start = 0
        for t, off in zip(tables, row_off):
            f, r = t.frame_rows.shape
            frame_rows[start : start + f, :r] = np.where(t.frame_rows >= 0, t.frame_rows + off, -1)
            start += f
        return cls(
            rings=np.concatenate([t.rings for t in tables]).reshape(-1, 5, 2),
            bounds=np.concatenate([t.bounds for t in tables], axis=1),
            boxes=np.concatenate([t.boxes for t in tables], axis=1),
            uid=np.concatenate([t.uid + off for t, off in zip(tables, uid_off)]),
            usable=np.concatenate([t.usable for t in tables]),
            frame_rows=frame_rows,
            frame_offset=np.cumsum(frames) - frames,
            num_frames=np.concatenate([t.num_frames for t in tables]),
            unique_is_agent=np.concatenate([t.unique_is_agent for t in tables]),
            unique_speed=np.concatenate([t.unique_speed for t in tables]),
            given_polygons=(np.concatenate([t.polygons for t in tables])
                            if any(t.given_polygons is not None for t in tables) else None),
        )


SEPARATION_TOLERANCE = 1e-6  # [m] boxes closer to touching than this are decided by GEOS


def box_gap(ca: np.ndarray, ua: np.ndarray, half_a: tuple[float, float], cb: np.ndarray, ub: np.ndarray,
            half_b: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Separating-axis gap (H,) [m] of rectangle pairs: > 0 disjoint, < 0 overlapping interiors.

    ca, cb: (H, 2) centres; ua, ub: (H, 2) unit heading vectors; half extents (length, width) of a and b.
    The gap is the largest separation over the four edge normals (exact for rectangles).
    """
    hla, hwa = half_a
    hlb, hwb = half_b
    dx, dy = cb[:, 0] - ca[:, 0], cb[:, 1] - ca[:, 1]
    cos = np.abs(ua[:, 0] * ub[:, 0] + ua[:, 1] * ub[:, 1])
    sin = np.abs(ua[:, 0] * ub[:, 1] - ua[:, 1] * ub[:, 0])
    gap = np.abs(ua[:, 0] * dx + ua[:, 1] * dy) - (hla + hlb * cos + hwb * sin)
    gap = np.maximum(gap, np.abs(ua[:, 0] * dy - ua[:, 1] * dx) - (hwa + hlb * sin + hwb * cos))
    gap = np.maximum(gap, np.abs(ub[:, 0] * dx + ub[:, 1] * dy) - (hlb + hla * cos + hwa * sin))
    return np.maximum(gap, np.abs(ub[:, 0] * dy - ub[:, 1] * dx) - (hwb + hla * sin + hwa * cos))


def overlap_pairs(
    table: ObjectTable, bounds: np.ndarray, centers: np.ndarray, axes: np.ndarray, frames: np.ndarray,
    rings_of: Callable[[np.ndarray], np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """All (footprint, row) pairs whose geometries intersect (touching counts), the row being in the
    footprint's frame.

    Ego footprints (Pacifica boxes) are given by bounds (N, 4), centres (N, 2) and heading vectors (N, 2);
    ``rings_of(indices)`` returns their closed rings (n, 5, 2) for the GEOS fallback; frames: (N,) frame per
    footprint. Returns footprint indices (H,) and row indices (H,), sorted by footprint then row order in the
    frame. Red-light rows and rows of initially ignored tokens are left out.

    Bounding boxes, then the separating-axis gap decide in numpy; pairs within ``SEPARATION_TOLERANCE`` of
    touching go to GEOS ``intersects`` on the actual rings.
    """
    if len(table.uid) == 0 or len(bounds) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    x0, y0, x1, y1 = table.frame_boxes
    near = (bounds[:, 0:1] <= x1[frames]) & (bounds[:, 2:3] >= x0[frames])
    near &= (bounds[:, 1:2] <= y1[frames]) & (bounds[:, 3:4] >= y0[frames])
    fi, slot = np.nonzero(near)
    if len(fi) == 0:
        return fi, fi
    ri = table.frame_rows[frames[fi], slot]
    b = table.boxes[:, ri]
    gap = box_gap(centers[fi], axes[fi], (PACIFICA.half_length, PACIFICA.half_width), b[0:2].T, b[2:4].T,
                  (b[4], b[5]))
    hit = gap < -SEPARATION_TOLERANCE
    unsure = np.flatnonzero(np.abs(gap) <= SEPARATION_TOLERANCE)
    if len(unsure):
        used, inverse = np.unique(fi[unsure], return_inverse=True)
        ego_polys = shapely.polygons(rings_of(used))
        hit[unsure] = shapely.intersects(ego_polys[inverse], table.polygons_of(ri[unsure]))
    return fi[hit], ri[hit]


def relative_angle(rear_axle: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Angle [rad] between the ego heading and the ego -> point vector (nuPlan ``get_agent_relative_angle``).

    rear_axle: (H, 3); points: (H, 2). NaN where the point coincides with the rear axle.
    """
    dx = points[:, 0] - rear_axle[:, 0]
    dy = points[:, 1] - rear_axle[:, 1]
    norm = np.sqrt(dx * dx + dy * dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        dot = np.cos(rear_axle[:, 2]) * (dx / norm) + np.sin(rear_axle[:, 2]) * (dy / norm)
        return np.arccos(dot)


def first_hits(proposal: np.ndarray, uid: np.ndarray, order_key: np.ndarray) -> np.ndarray:
    """Indices of the first hit (smallest ``order_key``) of every (proposal, object) pair."""
    if len(proposal) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((order_key, uid, proposal))
    p, u = proposal[order], uid[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = (p[1:] != p[:-1]) | (u[1:] != u[:-1])
    return order[first]
