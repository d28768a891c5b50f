"""Road layouts of the synthetic world: multi-lane corridors (straight + curved) and 3/4-way signalised
intersections, written into a :class:`~navsim_bridge.maps.MapBuilder` in global (UTM) coordinates.

Geometry is designed in a local frame (metres, the layout origin at the junction centre or the corridor
start) and placed by a rigid transform ``(X, Y, theta)``. Right-hand traffic everywhere (also in
``sg-one-north``, a documented simplification). Lane width 3.5 m; a 0.6 m paved shoulder (in the roadblock polygon, no lane) right of the outer lane.

Intersection geometry, per arm at angle phi (outward unit vector u, left normal n):
the arm's lanes start at distance ``H = n_lanes * w + 11`` from the centre; the crosswalk spans
``[H + 0.5, H + 3.5]`` and the stop line ``[H + 3.5, H + 4.0]``; the intersection polygon is the
square of half size ``H + 0.3`` (it overlaps the arms slightly, so no box corner can fall on a
shared edge), minus kerb fillets at its corners. In-lanes (towards the centre) lie on the +n side, out-lanes on the -n side.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
import shapely.ops
from shapely.geometry import LineString, Polygon

from pdms.se2 import principal_value, rotate

from ..maps.builder import STOP_LINE_TRAFFIC_LIGHT, MapBuilder
from .paths import RoutePath

__all__ = ["Layout", "Approach", "build_corridor", "build_intersection", "LANE_WIDTH", "STOP_LINE_OFFSET"]

LANE_WIDTH = 3.5          # m
STOP_LINE_OFFSET = 4.0    # m, stop line distance before the end of an in-lane
SHOULDER = 0.6            # m, paved shoulder right of the outer lane (part of the roadblock polygon)
_SIDEWALK = (0.8, 3.8)    # m, walkway strip offsets beyond the outer lane boundary

# ground colours (RGB) used by the renderer
ASPHALT, SIDEWALK, CARPARK, WHITE, YELLOW = (88, 88, 92), (168, 166, 160), (72, 74, 80), (235, 235, 230), (230, 190, 40)


@dataclass
class Approach:
    arm: int
    in_roadblock: int
    in_lanes: list[int]      # left -> right in driving direction
    out_roadblock: int
    out_lanes: list[int]
    u: np.ndarray            # (2,) outward unit vector of the arm (global frame)
    stop_line: int


@dataclass
class Layout:
    kind: str                                              # "corridor" | "intersection"
    builder: MapBuilder
    placement: tuple[float, float, float]                  # X, Y (m), theta (rad)
    speed_limit: float                                     # m/s
    center: np.ndarray                                     # (2,) junction centre / corridor middle, global
    # lane id -> [(connector id, entry lane id, turn "left"|"straight"|"right")]
    successors: dict[int, list[tuple[int, int, str]]] = field(default_factory=dict)
    light_group: dict[int, int] = field(default_factory=dict)   # connector id -> signal group (approach arm)
    approaches: list[Approach] = field(default_factory=list)
    roads: list[dict] = field(default_factory=list)        # corridor roads: fwd/bwd roadblock + lanes
    crosswalks: list[Polygon] = field(default_factory=list)
    walkways: list[Polygon] = field(default_factory=list)
    carparks: list[Polygon] = field(default_factory=list)
    drivable: list[Polygon] = field(default_factory=list)  # roadblocks + intersections + carparks
    ground: list[tuple[Polygon, tuple[int, int, int], int]] = field(default_factory=list)  # (poly, rgb, layer)
    signal_heads: list[tuple[np.ndarray, float, int]] = field(default_factory=list)  # (xyz, facing yaw, group)
    intersection_half: float = 0.0

    def to_global(self, xy: np.ndarray) -> np.ndarray:
        X, Y, th = self.placement
        return rotate(np.asarray(xy, dtype=np.float64), th) + np.array([X, Y])

    def lane_path(self, lane_ids: list[int], spacing: float = 0.5) -> RoutePath:
        """The concatenated baselines of consecutive lanes / connectors as one path; ``marks`` holds the
        arc length at which each element starts (``"start:<id>"``)."""
        pieces, marks, total = [], {}, 0.0
        for lid in lane_ids:
            xy = self.builder.lanes[lid].baseline
            marks[f"start:{lid}"] = total
            total += float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
            pieces.append(xy if not pieces else xy[1:])
        return RoutePath.from_polyline(np.concatenate(pieces), spacing, marks)


def _offset(ref: np.ndarray, d: float) -> np.ndarray:
    """Offset a dense polyline ``(N, 2)`` by ``d`` along its left normal (vertex normals)."""
    t = np.gradient(ref, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return ref + d * np.column_stack([-t[:, 1], t[:, 0]])


def _strip(ref: np.ndarray, d0: float, d1: float) -> Polygon:
    return Polygon(np.concatenate([_offset(ref, d0), _offset(ref, d1)[::-1]])).buffer(0)


def _dashes(line: np.ndarray, on: float = 3.0, off: float = 6.0, width: float = 0.15) -> list[Polygon]:
    ls = LineString(line)
    out, s = [], 2.0
    while s + on < ls.length:
        seg = shapely.ops.substring(ls, s, s + on)
        out.append(seg.buffer(width / 2, cap_style="flat"))
        s += on + off
    return out


def _add_road(layout: Layout, ref_local: np.ndarray, n_fwd: int, n_bwd: int, speed: float) -> dict:
    """Both directions of a road along ``ref_local`` (local frame, dense). Forward lanes lie right of the
    reference line, backward lanes left of it. Returns the roadblock / lane ids."""
    b, w = layout.builder, LANE_WIDTH
    ref = layout.to_global(ref_local)
    fwd_bounds = [_offset(ref, -k * w) for k in range(n_fwd + 1)]
    bwd_bounds = [_offset(ref, k * w)[::-1] for k in range(n_bwd + 1)]
    fwd_rb, fwd_lanes = b.add_roadblock(fwd_bounds, speed, right_shoulder=SHOULDER)
    bwd_rb, bwd_lanes = b.add_roadblock(bwd_bounds, speed, right_shoulder=SHOULDER)
    layout.drivable += [_strip(ref, 0, -n_fwd * w - SHOULDER), _strip(ref, 0, n_bwd * w + SHOULDER)]
    road = _strip(ref, n_bwd * w + SHOULDER, -n_fwd * w - SHOULDER)
    b.add_area("road_segments", road)
    layout.ground.append((road, ASPHALT, 1))
    for side, edge in ((-1, n_fwd * w), (1, n_bwd * w)):
        walk = _strip(ref, side * (edge + _SIDEWALK[0]), side * (edge + _SIDEWALK[1]))
        b.add_area("walkways", walk)
        layout.walkways.append(walk)
        layout.ground.append((walk, SIDEWALK, 0))
        layout.ground.append((LineString(_offset(ref, side * (edge + 0.1))).buffer(0.08, cap_style="flat"), WHITE, 3))
    for d in (0.18, -0.18):
        layout.ground.append((LineString(_offset(ref, d)).buffer(0.07, cap_style="flat"), YELLOW, 3))
    for k in list(range(1, n_fwd)) + [-k for k in range(1, n_bwd)]:
        layout.ground += [(p, WHITE, 3) for p in _dashes(_offset(ref, -k * w))]
    return {"ref": ref, "fwd_rb": fwd_rb, "fwd_lanes": fwd_lanes, "bwd_rb": bwd_rb, "bwd_lanes": bwd_lanes,
            "n_fwd": n_fwd, "n_bwd": n_bwd}


def _reference_line(segments: list[tuple], spacing: float = 1.0) -> np.ndarray:
    """Local polyline from ("straight", L) / ("arc", R, angle) segments, starting at the origin along +x."""
    pts, p, h = [np.zeros(2)], np.zeros(2), 0.0
    for seg in segments:
        if seg[0] == "straight":
            n = max(1, int(np.ceil(seg[1] / spacing)))
            for _ in range(n):
                p = p + (seg[1] / n) * np.array([np.cos(h), np.sin(h)])
                pts.append(p)
        else:
            radius, angle = seg[1], seg[2]
            n = max(2, int(np.ceil(abs(angle) * radius / spacing)))
            for _ in range(n):
                dh = angle / n
                chord = 2 * radius * np.sin(abs(dh) / 2)
                p = p + chord * np.array([np.cos(h + dh / 2), np.sin(h + dh / 2)])
                h += dh
                pts.append(p)
    return np.array(pts)


def build_corridor(builder: MapBuilder, placement: tuple[float, float, float], rng: np.random.Generator) -> Layout:
    """A 2-3 lane (per direction) road of straights and curves, with a mid-block crosswalk and a car park."""
    speed = float(rng.choice([11.2, 13.4, 15.6]))
    # winding: short straights between 5 arcs (radius 35-100 m, 34-80 deg), so that most 4 s horizons
    # see a curve; a constant-velocity extrapolation leaves the road on them
    segments = [("straight", rng.uniform(10, 35))]
    for _ in range(5):
        segments.append(("arc", rng.uniform(35, 100), rng.choice([-1, 1]) * rng.uniform(0.6, 1.4)))
        segments.append(("straight", rng.uniform(10, 45)))
    ref_local = _reference_line(segments)
    layout = Layout("corridor", builder, placement, speed, center=np.zeros(2))
    n_fwd, n_bwd = int(rng.integers(2, 4)), int(rng.integers(1, 3))
    road = _add_road(layout, ref_local, n_fwd, n_bwd, speed)
    layout.roads.append(road)
    layout.center = road["ref"][len(road["ref"]) // 2]
    ref = road["ref"]
    # mid-block crosswalk (no signal) somewhere in the second half
    k = int(len(ref) * rng.uniform(0.45, 0.7))
    t = ref[k + 1] - ref[k]
    t /= np.linalg.norm(t)
    nrm = np.array([-t[1], t[0]])
    span = (road["n_bwd"] * LANE_WIDTH + 0.8, -(road["n_fwd"] * LANE_WIDTH + 0.8))
    cw = Polygon([ref[k] + nrm * span[0], ref[k] + nrm * span[1], ref[k] + nrm * span[1] + 3 * t,
                  ref[k] + nrm * span[0] + 3 * t])
    _add_crosswalk(layout, cw, ref[k], t, nrm, span)
    # car park beyond the right walkway along part of the road
    k0, k1 = int(len(ref) * 0.15), int(len(ref) * 0.3)
    edge = n_fwd * LANE_WIDTH + _SIDEWALK[1]
    cp = _strip(ref[k0:k1], -edge, -edge - 12.0)
    builder.add_area("carpark_areas", cp)
    layout.carparks.append(cp)
    layout.drivable.append(cp)
    layout.ground.append((cp, CARPARK, 0))
    return layout


def _add_crosswalk(layout: Layout, cw: Polygon, origin: np.ndarray, t: np.ndarray, nrm: np.ndarray,
                   span: tuple[float, float]) -> None:
    layout.builder.add_area("crosswalks", cw)
    layout.crosswalks.append(cw)
    lo, hi = min(span), max(span)
    for d in np.arange(lo + 0.3, hi - 0.3, 1.0):
        a = origin + nrm * d
        stripe = Polygon([a, a + 0.5 * nrm, a + 0.5 * nrm + 3 * t, a + 3 * t])
        layout.ground.append((stripe, WHITE, 3))


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray, n: int = 40) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3


def _arm_reference(rng: np.random.Generator, phi: float, H: float, length: float) -> np.ndarray:
    """Local reference line of a junction arm at angle ``phi``: straight for 25-45 m from the junction
    mouth (stop line, crosswalk), then, on 3 arms in 4, a bend of 20-40 deg (radius 50-110 m), then
    straight again. The bends stay far enough apart that neighbouring arms never meet."""
    first = float(rng.uniform(25.0, 45.0))
    if rng.random() < 0.75:
        radius, angle = float(rng.uniform(50.0, 110.0)), float(rng.choice([-1, 1]) * rng.uniform(0.35, 0.7))
        segments = [("straight", first), ("arc", radius, angle),
                    ("straight", max(10.0, length - first - radius * abs(angle)))]
    else:
        segments = [("straight", length)]
    u = np.array([np.cos(phi), np.sin(phi)])
    return rotate(_reference_line(segments), phi) + H * u


def _junction_polygon(layout: Layout, H: float, n_lanes: int) -> Polygon:
    """The junction square of half size ``H + 0.3`` with its four corners cut by kerb fillets: discs centred
    on the square's corners, reaching to 0.9 m outside the arms' paved edge. The paved area is what turning
    vehicles need, not the whole square, so a vehicle that keeps its heading mid-turn leaves it."""
    half = H + 0.3
    radius = half - (n_lanes * LANE_WIDTH + SHOULDER + 0.9)
    square = Polygon(np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half)
    cuts = shapely.union_all([shapely.Point(sx * half, sy * half).buffer(radius, quad_segs=12)
                              for sx in (-1, 1) for sy in (-1, 1)])
    local = square.difference(cuts)
    return Polygon(layout.to_global(np.asarray(local.exterior.coords)))


def build_intersection(builder: MapBuilder, placement: tuple[float, float, float], rng: np.random.Generator,
                       n_arms: int = 4) -> Layout:
    """A signalised 3- or 4-way junction with 2-lane (per direction) arms, crosswalks and stop lines."""
    speed = float(rng.choice([11.2, 13.4, 15.6]))
    n_lanes = 2
    H = n_lanes * LANE_WIDTH + 11.0
    layout = Layout("intersection", builder, placement, speed, center=np.zeros(2), intersection_half=H)
    layout.center = layout.to_global(np.zeros((1, 2)))[0]
    arms = [0, 1, 2, 3] if n_arms == 4 else [0, 1, 3]
    lengths = {a: float(rng.uniform(160, 240)) for a in arms}
    inter_poly = _junction_polygon(layout, H, n_lanes)
    inter = builder.add_area("intersections", inter_poly, intersection_type_fid=0)
    layout.drivable.append(inter_poly)
    layout.ground.append((inter_poly, ASPHALT, 1))
    th = placement[2]
    for a in arms:
        phi = a * np.pi / 2
        u_loc = np.array([np.cos(phi), np.sin(phi)])
        n_loc = np.array([-u_loc[1], u_loc[0]])
        ref_local = _arm_reference(rng, phi, H, lengths[a])
        road = _add_road(layout, ref_local, n_lanes, n_lanes, speed)
        # road["fwd"] drives outward (out-lanes), road["bwd"] inward (in-lanes)
        span = ((n_lanes * LANE_WIDTH + 0.8), -(n_lanes * LANE_WIDTH + 0.8))
        o = layout.to_global((u_loc * (H + 0.5))[None])[0]
        t, nrm = rotate(u_loc, th), rotate(n_loc, th)
        cw = Polygon([o + nrm * span[0], o + nrm * span[1], o + nrm * span[1] + 3 * t, o + nrm * span[0] + 3 * t])
        _add_crosswalk(layout, cw, o, t, nrm, span)
        s0 = layout.to_global((u_loc * (H + STOP_LINE_OFFSET - 0.5))[None])[0]
        stop_poly = Polygon([s0, s0 + 0.5 * t, s0 + 0.5 * t + nrm * n_lanes * LANE_WIDTH, s0 + nrm * n_lanes * LANE_WIDTH])
        stop = builder.add_area("stop_polygons", stop_poly, stop_polygon_type_fid=STOP_LINE_TRAFFIC_LIGHT,
                                lane_fids=",".join(str(i) for i in road["bwd_lanes"]))
        layout.ground.append((stop_poly.buffer(0), WHITE, 3))
        layout.approaches.append(Approach(a, road["bwd_rb"], road["bwd_lanes"], road["fwd_rb"], road["fwd_lanes"],
                                          rotate(u_loc, th), stop))
        # signal head across the junction, on the driver's right, facing the approach
        head = layout.to_global((-u_loc * (H + 1.0) + n_loc * (n_lanes * LANE_WIDTH + 1.5))[None])[0]
        layout.signal_heads.append((np.array([head[0], head[1], 5.0]), float(principal_value(th + phi)), a))
    corner_walks = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = np.array([sx, sy]) * (n_lanes * LANE_WIDTH + 5.0)  # inside the kerb fillet
            corner_walks.append(Polygon(layout.to_global(np.array([c, c + [sx * 3, 0], c + [sx * 3, sy * 3], c + [0, sy * 3]]))))
    for app in layout.approaches:
        for out in layout.approaches:
            if out.arm == app.arm:
                continue
            turn_angle = principal_value(np.arctan2(out.u[1], out.u[0]) - np.arctan2(-app.u[1], -app.u[0]))
            turn = "straight" if abs(turn_angle) < 0.3 else ("left" if turn_angle > 0 else "right")
            if turn == "straight":
                pairs = list(zip(app.in_lanes, out.out_lanes))
            elif turn == "left":
                pairs = [(app.in_lanes[0], out.out_lanes[0])]
            else:
                pairs = [(app.in_lanes[-1], out.out_lanes[-1])]
            rbc = builder.add_roadblock_connector(app.in_roadblock, out.out_roadblock, inter)
            for lin, lout in pairs:
                p0, p3 = builder.lanes[lin].baseline[-1], builder.lanes[lout].baseline[0]
                d_in, d_out = -app.u, out.u
                if turn == "straight":
                    centre = np.linspace(p0, p3, 30)
                else:
                    k = 0.55 * np.linalg.norm(p3 - p0) / np.sqrt(2.0)
                    centre = _bezier(p0, p0 + k * d_in, p3 - k * d_out, p3)
                cid = builder.add_lane_connector(rbc, lin, lout, centre, LANE_WIDTH, speed, inter, (app.stop_line,))
                layout.successors.setdefault(lin, []).append((cid, lout, turn))
                layout.light_group[cid] = app.arm
    layout.ground += [(w, SIDEWALK, 2) for w in corner_walks]
    for w in corner_walks:
        builder.add_area("walkways", w)
    return layout
