"""The extended PDM score of NAVSIM v2.2 (EPDMS), as ``run_pdm_score_one_stage.py`` computes it.

Per scene (:func:`score_epdms`), for the PDM-Closed reference and G candidates simulated in one batch:

* multipliers NC, DAC (as v1.1), DDC (v1.1 but box-centre steps inside an INTERSECTION count 0) and TLC;
* weighted EP (``clip(raw / M, 0, 1)``, M the larger masked raw progress of the pair (reference,
  candidate), 1 if M <= 5 m), TTC (steps 0 ... 31 only), LK, HC (v2.2 comfort on the logged past ego
  states followed by the 41 simulated ones);
* background traffic: non-reactive log replay of the 41 logged frames, without the tracks whose box
  overlaps the ego at t0;
* the human-penalty filter (original scenes): the logged human trajectory is simulated and scored alone
  (no past, so its HC is 1; a batch of one, so its EP is 1); every metric the human scores exactly 0 on is
  set to 1 for the candidate.

Across scenes (:func:`score_epdms_batch`, :func:`add_extended_comfort`): two-frame extended comfort (EC)
pairs each original token with the token of the same log whose start time is the latest one before it,
at most 0.55 s earlier, and compares the two candidates' simulated states on their overlap. The final
score is ``NC DAC DDC TLC (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16``, or without EC ``/ 14`` when a token
has no predecessor among the scored ones.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field, fields, replace
from typing import Iterable, Sequence

import numpy as np
import shapely

from .api import _check_candidates, _proposal_poses, scene_and_candidates, simulate
from .config import EPDMSConfig
from .geometry import CENTER, ONCOMING_TRAFFIC, closed_ring, ego_areas, ego_coords
from .interpolation import candidate_poses_to_global
from .metrics import (drivable_area_compliance, driving_direction_compliance, no_at_fault_collisions,
                      raw_progress, time_to_collision_within_bound)
from .metrics.comfort import EXTENDED_COMFORT_TERMS, comfort_terms_v2, extended_comfort_rms
from .metrics.lane_keeping import lane_keeping
from .metrics.traffic_light import traffic_light_compliance
from .results import EPDMS, mean_metrics, result_rows
from .scenario import Observation, Scenario, ScenarioError, Scene, build_lookups
from .scene_v2 import PastHuman
from .se2 import POINT, STATE_DIM, StateIndex, principal_value

METRICS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")  # per-scene metrics, filter order
MULTIPLIERS = ("nc", "dac", "ddc", "tlc")
WEIGHTED = ("ep", "ttc", "lk", "hc", "ec")
COLUMNS = EPDMS.columns  # NAVSIM v2 one-stage result CSV
AVERAGE_TOKEN = EPDMS.average_token  # the mean row of the one-stage CSV ("average_all_frames")


@dataclass(frozen=True, eq=False)
class EPDMSProposalMetrics:
    """Per-scene v2.2 metrics of P simulated proposals (EP not yet normalised)."""

    nc: np.ndarray  # (P,)
    dac: np.ndarray
    ddc: np.ndarray
    tlc: np.ndarray
    ttc: np.ndarray
    lk: np.ndarray
    hc: np.ndarray
    hc_terms: np.ndarray  # (P, 6) bool
    progress_raw: np.ndarray  # (P,) [m]
    collision_step: np.ndarray  # (P,) inf if none
    ttc_step: np.ndarray  # (P,) inf if none
    states: np.ndarray  # (P, 41, 11)

    @property
    def multiplier(self) -> np.ndarray:
        return self.nc * self.dac * self.tlc * self.ddc  # NAVSIM's MultiMetricIndex order

    def take(self, sel: slice) -> "EPDMSProposalMetrics":
        """The metrics of proposals ``sel``."""
        return EPDMSProposalMetrics(**{f.name: getattr(self, f.name)[sel] for f in fields(self)})


@dataclass(frozen=True, eq=False)
class EPDMSResult:
    """EPDMS of G candidates of one scene; arrays of shape (G,).

    ``nc ... hc`` are after the human filter, ``raw`` holds them before it; ``ec`` is NaN until
    :func:`add_extended_comfort` has paired the scene (and stays NaN without a predecessor).
    """

    token: str
    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    tlc: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    lk: np.ndarray
    hc: np.ndarray
    ec: np.ndarray
    score: np.ndarray
    raw: dict[str, np.ndarray]  # metric -> (G,) before the human filter
    pdm_score_scorer: np.ndarray  # (G,) the scorer's own score (raw metrics, EC left out)
    reference: dict[str, np.ndarray]  # PDM-Closed's metrics in each pair, metric -> (G,)
    progress_raw: np.ndarray  # (G + 1,) [m], reference first
    human: dict[str, float] | None  # the logged human's metrics, None when the filter did not run
    overridden: tuple[str, ...]  # metrics the filter set to 1
    log_name: str
    start_time_s: float
    frame_type: str
    candidate_states: np.ndarray  # (G, 41, 11) simulated candidates (for EC)
    hc_terms: np.ndarray  # (G, 6)
    collision_step: np.ndarray  # (G,)
    ttc_step: np.ndarray  # (G,)
    ec_previous_token: str | None = None
    ec_rms: np.ndarray | None = None  # (G, 4) acceleration, jerk, yaw rate, yaw acceleration
    weights: np.ndarray = field(default_factory=lambda: EPDMSConfig().weights)  # (5,)

    def __len__(self) -> int:
        return len(self.score)

    @property
    def multiplicative_metrics_prod(self) -> np.ndarray:
        return self.nc * self.dac * self.ddc * self.tlc

    @property
    def weights_used(self) -> np.ndarray:
        """(G, 5) weights of EP, TTC, LK, HC, EC per candidate (EC's 0 where EC is NaN)."""
        w = np.tile(self.weights, (len(self), 1))
        w[np.isnan(self.ec), 4] = 0.0
        return w

    @property
    def weighted_average(self) -> np.ndarray:
        return _weighted_average(self.ep, self.ttc, self.lk, self.hc, self.ec, self.weights)

    def rows(self, token: str | None = None) -> list[dict]:
        """One dict per candidate with NAVSIM v2's one-stage CSV columns."""
        return result_rows(self, [self.token if token is None else token] * len(self), EPDMS)


def _weighted_average(ep, ttc, lk, hc, ec, weights) -> np.ndarray:
    """``compute_final_scores``: a NaN EC gets weight 0 (and value 0)."""
    missing = np.isnan(ec)
    w_ec = np.where(missing, 0.0, weights[4])
    total = ep * weights[0] + ttc * weights[1] + lk * weights[2] + hc * weights[3] + np.where(missing, 0.0, ec) * w_ec
    return total / (weights[:4].sum() + w_ec)


# ------------------------------------------------------------------------------------- scene inputs

_LOG_REPLAY: "weakref.WeakKeyDictionary[Scene, Observation]" = weakref.WeakKeyDictionary()


def log_replay_observation(scene: Scene) -> Observation:
    """The non-reactive traffic of a v2 scene: its frames without the tracks overlapping the ego at t0."""
    cached = _LOG_REPLAY.get(scene)
    if cached is not None:
        return cached
    obs = scene.observation
    table = obs.table
    first = np.flatnonzero(obs.frame == 0)
    ego = shapely.polygons(closed_ring(ego_coords(scene.initial_state[None, None]))[0, 0])
    hits = first[shapely.intersects(table.polygons[first], ego)] if len(first) else first
    colliding = {obs.tokens[k] for k in hits}
    if colliding:
        keep = np.array([t not in colliding for t in obs.tokens], dtype=bool)
        obs = Observation(num_frames=obs.num_frames, frame=obs.frame[keep],
                          tokens=tuple(t for t, k in zip(obs.tokens, keep) if k),
                          types=tuple(t for t, k in zip(obs.types, keep) if k), poses=obs.poses[keep],
                          sizes=obs.sizes[keep], velocities=obs.velocities[keep], interval_s=obs.interval_s,
                          polygons=None if obs.polygons is None else obs.polygons[keep])
    _LOG_REPLAY[scene] = obs
    return obs


def _interp1d(nodes: np.ndarray, values: np.ndarray, query: np.ndarray) -> np.ndarray:
    """``scipy.interpolate.interp1d`` (linear, axis 0) of values (N, C) at query (Q,) inside the nodes."""
    x = nodes.astype(np.float64)
    q = query.astype(np.float64)
    hi = np.clip(np.searchsorted(x, q, side="left"), 1, len(x) - 1)
    lo = hi - 1
    slope = (values[hi] - values[lo]) / (x[hi] - x[lo])[:, None]
    return slope * (q - x[lo])[:, None] + values[lo]


def history_states(past: PastHuman) -> np.ndarray:
    """(H, 11) logged ego states before t0 as NAVSIM's history comfort samples them.

    ``arange(start, end, 0.1 s)`` in µs without its last element (so t0 and, depending on µs jitter, the
    step before it are left out), interpolated like nuPlan's ``InterpolatedTrajectory`` (linear; heading
    unwrapped, interpolated, wrapped); angular velocity, acceleration and steering rate are 0.
    """
    t = past.time_us
    times = np.clip(np.arange(t[0], t[-1], 100_000, dtype=np.int64), t[0], t[-1])[:-1]
    linear = _interp1d(t, past.states[:, :7], times)  # x, y, vx, vy, ax, ay, steering angle
    heading = principal_value(_interp1d(t, np.unwrap(past.states[:, 7:8], axis=0), times)[:, 0])
    out = np.zeros((len(times), STATE_DIM))
    out[:, POINT] = linear[:, :2]
    out[:, StateIndex.HEADING] = heading
    out[:, StateIndex.VX:StateIndex.AY + 1] = linear[:, 2:6]
    out[:, StateIndex.STEERING] = linear[:, 6]
    return out


def _center_in_layer(scene: Scene, points: np.ndarray, layer_mask: np.ndarray) -> np.ndarray:
    """(N,) bool: a point is strictly inside a map polygon of the layer (NAVSIM ``is_in_layer``)."""
    index = scene.map_index
    if not layer_mask.any() or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    return index.contains(points)[:, layer_mask].any(axis=1)


def _require_v2(scene: Scene) -> None:
    if scene.v2 is None:
        raise ScenarioError(f"scene {scene.token}: EPDMS needs a NAVSIM v2 scene (a v2.2 metric cache or an "
                            "interchange file of format_version 2); this is a v1.1 scene")


def proposal_metrics_v2(scene: Scene, states: np.ndarray, config: EPDMSConfig = EPDMSConfig(),
                        history: np.ndarray | None = None, observation: Observation | None = None,
                        red_lights: Sequence | None = None) -> EPDMSProposalMetrics:
    """All per-scene v2.2 metrics of simulated states (P, 41, 11); ``history`` (H, 11) pads HC.

    By default the traffic is the scene's log replay and the red lights are ``scene.v2.red_lights``; PDM-Closed
    passes its own forecast ``observation`` and the red lights of that forecast (per step (token, polygon)).
    """
    if observation is None or red_lights is None:
        _require_v2(scene)
    observation = log_replay_observation(scene) if observation is None else observation
    red_lights = scene.v2.red_lights if red_lights is None else red_lights
    table = observation.table
    num_p, num_t = states.shape[:2]
    if observation.num_frames < num_t:
        raise ScenarioError(f"scene {scene.token}: EPDMS needs {num_t} observation frames, got "
                            f"{observation.num_frames}")
    coords = ego_coords(states)
    areas, in_intersection = ego_areas(coords, states, scene.map_index, None)
    centre_in_intersection = _center_in_layer(scene, coords[:, :, CENTER].reshape(-1, 2),
                                              scene.map_index.intersection).reshape(num_p, num_t)
    nc, collision_step, _ = no_at_fault_collisions(states, coords, areas, table, config)
    direction_areas = areas.copy()
    direction_areas[..., ONCOMING_TRAFFIC] &= ~centre_in_intersection
    ttc_steps = num_t - int(max(config.ttc_future_steps))  # steps 0 ... 40 - 9
    ttc, ttc_step = time_to_collision_within_bound(states[:, :ttc_steps], coords[:, :ttc_steps],
                                                   areas[:, :ttc_steps], in_intersection[:, :ttc_steps],
                                                   table, config)
    padded = states if history is None else np.concatenate([np.broadcast_to(history, (num_p, *history.shape)),
                                                            states], axis=1)
    hc_terms = comfort_terms_v2(padded, config.comfort, config.interval_s)
    hc = hc_terms.all(axis=1).astype(np.float64) if history is not None else np.ones(num_p)
    if history is None:
        hc_terms = np.ones_like(hc_terms)
    return EPDMSProposalMetrics(
        nc=nc,
        dac=drivable_area_compliance(areas),
        ddc=driving_direction_compliance(coords, direction_areas, config),
        tlc=traffic_light_compliance(coords, red_lights),
        ttc=ttc,
        lk=lane_keeping(coords, scene.centerline_string, centre_in_intersection,
                        config.lane_keeping_deviation_limit, config.lane_keeping_horizon_window, config.interval_s),
        hc=hc,
        hc_terms=hc_terms,
        progress_raw=raw_progress(coords, scene.centerline_string),
        collision_step=collision_step,
        ttc_step=ttc_step,
        states=states,
    )


def normalised_progress(raw: np.ndarray, multiplier: np.ndarray, threshold: float) -> np.ndarray:
    """v2.2 EP over one batch (P,): ``clip(raw / M, 0, 1)`` with M = max(raw * multiplier) if M > threshold."""
    best = (raw * multiplier).max()
    if best > threshold:
        return np.clip(raw / best, 0.0, 1.0)
    return np.ones(len(raw))


def score_proposals_epdms(scene: Scene, states: np.ndarray, config: EPDMSConfig = EPDMSConfig(),
                          observation: Observation | None = None, red_lights: Sequence | None = None) -> np.ndarray:
    """The v2.2 scorer's own score (P,) of simulated proposals normalised together, EC left out: what
    PDM-Closed uses to pick its proposal in NAVSIM v2 (no history, so HC = 1), with its forecast as
    ``observation`` (collided tracks in ``collided_track_ids``) and the forecast's red lights per step."""
    m = proposal_metrics_v2(scene, np.asarray(states, dtype=np.float64), config, None, observation, red_lights)
    ep = normalised_progress(m.progress_raw, m.multiplier, config.progress_distance_threshold)
    w = config.weights
    return m.multiplier * ((ep * w[0] + m.ttc * w[1] + m.lk * w[2] + m.hc * w[3]) / w[:4].sum())


# ------------------------------------------------------------------------------------------- scoring


def _values(m: EPDMSProposalMetrics, sel, ep: np.ndarray) -> dict[str, np.ndarray]:
    return {"nc": m.nc[sel], "dac": m.dac[sel], "ddc": m.ddc[sel], "tlc": m.tlc[sel], "ep": ep, "ttc": m.ttc[sel],
            "lk": m.lk[sel], "hc": m.hc[sel]}


def human_penalty_filter(raw: dict[str, np.ndarray], human: dict[str, float]
                         ) -> tuple[dict[str, np.ndarray], tuple[str, ...]]:
    """NAVSIM v2.2's filter: every metric the human scores exactly 0 on becomes 1 for the candidates.

    raw: metric -> (G,) candidate values; human: metric -> the human's value. Returns the filtered values and
    the overridden metrics (a human 0.5, e.g. DDC or a static-object NC, does not trigger it).
    """
    overridden = tuple(k for k in METRICS if human[k] == 0)
    final = {k: (np.ones_like(v) if k in overridden else v.copy()) for k, v in raw.items()}
    return final, overridden


def score_epdms(scene: Scene, candidates: np.ndarray, config: EPDMSConfig = EPDMSConfig()) -> EPDMSResult:
    """EPDMS of G candidates (G, 8, 3) (or one (8, 3)) against one v2 scene; EC stays NaN (see module doc)."""
    return _score_scenes([(scene, candidates)], config)[0]


def _score_scenes(pairs: Sequence[tuple[Scene, np.ndarray]], config: EPDMSConfig) -> list[EPDMSResult]:
    """EPDMS (EC NaN) of several scenes: their proposals (reference, candidates, human) in one rollout."""
    plans, poses, inits = [], [], []
    for scene, candidates in pairs:
        cand = _check_candidates(scene.token, candidates)
        _require_v2(scene)
        v2 = scene.v2
        filtered = config.human_penalty_filter and v2.frame_type == "original" and v2.human_trajectory is not None
        scene_poses = _proposal_poses(scene, cand)  # (G + 1, 41, 3)
        if filtered:
            human = candidate_poses_to_global(scene.ego.rear_axle, scene.ego.timestamp_us, v2.human_trajectory[None])
            scene_poses = np.concatenate([scene_poses, human], axis=0)
        plans.append((scene, len(cand), filtered))
        poses.append(scene_poses)
        inits.append(np.broadcast_to(scene.initial_state, (len(scene_poses), STATE_DIM)))
    if len(pairs) > 1:
        _build_lookups_v2([scene for scene, _ in pairs])
    init = inits[0][0] if len(pairs) == 1 else np.concatenate(inits, axis=0)
    states = simulate(init, np.concatenate(poses, axis=0) if len(poses) > 1 else poses[0], config)
    ends = np.cumsum([len(p) for p in poses])
    return [_scene_result(scene, num_g, filtered, states[end - len(p): end], config)
            for (scene, num_g, filtered), p, end in zip(plans, poses, ends)]


def _build_lookups_v2(scenes: Sequence[Scene]) -> None:
    """The map indices and log-replay object tables of many scenes in bulk calls (values as built one by one)."""
    from .geometry import ObjectTable

    build_lookups(scenes)  # map indices and the logged observations' tables (log replay needs them)
    observations = list({id(o): o for o in map(log_replay_observation, scenes) if "table" not in o.__dict__}.values())
    for obs, table in zip(observations, ObjectTable.build_many(observations)):
        obs.__dict__["table"] = table


def _scene_result(scene: Scene, num_g: int, filtered: bool, states: np.ndarray, config: EPDMSConfig) -> EPDMSResult:
    """One scene's result from its simulated proposals (G + 1 [+ 1 human], 41, 11)."""
    v2 = scene.v2
    history = None if v2.past_human is None else history_states(v2.past_human)
    # one metrics pass for all proposals (every metric is per proposal); the human is scored as NAVSIM scores
    # it alone: without history (HC = 1) and, below, with EP normalised over itself
    both = proposal_metrics_v2(scene, states, config, history)
    m = both.take(slice(0, num_g + 1))

    mult = m.multiplier
    best = np.maximum(m.progress_raw[0] * mult[0], m.progress_raw[1:] * mult[1:])  # pair (reference, g)
    far = best > config.progress_distance_threshold
    with np.errstate(invalid="ignore", divide="ignore"):
        ep = np.where(far, np.clip(m.progress_raw[1:] / best, 0.0, 1.0), 1.0)
        ep_ref = np.where(far, np.clip(m.progress_raw[0] / best, 0.0, 1.0), 1.0)
    raw = _values(m, slice(1, None), ep)
    final = {k: v.copy() for k, v in raw.items()}
    human_values, overridden = None, ()
    if filtered:
        h = replace(both.take(slice(num_g + 1, None)), hc=np.ones(1), hc_terms=np.ones((1, both.hc_terms.shape[1]), bool))
        h_ep = normalised_progress(h.progress_raw, h.multiplier, config.progress_distance_threshold)
        human_values = {k: float(v[0]) for k, v in _values(h, slice(None), h_ep).items()}
        final, overridden = human_penalty_filter(raw, human_values)
    w = config.weights
    scorer = (raw["nc"] * raw["dac"] * raw["tlc"] * raw["ddc"]) * (
        (raw["ep"] * w[0] + raw["ttc"] * w[1] + raw["lk"] * w[2] + raw["hc"] * w[3]) / w[:4].sum())
    ec = np.full(num_g, np.nan)
    score = (final["nc"] * final["dac"] * final["ddc"] * final["tlc"]) * _weighted_average(
        final["ep"], final["ttc"], final["lk"], final["hc"], ec, w)
    ref = _values(m, slice(0, 1), ep_ref)
    return EPDMSResult(
        token=scene.token, **final, ec=ec, score=score, raw=raw, pdm_score_scorer=scorer,
        reference={k: np.broadcast_to(v, (num_g,)).copy() for k, v in ref.items()},
        progress_raw=m.progress_raw, human=human_values, overridden=overridden, log_name=v2.log_name,
        start_time_s=v2.start_time_s, frame_type=v2.frame_type, candidate_states=m.states[1:],
        hc_terms=m.hc_terms[1:], collision_step=m.collision_step[1:], ttc_step=m.ttc_step[1:], weights=w,
    )


def predecessors(results: Sequence[EPDMSResult], max_gap_s: float = 0.55) -> dict[int, int]:
    """Index of each original result's predecessor: the previous start time of its log, if <= max_gap_s
    earlier (NAVSIM ``infer_start_adjacent_mapping``)."""
    by_log: dict[str, list[int]] = {}
    for i, r in enumerate(results):
        if r.frame_type == "original":
            by_log.setdefault(r.log_name, []).append(i)
    out = {}
    for members in by_log.values():
        members.sort(key=lambda i: results[i].start_time_s)
        for prev, cur in zip(members, members[1:]):
            if abs(results[cur].start_time_s - results[prev].start_time_s) <= max_gap_s:
                out[cur] = prev
    return out


def add_extended_comfort(results: Sequence[EPDMSResult], config: EPDMSConfig = EPDMSConfig()) -> list[EPDMSResult]:
    """Pair the results (one per token, all scored by the same agent) and fill EC and the final score."""
    results = list(results)
    bounds = config.extended_comfort
    limits = np.array([bounds.max_rms_acceleration, bounds.max_rms_jerk, bounds.max_rms_yaw_rate,
                       bounds.max_rms_yaw_accel])
    out = list(results)
    for cur, prev in predecessors(results, config.extended_comfort_max_gap_s).items():
        c, p = results[cur], results[prev]
        gap = c.start_time_s - p.start_time_s
        if not 0.0 < gap < config.extended_comfort_max_gap_s:
            raise ScenarioError(f"tokens {p.token} and {c.token} of log {c.log_name}: start times {gap:.3f} s "
                                "apart, expected 0 < gap < 0.55 s")
        if len(c) != len(p):
            raise ScenarioError(f"tokens {p.token} and {c.token}: {len(p)} and {len(c)} candidates; extended "
                                "comfort pairs candidate g with candidate g")
        k = round(gap / config.interval_s)
        rms = extended_comfort_rms(c.candidate_states[:, :-k], p.candidate_states[:, k:], config.interval_s)
        ec = (rms <= limits).all(axis=1).astype(np.float64)
        score = c.multiplicative_metrics_prod * _weighted_average(c.ep, c.ttc, c.lk, c.hc, ec, c.weights)
        out[cur] = replace(c, ec=ec, score=score, ec_previous_token=p.token, ec_rms=rms)
    return out


def score_epdms_batch(items: Iterable[Scenario | tuple[Scene, np.ndarray]],
                      config: EPDMSConfig = EPDMSConfig(), batch: int = 64,
                      extended_comfort: bool = True) -> list[EPDMSResult]:
    """EPDMS of many scenes, EC included: ``Scenario`` items (their stored candidate) or (scene, candidates).

    The proposals of up to ``batch`` consecutive scenes are rolled out together (one ``simulate`` call) and
    their map indices and object tables built in bulk; the metrics are computed per scene. The rollout's
    floating-point path depends on the batch size (``pdms.rollout``), so the last bits of a result depend on
    which scenes were batched with it (values agree to about 1e-10). ``extended_comfort=False`` leaves EC NaN
    (pair the results later with :func:`add_extended_comfort`)."""
    pairs = [scene_and_candidates(item) for item in items]
    results = [r for start in range(0, len(pairs), batch) for r in _score_scenes(pairs[start:start + batch], config)]
    return add_extended_comfort(results, config) if extended_comfort else results


def mean_row(rows: Sequence[dict]) -> dict:
    """The ``average_all_frames`` row: column means skipping NaN (invalid rows carry NaN)."""
    return {"token": AVERAGE_TOKEN, "valid": all(r["valid"] for r in rows), **mean_metrics(rows, EPDMS)}


__all__ = ["AVERAGE_TOKEN", "COLUMNS", "EPDMSProposalMetrics", "EPDMSResult", "EXTENDED_COMFORT_TERMS",
           "add_extended_comfort", "history_states", "human_penalty_filter", "log_replay_observation", "mean_row", "normalised_progress",
           "predecessors", "proposal_metrics_v2", "score_epdms", "score_epdms_batch", "score_proposals_epdms"]
