"""Actors of the synthetic world and their joint simulation at 10 Hz.

Every moving vehicle (the logged ego included) is a *driver*: it follows a :class:`RoutePath` with a
lateral offset profile and an IDM-like speed controller that keeps its distance to whatever lies in
its corridor ahead (vehicles, cyclists, pedestrians on or about to step onto the path, static objects),
stops at red / yellow lights when it can, slows for curvature, and is jerk-limited like a careful human.
Scripted *events* (a lead car braking, stop-and-go) override the desired speed for a while; a *lane
change* profile moves an actor across lanes (cut-ins). Pedestrians walk their path from a start time
at constant speed; static objects never move.

State arrays are ``(n_actors, n_steps, 7)``: x, y, heading (box centre; the ego: rear axle), vx, vy
(global frame, m/s), present (0/1), longitudinal acceleration (m/s², drivers only).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import shapely

from pdms.config import PACIFICA

from .layouts import STOP_LINE_OFFSET
from .paths import RoutePath

__all__ = ["DriverParams", "Actor", "LightSchedule", "clearance_hold", "simulate", "EGO_SIZE", "EGO_REAR_TO_CENTER",
           "EGO_REAR_TO_FRONT", "boxes_overlap"]

DT = 0.1                  # s, simulation step
EGO_SIZE = (PACIFICA.length, PACIFICA.width, PACIFICA.height)  # m: 5.176, 2.297, 1.777
EGO_REAR_TO_CENTER = PACIFICA.rear_axle_to_center  # m, rear axle -> box centre (1.461)
EGO_REAR_TO_FRONT = PACIFICA.front_length  # m, rear axle -> front bumper (4.049)


@dataclass(frozen=True)
class DriverParams:
    a_max: float = 1.4        # m/s², comfortable acceleration
    b_comf: float = 2.0       # m/s², comfortable deceleration (IDM b)
    b_max: float = 4.0        # m/s², hardest braking
    headway: float = 1.6      # s, time gap T
    s0: float = 3.0           # m, standstill gap
    jerk: float = 2.0         # m/s³, jerk limit in normal driving
    jerk_emergency: float = 8.0  # m/s³, when the IDM asks for more than b_comf
    a_lat: float = 1.5        # m/s², lateral acceleration used for the curve speed
    lookahead: float = 70.0   # m, obstacle / curve horizon


@dataclass
class Actor:
    kind: str                                 # nuPlan gt_name: vehicle, bicycle, pedestrian, traffic_cone, ...
    size: tuple[float, float, float]          # length, width, height (m)
    track: str                                # persistent track token
    path: RoutePath | None = None             # None: static at ``pose``
    pose: np.ndarray | None = None            # (3,) static pose
    s0: float = 0.0                           # m, initial arc length (box centre; the ego: rear axle)
    v0: float = 0.0                           # m/s, initial speed
    cruise: float = 10.0                      # m/s, desired speed
    events: list[tuple[float, float, float]] = field(default_factory=list)  # (t0, t1, desired speed)
    lane_change: tuple[float, float, float, float] | None = None  # (t0, duration, d_from, d_to)
    walker: bool = False                      # pedestrian: constant speed from t_start
    t_start: float = 0.0                      # s, when a walker starts
    lights: dict[float, int] = field(default_factory=dict)        # stop arc length -> signal group
    params: DriverParams = field(default_factory=DriverParams)
    is_ego: bool = False
    color: tuple[int, int, int] = (160, 160, 160)

    @property
    def front(self) -> float:
        """Arc length from the reference point to the front bumper."""
        return EGO_REAR_TO_FRONT if self.is_ego else self.size[0] / 2

    def lateral(self, t: float) -> tuple[float, float]:
        """(d, dd/dt) of the lane-change profile (smoothstep) at time t."""
        if self.lane_change is None:
            return 0.0, 0.0
        t0, dur, d0, d1 = self.lane_change
        x = np.clip((t - t0) / dur, 0.0, 1.0)
        d = d0 + (d1 - d0) * (3 * x ** 2 - 2 * x ** 3)
        dd = (d1 - d0) * (6 * x - 6 * x ** 2) / dur if 0.0 < x < 1.0 else 0.0
        return float(d), float(dd)


@dataclass(frozen=True)
class LightSchedule:
    """Fixed-time signal: groups get green one after another (exclusive phases).

    Each group: ``green`` s green, ``yellow`` s yellow, ``all_red`` s all red; ``offset`` shifts the cycle.
    ``holds`` (the ``"clearance"`` rule, :func:`clearance_hold`) defer red onsets: over ``[start, end)`` (log time,
    s) ``group`` stays yellow and every other group red, and the cycle resumes where it stopped at ``end``.
    """

    groups: tuple[int, ...]
    offset: float
    green: float = 6.0       # s
    yellow: float = 2.0      # s
    all_red: float = 1.0     # s
    holds: tuple[tuple[int, float, float], ...] = ()  # (group, start s, end s), sorted, disjoint

    def phase_time(self, group: int, t: float) -> float:
        """Seconds since ``group``'s green began, in its cycle (the clock stands still during holds)."""
        t = t - sum(min(t, end) - start for _, start, end in self.holds if t > start)
        period = self.green + self.yellow + self.all_red
        return (t + self.offset - self.groups.index(group) * period) % (period * len(self.groups))

    def state(self, group: int, t: float) -> str:
        if group not in self.groups:
            return "green"
        for held, start, end in self.holds:
            if start <= t < end:
                return "yellow" if held == group else "red"
        tau = self.phase_time(group, t)
        return "green" if tau < self.green else "yellow" if tau < self.green + self.yellow else "red"

    def is_red(self, group: int, t: float) -> bool:
        """OpenScene's ``is_red`` (yellow is not red)."""
        return self.state(group, t) == "red"


def _box_corners(x: np.ndarray, y: np.ndarray, h: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners of oriented boxes."""
    c, s = np.cos(h)[..., None], np.sin(h)[..., None]
    lx = np.array([0.5, 0.5, -0.5, -0.5]) * np.asarray(length)[..., None]
    ly = np.array([0.5, -0.5, -0.5, 0.5]) * np.asarray(width)[..., None]
    return np.stack([x[..., None] + c * lx - s * ly, y[..., None] + s * lx + c * ly], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quads ``a, b (..., 4, 2)`` -> bool (...)."""
    sep = np.zeros(np.broadcast_shapes(a.shape[:-2], b.shape[:-2]), dtype=bool)
    for poly in (a, b):
        for k in range(2):
            edge = poly[..., k + 1, :] - poly[..., k, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)[..., None, :]
            pa, pb = (a * axis).sum(-1), (b * axis).sum(-1)
            sep |= (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep


def _curve_speed(path: RoutePath, a_lat: float, b: float) -> np.ndarray:
    """Per path vertex: the highest speed from which every curve within reach can be taken at ``a_lat``."""
    vk = np.sqrt(a_lat / np.maximum(np.abs(path.kappa), 1e-4))
    out = vk.copy()
    # backward pass: v(s) <= sqrt(v(s+ds)^2 + 2 b ds)
    ds = np.diff(path.s)
    for i in range(len(out) - 2, -1, -1):
        out[i] = min(out[i], np.sqrt(out[i + 1] ** 2 + 2 * b * ds[i]))
    return out


def _idm(v: float, v_des: float, gap: float, v_lead: float, p: DriverParams) -> float:
    if v <= v_des:
        a_free = p.a_max * (1.0 - (v / max(v_des, 0.1)) ** 4)
    else:
        a_free = -min(p.b_comf, 0.8 * (v - v_des))
    if not np.isfinite(gap):
        return a_free
    s_star = p.s0 + max(0.0, v * p.headway + v * (v - v_lead) / (2.0 * np.sqrt(p.a_max * p.b_comf)))
    return a_free - p.a_max * (s_star / max(gap, 0.1)) ** 2


def simulate(actors: list[Actor], duration: float, lights: LightSchedule | None = None) -> np.ndarray:
    """Simulate all actors for ``duration`` seconds; returns the state array (n, steps, 7), steps = duration/DT + 1."""
    n, steps = len(actors), int(round(duration / DT)) + 1
    out = np.zeros((n, steps, 7))
    s = np.array([a.s0 for a in actors], dtype=np.float64)
    v = np.array([a.v0 for a in actors], dtype=np.float64)
    acc = np.zeros(n)
    drivers = [i for i, a in enumerate(actors) if a.path is not None and not a.walker]
    vcurve = {i: _curve_speed(actors[i].path, actors[i].params.a_lat, actors[i].params.b_comf) for i in drivers}
    lengths = np.array([a.size[0] for a in actors])
    widths = np.array([a.size[1] for a in actors])
    for k in range(steps):
        t = k * DT
        for i, a in enumerate(actors):
            out[i, k] = _pose_state(a, s[i], v[i], acc[i], t)
        if k == steps - 1:
            break
        centre = out[:, k, :2].copy()
        ego_rows = [i for i, a in enumerate(actors) if a.is_ego]
        for i in ego_rows:  # the ego's reference is its rear axle; others see its box centre
            h = out[i, k, 2]
            centre[i] += EGO_REAR_TO_CENTER * np.array([np.cos(h), np.sin(h)])
        present = out[:, k, 5] > 0
        for i in drivers:
            if not present[i]:
                continue
            a = actors[i]
            p = a.params
            gap, v_lead = _leader(i, actors, s[i], out[:, k], centre, present, lengths, widths, t)
            gap_l = _light_gap(a, s[i], v[i], t, lights)
            if gap_l < gap:
                gap, v_lead = gap_l, 0.0
            v_des = a.cruise
            for t0, t1, vt in a.events:
                if t0 <= t < t1:
                    v_des = vt
            v_des = min(v_des, float(np.interp(s[i], a.path.s, vcurve[i])))
            target = float(np.clip(_idm(v[i], v_des, gap, v_lead, p), -p.b_max, p.a_max))
            jerk = p.jerk_emergency if target < -p.b_comf else p.jerk
            acc[i] += float(np.clip(target - acc[i], -jerk * DT, jerk * DT))
            v_new = v[i] + acc[i] * DT
            if v_new < 0.0:
                acc[i], v_new = -v[i] / DT, 0.0
            if v_new == 0.0 and acc[i] < 0.0 and v[i] == 0.0:
                acc[i] = 0.0
            s[i] += 0.5 * (v[i] + v_new) * DT
            v[i] = v_new
        for i, a in enumerate(actors):
            if a.walker and t >= a.t_start:
                s[i] += a.cruise * DT
                v[i] = a.cruise if s[i] < a.path.length else 0.0
    return out


def _pose_state(a: Actor, s: float, v: float, acc: float, t: float) -> np.ndarray:
    if a.path is None:
        return np.array([*a.pose, 0.0, 0.0, 1.0, 0.0])
    if a.walker:
        moving = a.t_start <= t and s < a.path.length
        x, y, h = a.path.pose(min(s, a.path.length))
        speed = a.cruise if moving else 0.0
        return np.array([x, y, h, speed * np.cos(h), speed * np.sin(h), 1.0, 0.0])
    present = 1.0 if s <= a.path.length - a.front else 0.0
    d, dd = a.lateral(t)
    x, y, h = a.path.pose(s, d)
    h = h + (np.arctan2(dd, max(v, 0.5)) if dd else 0.0)
    if d:  # a line offset by d from the path moves at (1 - kappa d) times the path speed
        v = v * (1.0 - float(np.interp(s, a.path.s, a.path.kappa)) * d)
    return np.array([x, y, h, v * np.cos(h), v * np.sin(h), present, acc])


def _leader(i: int, actors: list[Actor], s_i: float, state: np.ndarray, centre: np.ndarray, present: np.ndarray,
            lengths: np.ndarray, widths: np.ndarray, t: float) -> tuple[float, float]:
    """(gap to the nearest obstacle in the corridor ahead (m), its speed along the path (m/s))."""
    a = actors[i]
    others = np.flatnonzero(present)
    others = others[others != i]
    if len(others) == 0:
        return np.inf, 0.0
    near = np.linalg.norm(centre[others] - centre[i], axis=1) < a.params.lookahead + 10
    others = others[near]
    if len(others) == 0:
        return np.inf, 0.0
    # pedestrians / cyclists are also checked at their positions 1 s and 2 s ahead
    pts, idx = [centre[others]], [others]
    for dt in (1.0, 2.0):
        movers = others[[actors[j].walker for j in others]]
        if len(movers):
            pts.append(centre[movers] + dt * state[movers, 3:5])
            idx.append(movers)
    pts, idx = np.concatenate(pts), np.concatenate(idx)
    sj, dj = a.path.project(pts, s_i - 5.0, s_i + a.params.lookahead)
    d_i, _ = a.lateral(t)
    dh = state[idx, 2] - np.interp(np.clip(sj, 0, a.path.length), a.path.s, a.path.heading)
    half_lat = 0.5 * (np.abs(lengths[idx] * np.sin(dh)) + np.abs(widths[idx] * np.cos(dh)))
    half_lon = 0.5 * (np.abs(lengths[idx] * np.cos(dh)) + np.abs(widths[idx] * np.sin(dh)))
    in_corridor = np.abs(dj - d_i) < a.size[1] / 2 + half_lat + 0.3
    front = s_i + a.front
    ahead = in_corridor & (sj + half_lon > front - 0.5) & (sj < s_i + a.params.lookahead)
    if not ahead.any():
        return np.inf, 0.0
    gaps = sj - half_lon - front
    k = np.flatnonzero(ahead)[np.argmin(gaps[ahead])]
    speed = np.hypot(*state[idx[k], 3:5]) * np.cos(dh[k])
    return max(float(gaps[k]), 0.0), max(float(speed), 0.0)


def _light_gap(a: Actor, s: float, v: float, t: float, lights: LightSchedule | None) -> float:
    """Gap from the front bumper to the next stop line whose light says stop (inf if none)."""
    if lights is None or not a.lights:
        return np.inf
    front = s + a.front
    for stop_s, group in sorted(a.lights.items()):
        dist = stop_s - front
        if dist < -0.5:
            continue
        state = lights.state(group, t)
        if state == "green":
            return np.inf
        limit = 2.5 if state == "yellow" else 4.5  # m/s² needed to stop before the line
        needed = v * v / (2.0 * max(dist, 0.05))
        return max(dist, 0.0) if needed <= limit or v < 0.5 else np.inf
    return np.inf


MAX_BACKGROUND_HOLD = 6.0  # s, longest red deferral a vehicle other than the ego may cause (else it is removed)


def clearance_hold(actors: list[Actor], states: np.ndarray, lights: LightSchedule,
                   zones: dict[int, shapely.Geometry]) -> tuple[LightSchedule | None, int | None]:
    """The ``"clearance"`` signal rule: no vehicle is in a connector of its own signal group while that group is red.

    ``zones``: group -> shapely polygon of its lane connectors (grown by a margin). A vehicle on a signalised
    path (``lights``) occupies its group's zone at a 10 Hz step when its box intersects it. At the earliest step
    where an occupying vehicle's group is red, the red onset of that interval is held (:class:`LightSchedule`
    ``holds``: the group stays yellow, the others red) until no vehicle of the group occupies the zone any more.
    Returns ``(schedule with that hold, None)``; or ``(None, i)`` when vehicle ``i`` (never the ego) would need
    a hold that starts before the log or lasts more than ``MAX_BACKGROUND_HOLD`` (it is removed instead);
    or ``(None, None)`` when no vehicle is in a red connector of its group.
    """
    rows = [i for i, a in enumerate(actors) if a.lights and a.path is not None and not a.walker]
    if not rows:
        return None, None
    group = np.array([next(iter(actors[i].lights.values())) for i in rows])
    corners = actor_corners([actors[i] for i in rows], states[rows])  # (n, steps, 4, 2)
    boxes = shapely.polygons(np.concatenate([corners, corners[:, :, :1]], axis=2))
    occupied = np.zeros(boxes.shape, dtype=bool)  # (n, steps)
    for g in np.unique(group):
        occupied[group == g] = shapely.intersects(boxes[group == g], zones[int(g)])
    occupied &= states[rows, :, 5] > 0
    steps = states.shape[1]
    times = np.arange(steps) * DT
    red = {int(g): np.array([lights.is_red(int(g), t) for t in times]) for g in np.unique(group)}
    violation = occupied & np.stack([red[int(g)] for g in group])
    if not violation.any():
        return None, None
    k = int(np.flatnonzero(violation.any(axis=0))[0])
    i = int(np.flatnonzero(violation[:, k])[0])
    g = int(group[i])
    k0 = k
    while k0 > 0 and red[g][k0 - 1]:
        k0 -= 1
    start = times[k0] - (lights.phase_time(g, times[k0]) - lights.green - lights.yellow)
    same = occupied[group == g]
    clear = [j for j in range(k, steps) if not same[:, j].any()]
    end = times[clear[0]] if clear else times[-1] + DT
    overlaps = [e for _, s, e in lights.holds if s < end and start < e - 1e-6]  # (adjacent holds do not overlap)
    if not actors[rows[i]].is_ego and (start < 0.0 or end - start > MAX_BACKGROUND_HOLD or overlaps):
        return None, rows[i]
    start = max([start, *overlaps])  # an ego's hold begins after any hold it would overlap
    holds = tuple(sorted(lights.holds + ((g, float(start), float(end)),), key=lambda h: h[1]))
    return replace(lights, holds=holds), None


def stop_positions(path: RoutePath, light_group: dict[int, int]) -> dict[float, int]:
    """Stop-line arc lengths on ``path`` (STOP_LINE_OFFSET before each signalised connector) -> group."""
    out = {}
    for key, s0 in path.marks.items():
        cid = int(key.split(":")[1])
        if cid in light_group:
            out[s0 - STOP_LINE_OFFSET] = light_group[cid]
    return out


def actor_corners(actors: list[Actor], states: np.ndarray) -> np.ndarray:
    """Box corners ``(n, steps, 4, 2)``; the ego's box is placed from its rear axle."""
    x, y, h = states[..., 0].copy(), states[..., 1].copy(), states[..., 2]
    for i, a in enumerate(actors):
        if a.is_ego:
            x[i] += EGO_REAR_TO_CENTER * np.cos(h[i])
            y[i] += EGO_REAR_TO_CENTER * np.sin(h[i])
    length = np.array([a.size[0] for a in actors])[:, None]
    width = np.array([a.size[1] for a in actors])[:, None]
    return _box_corners(x, y, h, np.broadcast_to(length, x.shape), np.broadcast_to(width, x.shape))
