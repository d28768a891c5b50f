"""Public scoring API: ``score`` (one scene, G candidates), ``score_batch`` (many scenes),
``simulate`` and ``score_proposals`` (the building blocks PDM-Closed uses).

``score`` reproduces ``navsim.evaluate.pdm_score.pdm_score`` for every candidate: the PDM-Closed reference
and all G candidates are interpolated, simulated and scored in one batch, and each candidate's EP is
normalised within the pair (reference, candidate), which is exactly the official batch of two.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Iterable, Sequence

import numpy as np

from .aggregate import batch_progress, pairwise_progress, pdm_score
from .config import PDMSConfig
from .geometry import MapIndex, ObjectTable, ego_areas, ego_coords
from .interpolation import candidate_poses_to_global, candidate_poses_to_global_many
from .metrics import (
    comfort_terms,
    drivable_area_compliance,
    driving_direction_compliance,
    no_at_fault_collisions,
    raw_progress,
    time_to_collision_within_bound,
)
from .results import result_rows
from .rollout import simulate as _simulate
from .scenario import CANDIDATE_POSES, Scenario, Scene, ScenarioError, build_lookups
from .se2 import STATE_DIM


@dataclass(frozen=True, eq=False)
class ProposalMetrics:
    """Un-normalised metrics of P simulated proposals (before EP normalisation)."""

    nc: np.ndarray  # (P,) 0 / 0.5 / 1
    dac: np.ndarray  # (P,) 0 / 1
    ddc: np.ndarray  # (P,) 0 / 0.5 / 1
    ttc: np.ndarray  # (P,) 0 / 1
    comfort: np.ndarray  # (P,) 0 / 1
    comfort_terms: np.ndarray  # (P, 6) bool
    progress_raw: np.ndarray  # (P,) [m]
    collision_step: np.ndarray  # (P,) first at-fault collision step, inf if none
    ttc_step: np.ndarray  # (P,) first TTC infraction step, inf if none
    contact_steps: np.ndarray  # (P,) steps at which the footprint touches any object
    ego_areas: np.ndarray  # (P, 41, 3) bool: multiple lanes, non-drivable area, oncoming traffic
    states: np.ndarray  # (P, 41, 11)


    def take(self, sel: slice) -> "ProposalMetrics":
        """The metrics of proposals ``sel``."""
        return ProposalMetrics(**{f.name: getattr(self, f.name)[sel] for f in fields(self)})


@dataclass(frozen=True, eq=False)
class ScoreDetails:
    """Per-proposal diagnostics; index 0 is the PDM-Closed reference for :func:`score`."""

    metrics: ProposalMetrics

    @property
    def sim_states(self) -> np.ndarray:  # (P, 41, 11)
        return self.metrics.states

    @property
    def ego_areas(self) -> np.ndarray:  # (P, 41, 3)
        return self.metrics.ego_areas

    @property
    def progress_raw(self) -> np.ndarray:  # (P,)
        return self.metrics.progress_raw

    @property
    def collision_step(self) -> np.ndarray:  # (P,)
        return self.metrics.collision_step

    @property
    def ttc_step(self) -> np.ndarray:  # (P,)
        return self.metrics.ttc_step

    @property
    def comfort_terms(self) -> np.ndarray:  # (P, 6)
        return self.metrics.comfort_terms


@dataclass(frozen=True, eq=False)
class PDMSResult:
    """Scores of G trajectories of one scene; arrays of shape (G,)."""

    token: str
    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    score: np.ndarray
    details: ScoreDetails | None = None

    def __len__(self) -> int:
        return len(self.score)

    def rows(self, token: str | None = None) -> list[dict]:
        """One dict per trajectory with NAVSIM's CSV columns (``token`` defaults to the scene token)."""
        return result_rows(self, [self.token if token is None else token] * len(self))

    def score_with(self, config: PDMSConfig) -> np.ndarray:
        """The PDMS (G,) of these sub-scores aggregated with ``config``'s weights (e.g. evaluation weights for
        a result scored with reward weights: the sub-scores, EP included, do not depend on the weights)."""
        return pdm_score(self.nc, self.dac, self.ep, self.ttc, self.comfort, self.ddc, config)


def simulate(initial_state: np.ndarray, poses: np.ndarray, config: PDMSConfig = PDMSConfig()) -> np.ndarray:
    """LQR + kinematic bicycle rollout: initial state (11,) or (P, 11), global poses (P, 41, 3) -> (P, 41, 11)."""
    return _simulate(initial_state, poses, config.tracker, config.bicycle)


def _metrics(states: np.ndarray, scene_of: np.ndarray | None, table: ObjectTable, index: MapIndex,
             centerlines, config: PDMSConfig) -> ProposalMetrics:
    """All sub-metrics of states (P, 41, 11); ``scene_of`` (P,) indexes merged tables (None: one scene)."""
    coords = ego_coords(states)
    areas, in_intersection = ego_areas(coords, states, index, scene_of)
    nc, collision_step, contacts = no_at_fault_collisions(states, coords, areas, table, config, scene_of)
    ttc, ttc_step = time_to_collision_within_bound(states, coords, areas, in_intersection, table, config, scene_of)
    terms = comfort_terms(states, config.comfort, config.interval_s)
    return ProposalMetrics(
        nc=nc,
        dac=drivable_area_compliance(areas),
        ddc=driving_direction_compliance(coords, areas, config),
        ttc=ttc,
        comfort=terms.all(axis=1).astype(np.float64),
        comfort_terms=terms,
        progress_raw=raw_progress(coords, centerlines),
        collision_step=collision_step,
        ttc_step=ttc_step,
        contact_steps=contacts,
        ego_areas=areas,
        states=states,
    )


def _check_states(token: str, states: np.ndarray, config: PDMSConfig) -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 3 or states.shape[1:] != (config.num_poses + 1, STATE_DIM):
        raise ValueError(f"scene {token}: states must have shape (P, 41, 11), got {states.shape}")
    if not np.isfinite(states).all():
        raise ValueError(f"scene {token}: states must be finite")
    return states


def proposal_metrics(scene: Scene, states: np.ndarray, config: PDMSConfig = PDMSConfig()) -> ProposalMetrics:
    """All v1.1 sub-metrics of simulated states (P, 41, 11) in ``scene`` (its map and observation)."""
    states = _check_states(scene.token, states, config)
    return _metrics(states, None, scene.observation.table, scene.map_index, scene.centerline_string, config)


def _many_metrics(scenes: Sequence[Scene], counts: Sequence[int], states: np.ndarray,
                  config: PDMSConfig) -> list[ProposalMetrics]:
    """Metrics of several scenes' proposals (states stacked in scene order) in one set of bulk calls."""
    scene_of = np.repeat(np.arange(len(scenes)), counts)
    table = ObjectTable.merge([s.observation.table for s in scenes])
    index = MapIndex.merge([s.map_index for s in scenes])
    lines = np.array([s.centerline_string for s in scenes], dtype=object)[scene_of]
    m = _metrics(states, scene_of, table, index, lines, config)
    ends = np.cumsum(counts)
    return [m.take(slice(int(e - n), int(e))) for n, e in zip(counts, ends)]


def _result(token: str, m: ProposalMetrics, ep: np.ndarray, sel: slice, config: PDMSConfig,
            details: bool) -> PDMSResult:
    score = pdm_score(m.nc[sel], m.dac[sel], ep, m.ttc[sel], m.comfort[sel], m.ddc[sel], config)
    return PDMSResult(
        token=token, nc=m.nc[sel], dac=m.dac[sel], ddc=m.ddc[sel], ep=ep, ttc=m.ttc[sel],
        comfort=m.comfort[sel], score=score, details=ScoreDetails(m) if details else None,
    )


def score_proposals(scene: Scene, states: np.ndarray, config: PDMSConfig = PDMSConfig(),
                    details: bool = False) -> PDMSResult:
    """Score simulated proposals (P, 41, 11) with EP normalised over all P (NAVSIM ``PDMScorer``)."""
    m = proposal_metrics(scene, states, config)
    ep = batch_progress(m.progress_raw, m.nc * m.dac, config.progress_distance_threshold)
    return _result(scene.token, m, ep, slice(None), config, details)


def scene_and_candidates(item: Scenario | tuple[Scene, np.ndarray]) -> tuple[Scene, np.ndarray]:
    """One item of a batch: a ``Scenario`` (its stored candidate) or a ``(scene, candidates)`` pair."""
    if isinstance(item, Scenario):
        if item.candidate is None:
            raise ScenarioError(f"scenario {item.token}: no candidate to score")
        return item.scene, item.candidate
    return item


def _check_candidates(token: str, candidates: np.ndarray) -> np.ndarray:
    cand = np.asarray(candidates, dtype=np.float64)
    if cand.ndim == 2:
        cand = cand[None]
    if cand.ndim != 3 or cand.shape[1:] != (CANDIDATE_POSES, 3):
        raise ScenarioError(f"scenario {token}: candidates must have shape (G, 8, 3), got {np.shape(candidates)}")
    bad = np.argwhere(~np.isfinite(cand))
    if len(bad):
        g, k, j = bad[0]
        kind = "NaN" if np.isnan(cand[g, k, j]) else "Inf"
        raise ScenarioError(f"scenario {token}: candidates[{g}][{k}][{j}] is {kind}")
    return cand


def _proposal_poses(scene: Scene, candidates: np.ndarray) -> np.ndarray:
    """(G + 1, 41, 3): reference then candidates, global rear-axle poses at the scoring times."""
    cand = candidate_poses_to_global(scene.ego.rear_axle, scene.ego.timestamp_us, candidates)
    return np.concatenate([scene.reference_steps[None], cand], axis=0)


def _proposal_poses_many(scenes: Sequence[Scene], candidates: Sequence[np.ndarray]) -> list[np.ndarray]:
    """:func:`_proposal_poses` of many scenes, the candidates of scenes with equally many interpolated together."""
    out: list[np.ndarray | None] = [None] * len(scenes)
    by_count: dict[int, list[int]] = {}
    for i, cand in enumerate(candidates):
        by_count.setdefault(len(cand), []).append(i)
    for idx in by_count.values():
        glob = candidate_poses_to_global_many(np.stack([scenes[i].ego.rear_axle for i in idx]),
                                              [scenes[i].ego.timestamp_us for i in idx],
                                              np.stack([candidates[i] for i in idx]))
        for i, g in zip(idx, glob):
            out[i] = np.concatenate([scenes[i].reference_steps[None], g], axis=0)
    return out


def _pairwise_result(scene: Scene, m: ProposalMetrics, config: PDMSConfig, details: bool) -> PDMSResult:
    """Candidates 1.. of ``m`` scored against the reference at index 0."""
    mult = m.nc * m.dac
    ep = pairwise_progress(m.progress_raw[0], mult[0], m.progress_raw[1:], mult[1:],
                           config.progress_distance_threshold)
    return _result(scene.token, m, ep, slice(1, None), config, details)


def score(scene: Scene, candidates: np.ndarray, config: PDMSConfig = PDMSConfig(),
          details: bool = False) -> PDMSResult:
    """Score G candidates (G, 8, 3) (or one (8, 3)), ego frame at 0.5 s, against one scene."""
    cand = _check_candidates(scene.token, candidates)
    states = simulate(scene.initial_state, _proposal_poses(scene, cand), config)
    m = _metrics(states, None, scene.observation.table, scene.map_index, scene.centerline_string, config)
    return _pairwise_result(scene, m, config, details)


def score_batch(
    items: Iterable[Scenario | tuple[Scene, np.ndarray]],
    config: PDMSConfig = PDMSConfig(),
    details: bool = False,
    chunk: int = 256,
    metric_batch: int = 64,
) -> list[PDMSResult]:
    """Score many scenes in one process: ``Scenario`` items (their stored candidate) or (scene, candidates).

    Proposals are independent, so the rollout is batched over up to ``chunk`` scenes at once and the
    metrics over groups of scenes with up to ``metric_batch`` proposals (merged map / object tables).
    """
    results: list[PDMSResult] = []
    pending: list[tuple[Scene, int]] = []  # (scene, proposals = 1 reference + G candidates)
    candidates: list[np.ndarray] = []  # (G, 8, 3) of each pending scene

    def flush() -> None:
        if not pending:
            return
        scenes = [scene for scene, _ in pending]
        build_lookups(scenes)
        poses = _proposal_poses_many(scenes, candidates)
        inits = [np.broadcast_to(scene.initial_state, (n, STATE_DIM)) for scene, n in pending]
        states = simulate(np.concatenate(inits, axis=0), np.concatenate(poses, axis=0), config)
        start = 0
        group: list[tuple[Scene, int]] = []

        def run(group: list[tuple[Scene, int]], start: int) -> None:
            scenes, counts = [g[0] for g in group], [g[1] for g in group]
            block = states[start : start + sum(counts)]
            for scene, m in zip(scenes, _many_metrics(scenes, counts, block, config)):
                results.append(_pairwise_result(scene, m, config, details))

        group_start = 0
        for scene, n in pending:
            if group and sum(g[1] for g in group) + n > metric_batch:
                run(group, group_start)
                group_start, group = start, []
            group.append((scene, n))
            start += n
        run(group, group_start)
        pending.clear()
        candidates.clear()

    for item in items:
        scene, cand = scene_and_candidates(item)
        cand = _check_candidates(scene.token, cand)
        pending.append((scene, len(cand) + 1))
        candidates.append(cand)
        if len(pending) >= chunk:
            flush()
    flush()
    return results
