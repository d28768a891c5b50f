"""The PDM-Closed reference trajectory of a scoring cache (NAVSIM v1.1 metric caching).

Steps (``abstract_pdm_closed_planner._get_closed_loop_trajectory`` with the metric-caching configuration):

1. **Forecast** (``PDMObservation.update``, ``observation_sample_res=2``): the current frame's objects except
   ``ego`` boxes and objects whose centre is more than 100 m from the ego centre; agents (vehicle, pedestrian,
   bicycle; nearest 50 / 25 / 10 to the ego centre) move at constant speed ``|v|`` along their box heading
   (flipped by pi when the velocity points backwards); static objects (nearest 50) stay. 26 maps at
   ``delta_t = 0.2 k`` s; the 10 Hz step ``i`` uses map ``i // 2``. Every red light of the current frame whose lane
   connector is on the corrected route adds a ``red_light_<id>`` polygon (the connector's) to every map. Objects
   overlapping the ego footprint at t0 (red lights: only when the ego lies fully inside) are "collided" and
   ignored by the leader search and the scorer.
2. **Proposals** (``PDMProposalManager``): paths = centerline, centerline offset -1 m (right), +1 m (left);
   x 5 IDM policies with target speed = fraction (0.2 ... 1.0) x the starting lane's speed limit (15 m/s
   when it has none) -> 15 proposals, lateral-major order.
3. **Unrolling** (``PDMGenerator``, 0.1 s, 40 steps): start = rear axle projected on each path, speed =
   logged vx. At even steps the leader is searched in the driving corridor (path substring of length
   ``max target speed x 5 s`` buffered by half the ego width, square caps): forecast objects intersecting it
   whose centroid projects ahead of the ego's progress; the nearest one by footprint distance gives
   ``x_lead = s_ego + distance`` and ``v_lead = |v| cos(heading_obj - heading_ego)`` (0 for static objects and
   red lights); without one, ``x_lead`` = path length and the rear length is half the ego length. Odd steps copy
   the previous step. NAVSIM's quirks are kept: step 1 copies the all-zero leader entry of step 0 (a brief
   braking command at the start), and one leader buffer per lateral batch is reused across its 5 proposals,
   so a proposal with a leader keeps the rear length (and, for red lights, the velocity) written by the
   previous proposal of its batch. IDM: exponent 10, ``s* = s0 + vT + v(v - v_lead) / (2 sqrt(ab))``,
   ``s_alpha = max(x_lead - x - l_r, s0)``, acceleration clipped to [-b, a], explicit Euler, no v >= 0 clamp.
4. **Selection**: the 15 proposals are simulated (``pdms.simulate``) and scored (``pdms.score_proposals``, EP
   normalised over the 15) against the forecast; the first best score wins; it is unrolled to 50 steps with
   the same IDM. The reference = its 51 poses (t = 0 ... 5 s); pose 0 is the projection of the ego onto the
   chosen path.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import shapely

import pdms
from pdms.config import PACIFICA
from pdms.epdms import score_proposals_epdms
from pdms.scenario import Observation
from pdms.se2 import normalize_angle

from ..logs import AGENT_NAMES, GlobalObjects
from .centerline import Path

RED_LIGHT_PREFIX = "red_light"
MAX_DYNAMIC = {"vehicle": 50, "pedestrian": 25, "bicycle": 10}
MAX_STATIC = 50


@dataclass(frozen=True)
class PDMClosedConfig:
    """PDM-Closed as configured by NAVSIM v1.1's ``MetricCacheProcessor``."""

    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    fallback_target_velocity: float = 15.0  # [m/s] when the starting lane has no speed limit
    min_gap_to_lead_agent: float = 1.0  # [m] IDM s0
    headway_time: float = 1.5  # [s] IDM T
    accel_max: float = 1.5  # [m/s^2] IDM a
    decel_max: float = 3.0  # [m/s^2] IDM b
    acceleration_exponent: float = 10.0  # IDM delta
    lateral_offsets: tuple[float, ...] = (-1.0, 1.0)  # [m] +: left of the centerline
    map_radius: float = 100.0  # [m] forecast object radius around the ego centre
    proposal_steps: int = 40  # unrolled & scored steps of 0.1 s
    trajectory_steps: int = 50  # steps of the final reference
    dt: float = 0.1  # [s]
    leader_update_every: int = 2  # [steps]
    forecast_sample_res: int = 2  # [steps] between forecast maps


# --------------------------------------------------------------------------------------------------------------
# Geometry helpers


def box_corners(poses: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Corners ``(N, 5, 2)`` FL, RL, RR, FR, FL of boxes with centre poses ``(N, 3)`` and sizes ``(N, >= 2)``."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    half_l = np.asarray(sizes, dtype=np.float64).reshape(len(poses), -1)[:, 0] / 2
    half_w = np.asarray(sizes, dtype=np.float64).reshape(len(poses), -1)[:, 1] / 2
    cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=np.float64)
    lon = signs[None, :, 0] * half_l[:, None]
    lat = signs[None, :, 1] * half_w[:, None]
    x = poses[:, 0:1] + lon * cos[:, None] - lat * sin[:, None]
    y = poses[:, 1:2] + lon * sin[:, None] + lat * cos[:, None]
    return np.stack([x, y], axis=-1)


def ego_footprint(rear_axle: np.ndarray) -> shapely.Polygon:
    """Pacifica footprint of a rear-axle pose ``(3,)``."""
    return ego_footprints(np.asarray(rear_axle)[None])[0]


def ego_footprints(rear_axles: np.ndarray) -> np.ndarray:
    """Pacifica footprints ``(N,)`` shapely polygons of rear-axle poses ``(N, 3)``."""
    rear_axles = np.asarray(rear_axles, dtype=np.float64).reshape(-1, 3)
    h = rear_axles[:, 2]
    centres = rear_axles.copy()
    centres[:, 0] += PACIFICA.rear_axle_to_center * np.cos(h)
    centres[:, 1] += PACIFICA.rear_axle_to_center * np.sin(h)
    sizes = np.tile([PACIFICA.length, PACIFICA.width], (len(centres), 1))
    return shapely.polygons(box_corners(centres, sizes))


def ego_centre(rear_axle: np.ndarray) -> np.ndarray:
    h = rear_axle[2]
    return np.array([rear_axle[0] + PACIFICA.rear_axle_to_center * np.cos(h),
                     rear_axle[1] + PACIFICA.rear_axle_to_center * np.sin(h)])


# --------------------------------------------------------------------------------------------------------------
# Forecast


@dataclass
class Forecast:
    """Constant-velocity forecast of the current objects, plus red lights (PDM's internal observation)."""

    tokens: list[str]  # static, then dynamic (vehicles, pedestrians, bicycles), then red lights
    names: list[str]  # object type per token ("red_light" for red lights)
    poses: np.ndarray  # (M, 3) box-centre poses at t0 (red lights: NaN)
    sizes: np.ndarray  # (M, 3)
    velocities: np.ndarray  # (M, 2) logged global velocity (unique object), 0 for static
    dxy: np.ndarray  # (M, 2) forecast displacement rate [m/s]
    maps: list[np.ndarray]  # per forecast sample: (M,) shapely polygons
    trees: list[shapely.STRtree]
    sample_res: int
    collided: set[str] = field(default_factory=set)

    def step_polygons(self, step: int) -> np.ndarray:
        return self.maps[step // self.sample_res]

    def step_tree(self, step: int) -> shapely.STRtree:
        return self.trees[step // self.sample_res]

    def is_red_light(self, k: int) -> bool:
        return RED_LIGHT_PREFIX in self.tokens[k]


def _nearest(indices: list[int], dist: np.ndarray, limit: int) -> list[int]:
    if not indices:
        return []
    order = np.argsort(dist[indices])
    return [indices[i] for i in order][:limit]


def build_forecast(
    objects: GlobalObjects,
    rear_axle: np.ndarray,
    red_light_polygons: Sequence[tuple[str, shapely.Geometry]],
    config: PDMClosedConfig = PDMClosedConfig(),
) -> Forecast:
    """PDM's internal forecast of the current frame's objects (see the module docstring, step 1).

    ``objects`` in nuPlan ``TrackedObjects`` order; ``red_light_polygons``: (lane connector id, polygon) of the
    red, on-route connectors.
    """
    centre = ego_centre(rear_axle)
    dist = np.hypot(objects.poses[:, 0] - centre[0], objects.poses[:, 1] - centre[1]) if len(objects) else np.zeros(0)
    valid = [i for i, name in enumerate(objects.names) if name != "ego" and not dist[i] > config.map_radius]
    static = [i for i in valid if objects.names[i] not in AGENT_NAMES]
    chosen = _nearest(static, dist, MAX_STATIC)
    num_static = len(chosen)
    for kind, limit in MAX_DYNAMIC.items():
        chosen += _nearest([i for i in valid if objects.names[i] == kind], dist, limit)
    tokens = [objects.track_tokens[i] for i in chosen]
    names = [objects.names[i] for i in chosen]
    poses = objects.poses[chosen].reshape(-1, 3)
    sizes = objects.sizes[chosen].reshape(-1, 3)
    velocities = objects.velocities[chosen].reshape(-1, 2)
    dxy = np.zeros((len(chosen), 2))
    for row in range(num_static, len(chosen)):
        vx, vy = velocities[row]
        heading = poses[row, 2]
        forward = abs(normalize_angle(heading - np.arctan2(vy, vx))) < np.pi / 2
        track_heading = heading if forward else normalize_angle(heading + np.pi)
        speed = np.hypot(vx, vy)
        dxy[row] = (np.cos(track_heading) * speed, np.sin(track_heading) * speed)
    corners = box_corners(poses, sizes) if len(chosen) else np.zeros((0, 5, 2))
    red_tokens = [f"{RED_LIGHT_PREFIX}_{lane_id}" for lane_id, _ in red_light_polygons]
    red_geoms = [geom for _, geom in red_light_polygons]
    maps, trees = [], []
    samples = np.arange(0, config.trajectory_steps + config.forecast_sample_res, config.forecast_sample_res)
    for sample in samples:
        delta_t = float(sample) * config.dt
        moved = corners + delta_t * dxy[:, None, :]
        polys = list(shapely.polygons(moved)) if len(chosen) else []
        geoms = np.array(polys + red_geoms, dtype=object)
        maps.append(geoms)
        trees.append(shapely.STRtree(geoms))
    forecast = Forecast(
        tokens=tokens + red_tokens,
        names=names + [RED_LIGHT_PREFIX] * len(red_tokens),
        poses=np.vstack([poses, np.full((len(red_tokens), 3), np.nan)]),
        sizes=np.vstack([sizes, np.zeros((len(red_tokens), 3))]),
        velocities=np.vstack([velocities, np.zeros((len(red_tokens), 2))]),
        dxy=np.vstack([dxy, np.zeros((len(red_tokens), 2))]),
        maps=maps,
        trees=trees,
        sample_res=config.forecast_sample_res,
    )
    ego_poly = ego_footprint(rear_axle)
    for k in sorted(trees[0].query(ego_poly, predicate="intersects")):
        if forecast.is_red_light(k) and not ego_poly.within(maps[0][k]):
            continue
        forecast.collided.add(forecast.tokens[k])
    return forecast


def forecast_observation(forecast: Forecast, num_steps: int = 51):
    """The forecast as a ``pdms.scenario.Observation`` of ``num_steps`` frames (step ``i`` = map ``i // 2``).

    Red lights are left out (the scorer skips every ``red_light`` token); collided objects stay in and are
    passed as ``collided_track_ids`` (the scorer's initial ignore lists), as in NAVSIM.
    """

    keep = np.array([k for k in range(len(forecast.tokens)) if not forecast.is_red_light(k)], dtype=np.int64)
    steps = np.arange(num_steps)
    delta_t = (steps // forecast.sample_res * forecast.sample_res).astype(np.float64) * 0.1  # (S,)
    frame = np.repeat(steps, len(keep))
    rows = np.tile(keep, num_steps)
    poses = forecast.poses[rows].copy()
    poses[:, :2] += np.repeat(delta_t, len(keep))[:, None] * forecast.dxy[rows]
    return Observation(
        num_frames=num_steps,
        frame=frame,
        tokens=tuple(forecast.tokens[k] for k in rows),
        types=tuple(forecast.names[k] for k in rows),
        poses=poses,
        sizes=forecast.sizes[rows],
        velocities=forecast.velocities[rows],
        collided_track_ids=tuple(sorted(forecast.collided)),
    )


# --------------------------------------------------------------------------------------------------------------
# Proposal generation


class ProposalGenerator:
    """Unrolls the IDM policies along the lateral paths (NAVSIM's ``PDMGenerator``)."""

    def __init__(self, paths: Sequence[Path], speed_limit: float | None, forecast: Forecast,
                 rear_axle: np.ndarray, vx: float, config: PDMClosedConfig = PDMClosedConfig()):
        self.paths = list(paths)
        self.config = config
        self.forecast = forecast
        fractions = np.asarray(config.speed_limit_fractions, dtype=np.float64)
        base = config.fallback_target_velocity if speed_limit is None else float(speed_limit)
        self.target_velocity = fractions * base
        self.num_long = len(fractions)
        num = len(self.paths) * self.num_long
        steps = config.trajectory_steps + 1
        self.poses = np.zeros((num, steps, 3))
        self.idm = np.zeros((num, steps, 2))  # progress [m], velocity [m/s]
        self.lead = np.zeros((num, steps, 3))  # progress [m], velocity [m/s], rear length [m]
        self.corridors: dict[int, shapely.Geometry] = {}
        self.rear_axle = np.asarray(rear_axle, dtype=np.float64)
        self.vx = float(vx)

    def batch(self, lateral: int) -> list[int]:
        return list(range(lateral * self.num_long, (lateral + 1) * self.num_long))

    def lateral_of(self, proposal: int) -> int:
        return proposal // self.num_long

    def _init_batch(self, lateral: int) -> None:
        path = self.paths[lateral]
        idcs = self.batch(lateral)
        s0 = float(path.project(self.rear_axle[:2]))
        self.idm[idcs, 0] = (s0, self.vx)
        self.poses[idcs, 0] = path.interpolate(s0)
        length = s0 + abs(float(np.max(self.target_velocity))) * self.config.trajectory_steps * self.config.dt
        line = path.substring(s0, length)
        self.corridors[lateral] = line.buffer(PACIFICA.width / 2, cap_style="square")

    def _update_leaders(self, idcs: list[int], t: int) -> None:
        if t % self.config.leader_update_every != 0:
            self.lead[idcs, t] = self.lead[idcs, t - 1]
            return
        lateral = self.lateral_of(idcs[0])
        path = self.paths[lateral]
        polys = self.forecast.step_polygons(t)
        hits = [int(k) for k in sorted(self.forecast.step_tree(t).query(self.corridors[lateral], predicate="intersects"))
                if self.forecast.tokens[k] not in self.forecast.collided]
        progress = np.asarray(path.project(shapely.get_coordinates(shapely.centroid(polys[hits])))) if hits else np.zeros(0)
        ego_s = self.idm[idcs, t - 1, 0]
        ahead_mask = progress[None, :] > ego_s[:, None] if hits else np.zeros((len(idcs), 0), dtype=bool)
        with_leader = np.flatnonzero(ahead_mask.any(axis=1))
        footprints = ego_footprints(self.poses[np.asarray(idcs)[with_leader], t - 1]) if len(with_leader) else []
        buffer = np.zeros(3)  # reused across the batch, as in NAVSIM
        for row, p in enumerate(idcs):
            if ahead_mask[row].any():
                ahead = [hits[j] for j in np.flatnonzero(ahead_mask[row])]
                dists = shapely.distance(footprints[int(np.searchsorted(with_leader, row))], polys[ahead])
                j = int(np.argmin(dists))
                buffer[0] = ego_s[row] + dists[j]
                if not self.forecast.is_red_light(ahead[j]):
                    buffer[1] = self._lead_velocity(ahead[j], self.poses[p, t - 1, 2])
            else:
                buffer[0] = path.linestring.length
                buffer[2] = PACIFICA.length / 2
            self.lead[p, t] = buffer

    def _lead_velocity(self, k: int, ego_heading: float) -> float:
        if self.forecast.names[k] not in AGENT_NAMES:
            return 0.0
        speed = float(np.hypot(*self.forecast.velocities[k]))
        return speed * float(np.cos(normalize_angle(self.forecast.poses[k, 2] - ego_heading)))

    def _update_idm(self, idcs: list[int], t: int) -> None:
        c = self.config
        x, v = self.idm[idcs, t - 1, 0], self.idm[idcs, t - 1, 1]
        x_lead, v_lead, l_rear = self.lead[idcs, t, 0], self.lead[idcs, t, 1], self.lead[idcs, t, 2]
        v0 = self.target_velocity[[p % self.num_long for p in idcs]]
        s_star = c.min_gap_to_lead_agent + v * c.headway_time + v * (v - v_lead) / (2 * np.sqrt(c.accel_max * c.decel_max))
        s_alpha = np.maximum(x_lead - x - l_rear, c.min_gap_to_lead_agent)
        with np.errstate(divide="ignore", invalid="ignore"):
            acc = c.accel_max * (1 - (v / v0) ** c.acceleration_exponent - (s_star / s_alpha) ** 2)
        acc = np.clip(acc, -c.decel_max, c.accel_max)
        self.idm[idcs, t, 0] = x + c.dt * v
        self.idm[idcs, t, 1] = v + c.dt * acc

    def _update_poses(self, idcs: list[int], t: int) -> None:
        path = self.paths[self.lateral_of(idcs[0])]
        self.poses[idcs, t] = path.interpolate(self.idm[idcs, t, 0])

    def _step(self, idcs: list[int], t: int) -> None:
        self._update_leaders(idcs, t)
        self._update_idm(idcs, t)
        self._update_poses(idcs, t)

    def generate(self) -> np.ndarray:
        """Poses ``(P, proposal_steps + 1, 3)`` of all proposals."""
        for lateral in range(len(self.paths)):
            self._init_batch(lateral)
            idcs = self.batch(lateral)
            for t in range(1, self.config.proposal_steps + 1):
                self._step(idcs, t)
        return self.poses[:, : self.config.proposal_steps + 1].copy()

    def extend(self, proposal: int) -> np.ndarray:
        """Unroll one proposal to ``trajectory_steps`` and return its poses ``(trajectory_steps + 1, 3)``."""
        for t in range(self.config.proposal_steps + 1, self.config.trajectory_steps + 1):
            self._step([proposal], t)
        return self.poses[proposal].copy()


# --------------------------------------------------------------------------------------------------------------
# Selection


@dataclass
class PDMClosedResult:
    poses: np.ndarray  # (51, 3) global rear-axle poses, t = 0 ... 5 s
    best: int  # proposal index (lateral-major: 0-4 centerline, 5-9 right, 10-14 left)
    scores: np.ndarray  # (15,) proposal PDM scores against the forecast


def initial_state(rear_axle: np.ndarray, velocity: Sequence[float], acceleration: Sequence[float]) -> np.ndarray:
    """NAVSIM ``StateIndex`` vector (11,) of the logged ego (steering, yaw rate and their rates 0)."""
    state = np.zeros(11)
    state[0:3] = rear_axle
    state[3:5] = velocity
    state[5:7] = acceleration
    return state


def run_pdm_closed(
    centerline: Path,
    speed_limit: float | None,
    forecast: Forecast,
    ego: dict[str, Any],
    base_scene: Any,
    config: PDMClosedConfig = PDMClosedConfig(),
    pdms_config: Any = None,
    metric: str = "pdms",
) -> PDMClosedResult:
    """Generate, simulate, score and extend the proposals.

    ``ego``: interchange ego dict. ``base_scene``: a ``pdms.Scene`` with the cache's ego, centerline, route
    lanes and drivable map (its observation is replaced by the forecast here). ``metric``: ``"pdms"`` selects
    the proposal with the v1.1 scorer (NAVSIM v1.1 caches), ``"epdms"`` with the v2.2 scorer (NAVSIM v2.2
    caches: TLC and DDC multipliers, LK, unmasked EP; the forecast's red lights count for TLC).
    """
    rear_axle = np.asarray(ego["rear_axle"], dtype=np.float64)
    paths = [centerline] + [centerline.offset(o) for o in config.lateral_offsets]
    generator = ProposalGenerator(paths, speed_limit, forecast, rear_axle, ego["velocity"][0], config)
    proposals = generator.generate()
    state0 = initial_state(rear_axle, ego["velocity"], ego["acceleration"])
    simulated = pdms.simulate(state0, proposals)
    if metric == "epdms":
        red = [(forecast.tokens[k], forecast.maps[0][k]) for k in range(len(forecast.tokens))
               if forecast.is_red_light(k)]  # the same red lights in every forecast map
        steps = config.proposal_steps + 1
        scores = score_proposals_epdms(base_scene, simulated, *(() if pdms_config is None else (pdms_config,)),
                                       observation=forecast_observation(forecast), red_lights=[red] * steps)
    elif metric == "pdms":
        scene = base_scene.with_observation(forecast_observation(forecast))
        result = pdms.score_proposals(scene, simulated) if pdms_config is None else \
            pdms.score_proposals(scene, simulated, pdms_config)
        scores = np.asarray(getattr(result, "score", result), dtype=np.float64)
    else:
        raise ValueError(f"run_pdm_closed: metric must be 'pdms' or 'epdms', got {metric!r}")
    best = int(np.argmax(scores))
    return PDMClosedResult(poses=generator.extend(best), best=best, scores=scores)
