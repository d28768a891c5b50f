"""Populate a layout with the logged ego and traffic, simulate, and remove conflicting actors.

What a log may contain (each drawn from the seed): the ego following its route (corridor lane, or
approach -> left / straight / right connector -> exit lane), lead vehicles that brake or stop and go,
cut-ins from the adjacent lane, vehicles queued at the stop line, oncoming traffic, cross traffic that
obeys its own signal phase, cyclists, pedestrians on crosswalks, parked cars, a broken-down car, and
static objects (cones, barriers, generic objects).

After simulating, any actor whose box ever comes within 0.3 m of the ego's box (10 Hz), or overlaps an
earlier actor at a logged frame, is removed and the traffic is simulated again, so the logged ego
never collides: the result is a log a careful human could have driven. Under the default "clearance" signal
rule, red onsets are also held until no vehicle of the group is in its connectors (``clearance_hold``), and
30 % of junction egos meet a red light and stop at the line (docs/synthetic-world.md, "Signals").
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Point

from .layouts import LANE_WIDTH, Layout
from .paths import RoutePath
from .traffic import (
    EGO_REAR_TO_FRONT, EGO_SIZE, Actor, DriverParams, LightSchedule, actor_corners, boxes_overlap, clearance_hold, simulate,
    stop_positions,
)

__all__ = ["LogPlan", "plan_log", "token_hex", "SIGNAL_RULES", "EGO_START_SHARES"]

#: signal rules of ``WorldConfig.signals``: "clearance" (the default) holds a red onset until no vehicle of the
#: group is in its connectors and makes some egos stop at a red light; "fixed-time" is the first worlds' rule
#: (the fixed cycle alone; the ego may still be in its connector when it turns red), kept to reproduce them
SIGNAL_RULES = ("clearance", "fixed-time")
# shares of junction logs whose ego meets a red light and stops at the line / starts waiting first in line at
# it (queue release); the other egos arrive near the start of their green
EGO_START_SHARES = {"clearance": (0.3, 0.2), "fixed-time": (0.0, 0.3)}
ZONE_MARGIN = 0.5       # m, connector polygons grown by this much for the clearance rule
MAX_HOLDS = 40          # holds per log at most (a safeguard; worlds need a few)

_VEHICLE_COLORS = [(200, 30, 30), (30, 60, 170), (230, 230, 230), (25, 25, 25), (120, 120, 125), (200, 160, 30),
                   (30, 130, 60), (150, 70, 20), (90, 20, 110), (60, 160, 190)]
_STATIC = {"traffic_cone": ((0.4, 0.4, 0.7), (255, 120, 0)), "barrier": ((2.0, 0.4, 1.0), (240, 240, 240)),
           "generic_object": ((0.8, 0.8, 1.0), (60, 90, 60))}
_AGENT_PARAMS = DriverParams(a_max=1.8, b_comf=2.5, b_max=6.0, headway=1.2, s0=2.0, jerk=4.0, a_lat=2.5)
# a lead that brakes firmly for its scripted events (3.5 m/s², as for a sudden stop in traffic)
# the logged ego: careful (IDM defaults) but takes curves and turns at 2 m/s² lateral acceleration
_EGO_PARAMS = DriverParams(a_lat=2.0)
_BRAKER_PARAMS = DriverParams(a_max=1.8, b_comf=3.5, b_max=6.0, headway=1.2, s0=2.0, jerk=6.0, a_lat=2.5)


def token_hex(*parts: object, n: int = 16) -> str:
    """Deterministic lowercase hex token of ``n`` digits from ``parts``."""
    return hashlib.sha1(":".join(str(p) for p in parts).encode()).hexdigest()[:n]


@dataclass
class LogPlan:
    layout: Layout
    actors: list[Actor]             # index 0 is the ego
    states: np.ndarray              # (n, steps, 7) at 10 Hz
    lights: LightSchedule | None
    route_roadblocks: list[int]     # the ego's route, in driving order
    ego_lanes: list[int]
    red_stop: bool = False          # the ego meets a red light and stops at its stop line


class _Pop:
    """Helper collecting actors with unique tracks and colours."""

    def __init__(self, rng: np.random.Generator, key: str):
        self.rng, self.key, self.actors = rng, key, []

    def add(self, **kw) -> Actor:
        kind = kw.setdefault("kind", "vehicle")
        if "size" not in kw:
            if kind == "vehicle":
                kw["size"] = (float(self.rng.uniform(4.3, 5.2)), float(self.rng.uniform(1.8, 2.05)),
                              float(self.rng.uniform(1.45, 1.9)))
            elif kind == "bicycle":
                kw["size"] = (1.8, 0.6, 1.7)
            elif kind == "pedestrian":
                kw["size"] = (0.6, 0.6, float(self.rng.uniform(1.55, 1.9)))
            else:
                kw["size"] = _STATIC[kind][0]
        if "color" not in kw:
            kw["color"] = self._color(kind)
        kw.setdefault("params", _AGENT_PARAMS)
        a = Actor(track=token_hex(self.key, "track", len(self.actors)), **kw)
        self.actors.append(a)
        return a


    def _color(self, kind: str) -> tuple[int, int, int]:
        if kind in _STATIC:
            return _STATIC[kind][1]
        if kind == "vehicle":
            return _VEHICLE_COLORS[int(self.rng.integers(len(_VEHICLE_COLORS)))]
        return tuple(int(c) for c in self.rng.integers(40, 200, size=3))  # clothing / bicycle


def _events(rng: np.random.Generator, duration: float) -> list[tuple[float, float, float]]:
    """Braking / stop-and-go episodes of a lead car."""
    out, t = [], float(rng.uniform(1.5, 5.0))
    while t < duration - 3.0 and len(out) < 2:
        length = float(rng.uniform(1.5, 4.0))
        out.append((t, t + length, float(rng.choice([0.0, 0.0, 2.0, 5.0]))))
        t += length + float(rng.uniform(3.0, 7.0))
    return out


def _static_row(pop: _Pop, path: RoutePath, s_from: float, d: float, rng: np.random.Generator) -> None:
    """A lane closure: a line of cones along a lane, a barrier at its start."""
    for k in range(int(rng.integers(4, 8))):
        pop.add(kind="traffic_cone", pose=path.pose(s_from + 4.0 * k, d))
    pop.add(kind="barrier", pose=path.pose(s_from - 2.0, d) + np.array([0, 0, np.pi / 2]))


def _walker(pop: _Pop, crosswalk, rng: np.random.Generator, duration: float) -> None:
    """A pedestrian walking across a crosswalk rectangle (mid of one short edge to the other, from and to
    the sidewalk)."""
    rect = np.asarray(crosswalk.minimum_rotated_rectangle.exterior.coords)[:4]
    edges = [rect[(i + 1) % 4] - rect[i] for i in range(4)]
    i = 0 if np.linalg.norm(edges[0]) < np.linalg.norm(edges[1]) else 1
    a, b = rect[i] + 0.5 * edges[i], rect[i + 2] + 0.5 * edges[i + 2]
    ends = np.array([a - 0.08 * (b - a), b + 0.08 * (b - a)])
    if rng.random() < 0.5:
        ends = ends[::-1]
    pop.add(kind="pedestrian", path=RoutePath.from_polyline(ends, spacing=0.5), walker=True,
            cruise=float(rng.uniform(1.1, 1.6)), t_start=float(rng.uniform(0.0, max(0.5, duration - 6.0))))


def _populate_corridor(layout: Layout, pop: _Pop, rng: np.random.Generator, duration: float):
    road = layout.roads[0]
    lanes = road["fwd_lanes"]
    k = int(rng.integers(len(lanes)))
    path = layout.lane_path([lanes[k]])
    cruise = layout.speed_limit * float(rng.uniform(0.9, 1.05))
    s_ego = float(rng.uniform(10, 60))
    v0 = cruise * float(rng.uniform(0.7, 1.0))
    ego = pop.add(kind="vehicle", size=EGO_SIZE, path=path, s0=s_ego, v0=v0, cruise=cruise, is_ego=True,
                  params=_EGO_PARAMS, color=(0, 0, 0))
    _leads(pop, rng, path, s_ego, v0, cruise, duration)
    for j, lane in enumerate(lanes):
        if j == k:
            continue
        side = (k - j) * LANE_WIDTH  # lateral offset of lane j seen from the ego lane (+ = left)
        if rng.random() < 0.5:
            s = s_ego + float(rng.uniform(-5, 35))
            cut = rng.random() < 0.5 and abs(j - k) == 1
            pop.add(path=path, s0=s, v0=v0, cruise=cruise * float(rng.uniform(0.9, 1.2)),
                    lane_change=(float(rng.uniform(1.0, duration - 5.0)), 3.5, side, 0.0) if cut else
                    (0.0, 1.0, side, side))
        if rng.random() < 0.3 and j == len(lanes) - 1:
            # broken-down car and a lane closure in the rightmost lane (not the ego's)
            s = s_ego + float(rng.uniform(40, 120))
            pop.add(kind="vehicle", pose=path.pose(s, side))
            _static_row(pop, path, s + 10.0, side, rng)
    for lane in road["bwd_lanes"]:
        bpath = layout.lane_path([lane])
        for _ in range(int(rng.integers(1, 4))):
            pop.add(path=bpath, s0=float(rng.uniform(0, bpath.length * 0.8)), v0=cruise, cruise=cruise)
    if rng.random() < 0.6:
        for _ in range(int(rng.integers(1, 4))):
            _walker(pop, layout.crosswalks[0], rng, duration)
    if rng.random() < 0.4 and len(lanes) > 1 and k != len(lanes) - 1:
        pop.add(kind="bicycle", path=path, s0=s_ego + float(rng.uniform(15, 50)), v0=4.0, cruise=4.5,
                lane_change=(0.0, 1.0, -(len(lanes) - 1 - k) * LANE_WIDTH - 1.0, -(len(lanes) - 1 - k) * LANE_WIDTH - 1.0))
    _parked(pop, layout, rng)
    return ego, [road["fwd_rb"]], [lanes[k]]


def _leads(pop: _Pop, rng: np.random.Generator, path: RoutePath, s_ego: float, v0: float, cruise: float,
           duration: float, lights: dict | None = None) -> None:
    s = s_ego
    for _ in range(int(rng.choice([0, 1, 1, 1, 2, 2, 3]))):
        s += float(rng.uniform(12, 30))
        braking = rng.random() < 0.6
        pop.add(path=path, s0=s, v0=v0, cruise=cruise * float(rng.uniform(0.85, 1.1)),
                events=_events(rng, duration) if braking else [], lights=dict(lights or {}),
                params=_BRAKER_PARAMS if braking and rng.random() < 0.6 else _AGENT_PARAMS)


def _parked(pop: _Pop, layout: Layout, rng: np.random.Generator) -> None:
    for cp in layout.carparks:
        rect = np.asarray(cp.minimum_rotated_rectangle.exterior.coords)[:4]
        e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
        long_axis, short = (e1, e2) if np.linalg.norm(e1) > np.linalg.norm(e2) else (e2, e1)
        n = int(np.linalg.norm(long_axis) // 3.0)
        yaw = float(np.arctan2(short[1], short[0]))
        base = rect[0] if long_axis is e1 else rect[1]
        for k in range(n):
            if rng.random() < 0.55:
                c = base + long_axis * (k + 0.5) / n + 0.5 * short
                if cp.contains(Point(c)):
                    pop.add(kind="vehicle", pose=np.array([c[0], c[1], yaw]), size=(4.5, 1.9, 1.6))
    for walk in layout.walkways[: 2 * len(layout.walkways) // 3]:
        if rng.random() < 0.25:
            c = np.asarray(walk.representative_point().coords[0])
            pop.add(kind="generic_object", pose=np.array([c[0], c[1], float(rng.uniform(-np.pi, np.pi))]))


def _populate_intersection(layout: Layout, pop: _Pop, rng: np.random.Generator, duration: float, signals: str):
    app = layout.approaches[int(rng.integers(len(layout.approaches)))]
    options = [(lin, c, lout, turn) for lin in app.in_lanes for (c, lout, turn) in layout.successors.get(lin, [])]
    turns = sorted({o[3] for o in options})
    weights = np.array([{"left": 0.45, "straight": 0.1, "right": 0.45}[t] for t in turns])
    want = turns[int(rng.choice(len(turns), p=weights / weights.sum()))]
    options = [o for o in options if o[3] == want]
    lin, cid, lout, turn = options[int(rng.integers(len(options)))]
    path = layout.lane_path([lin, cid, lout])
    stops = stop_positions(path, layout.light_group)
    stop_s = min(stops)
    cruise = layout.speed_limit * float(rng.uniform(0.8, 1.0))
    red_share, queue_share = EGO_START_SHARES[signals]
    start = rng.random()
    red_stop = start < red_share
    if red_stop:
        # meets a red light: 5-9 s from the stop line at its initial speed (room to stop at about 1.5 m/s²);
        # its lane is clear up to the line (no leads, no queue, no cut-in), so it stops at the line itself
        v0 = cruise * float(rng.uniform(0.7, 1.0))
        s_ego = max(5.0, stop_s - max(v0 * float(rng.uniform(5.0, 9.0)), v0 ** 2 / 3.0 + 10.0))
    elif start < red_share + queue_share:  # waiting first in line at the stop line (queue release at green)
        v0 = 0.0
        s_ego = stop_s - EGO_REAR_TO_FRONT - float(rng.uniform(0.8, 2.0))
    else:  # arriving: at the stop line within 0.3-5 s at the initial speed, so the turn is in the log
        v0 = cruise * float(rng.uniform(0.7, 1.0))
        # ... but far enough to slow down comfortably (1.5 m/s²) for a turn at the junction
        s_ego = max(5.0, stop_s - max(v0 * float(rng.uniform(0.3, 0.25 * duration)), v0 ** 2 / 3.0 + 5.0))
    ego = pop.add(kind="vehicle", size=EGO_SIZE, path=path, s0=s_ego, v0=v0, cruise=cruise, is_ego=True,
                  params=_EGO_PARAMS, lights=stops, color=(0, 0, 0))
    if not red_stop:
        _leads(pop, rng, path, s_ego, v0, cruise, duration, lights=stops)
    if v0 > 0.0 and not red_stop and rng.random() < 0.8:  # a short queue waiting at the ego's stop line
        for q in range(int(rng.integers(1, 4))):
            s_q = stop_s - 3.0 - q * 7.5
            if s_q > s_ego + 8.0 + 1.8 * v0:  # room to stop at ~2.5 m/s²
                pop.add(path=path, s0=s_q, v0=0.0, cruise=cruise, lights=stops)
    # vehicles of every approach (the ego's included): queued at the line or arriving, any manoeuvre
    for other in layout.approaches:
        for lane in other.in_lanes:
            for _ in range(int(rng.integers(1, 4))):
                succ = layout.successors[lane][int(rng.integers(len(layout.successors[lane])))]
                p = layout.lane_path([lane, succ[0], succ[1]])
                st = stop_positions(p, layout.light_group)
                s = float(min(st)) - float(rng.uniform(3.0, 90.0))
                if other is app and lane == lin and s_ego - 8.0 < s and (red_stop or s < s_ego + 40.0):
                    continue  # the ego's own lane is handled by the leads (and clear ahead of a red stop)
                pop.add(path=p, s0=max(1.0, s), v0=float(rng.uniform(0, cruise)), cruise=cruise, lights=st)
        for lane in other.out_lanes:
            if rng.random() < 0.6:
                p = layout.lane_path([lane])
                pop.add(path=p, s0=float(rng.uniform(0.0, 60.0)), v0=cruise * 0.8, cruise=cruise)
    # the adjacent in-lane of the ego's approach may hold a car that cuts in
    adj = [l for l in app.in_lanes if l != lin]
    if adj and not red_stop and rng.random() < 0.4:
        side = LANE_WIDTH if app.in_lanes.index(adj[0]) < app.in_lanes.index(lin) else -LANE_WIDTH
        t_cut = float(rng.uniform(0.5, 4.0))
        pop.add(path=path, s0=s_ego + float(rng.uniform(8, 25)), v0=v0, cruise=cruise, lights=stops,
                lane_change=(t_cut, 3.5, side, 0.0))
    for cw in layout.crosswalks:
        if rng.random() < 0.35:
            _walker(pop, cw, rng, duration)
    if rng.random() < 0.4:
        exit_app = [a for a in layout.approaches if lout in a.out_lanes][0]
        other_lane = [l for l in exit_app.out_lanes if l != lout]
        if other_lane:
            p = layout.lane_path([other_lane[0]])
            _static_row(pop, p, float(rng.uniform(40, 90)), 0.0, rng)
    _parked(pop, layout, rng)
    route = [app.in_roadblock, layout.builder.lanes[cid].roadblock_id,
             [a for a in layout.approaches if lout in a.out_lanes][0].out_roadblock]
    return ego, route, [lin, cid, lout], red_stop


def _signal_plan(layout: Layout, ego: Actor, rng: np.random.Generator, red_stop: bool = False) -> LightSchedule:
    """Fixed-time signals whose cycle is shifted so that the ego's phase turns green between 5 s before
    and 3 s after the ego would reach its stop line at its initial speed (short waits, so the ego crosses
    the junction within the log), or 0.5-5 s into the log when the ego starts waiting at the line. An ego
    that meets a red light (``red_stop``) gets green 0-4 s after twice that arrival time: it slows down,
    stops at the line and waits."""
    groups = tuple(sorted({a.arm for a in layout.approaches}))
    plan = LightSchedule(groups, offset=0.0)
    stop_s, group = min(ego.lights.items())
    if ego.v0 <= 0.0:
        t_green = float(rng.uniform(0.5, 5.0))
    elif red_stop:
        t_green = 2.0 * (stop_s - ego.s0 - ego.front) / ego.v0 + float(rng.uniform(0.0, 4.0))
    else:
        arrival = (stop_s - ego.s0 - ego.front) / max(ego.v0, 1.0)
        t_green = arrival + float(rng.uniform(-5.0, 3.0))
    period = plan.green + plan.yellow + plan.all_red
    offset = (groups.index(group) * period - t_green) % (period * len(groups))
    return LightSchedule(groups, offset=offset)


def plan_log(layout: Layout, rng: np.random.Generator, key: str, duration: float,
             signals: str = "clearance") -> LogPlan:
    """Populate, simulate (10 Hz) and clean one log of ``duration`` seconds under the signal rule ``signals``
    (one of :data:`SIGNAL_RULES`)."""
    if signals not in SIGNAL_RULES:
        raise ValueError(f"signals must be one of {list(SIGNAL_RULES)}, got {signals!r}")
    pop = _Pop(rng, key)
    if layout.kind == "corridor":
        ego, route, lanes = _populate_corridor(layout, pop, rng, duration)
        lights, red_stop = None, False
    else:
        ego, route, lanes, red_stop = _populate_intersection(layout, pop, rng, duration, signals)
        lights = _signal_plan(layout, ego, rng, red_stop)
    clearance = signals == "clearance" and lights is not None
    zones = _signal_zones(layout) if clearance else {}
    actors, base = pop.actors, lights
    # each pass adds a hold (at most MAX_HOLDS) or removes at least one actor, so this ends
    while True:
        states = simulate(actors, duration, lights)
        if clearance:
            held, drop = clearance_hold(actors, states, lights, zones)
            if held is not None and len(held.holds) <= MAX_HOLDS:
                lights = held
                continue
            if drop is not None:
                actors, lights = [a for i, a in enumerate(actors) if i != drop], base
                continue
        bad = _conflicts(actors, states)
        if not bad:
            break
        actors, lights = [a for i, a in enumerate(actors) if i not in bad], base
    return LogPlan(layout, actors, states, lights, route, lanes, red_stop)


def _signal_zones(layout: Layout) -> dict[int, shapely.Polygon]:
    """Signal group -> the union of its lane connectors' polygons (as in the map), grown by ZONE_MARGIN."""
    polys: dict[int, list] = {}
    for cid, group in layout.light_group.items():
        lane = layout.builder.lanes[cid]
        polys.setdefault(group, []).append(LineString(lane.baseline).buffer(lane.width / 2.0, cap_style="flat",
                                                                            quad_segs=4))
    return {g: shapely.union_all(p).buffer(ZONE_MARGIN) for g, p in polys.items()}


def _conflicts(actors: list[Actor], states: np.ndarray) -> set[int]:
    """Indices of actors to drop: near-contact with the ego (any 10 Hz step) or overlaps at 2 Hz."""
    corners = actor_corners(actors, states)
    present = states[..., 5] > 0
    ego = corners[0]
    c = ego.mean(axis=1, keepdims=True)
    grown = c + (ego - c) * (1.0 + 0.3 / np.array([EGO_SIZE[0] / 2, EGO_SIZE[1] / 2]).min())
    hits = boxes_overlap(grown[None], corners[1:]) & present[1:] & present[0][None]
    bad = {int(i) + 1 for i in np.flatnonzero(hits.any(axis=1))}
    frames = corners[:, ::5]
    pf = present[:, ::5]
    for i in range(1, len(actors)):
        if i in bad:
            continue
        ov = boxes_overlap(frames[i][None], frames[1:i]) & pf[i][None] & pf[1:i]
        if ov.any():
            bad.add(i)
    return bad
