"""Proposal poses -> 41 global rear-axle poses at 0.1 s, the way NAVSIM v1.1 builds them.

NAVSIM wraps poses in nuPlan ``EgoState`` objects inside an ``InterpolatedTrajectory`` and samples it at
``int((t0_s + 0.1 i) * 1e6)`` µs. Reproduced here on arrays, batched over proposals:

* candidate poses (ego frame, 0.5 s apart) are composed with the ego rear-axle pose as 3x3 SE(2) matrices
  (heading recovered with ``arctan2``), their node times are ``int((t0_s + 0.5 (k+1)) * 1e6)``, and the
  initial ego pose is prepended at ``t0``;
* positions are interpolated linearly in µs exactly like ``scipy.interpolate.interp1d`` (left neighbour
  found with ``searchsorted``, so a query on a node is computed from the segment ending there);
* headings are ``np.unwrap``-ped over the nodes, interpolated linearly, then wrapped to [-pi, pi)
  (nuPlan ``principal_value``);
* query times outside the nodes are clamped to the first / last node.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Sequence

import numpy as np

from .config import CANDIDATE_SAMPLING, SCORING_SAMPLING
from .se2 import compose, principal_value, relative_to_absolute

NUM_STEPS = SCORING_SAMPLING.num_poses + 1  # 41: t = 0.0 ... 4.0 s
STEP_S = SCORING_SAMPLING.interval_s  # [s] 0.1


@lru_cache(maxsize=4096)
def sampling_times_us(timestamp_us: int, num_steps: int = NUM_STEPS, step_s: float = STEP_S) -> np.ndarray:
    """(num_steps,) int64 scoring times: ``int((t0_s + step_s * i) * 1e6)`` with float arithmetic as NAVSIM."""
    horizon = (num_steps - 1) * step_s
    times_s = np.arange(0.0, horizon + step_s, step_s)[:num_steps] + timestamp_us * 1e-6
    out = np.array([int(t * 1e6) for t in times_s], dtype=np.int64)
    out.flags.writeable = False  # cached: shared between calls
    return out


@lru_cache(maxsize=4096)
def candidate_node_times_us(timestamp_us: int, num_poses: int = CANDIDATE_SAMPLING.num_poses,
                            interval_s: float = CANDIDATE_SAMPLING.interval_s) -> np.ndarray:
    """(num_poses,) int64 node times of an ego-frame trajectory (nuPlan ``_get_fixed_timesteps``)."""
    times_s = np.arange(0.0, num_poses * interval_s, interval_s)[:num_poses] + interval_s
    times_s = times_s + timestamp_us * 1e-6
    out = np.array([int(t * 1e6) for t in times_s], dtype=np.int64)
    out.flags.writeable = False  # cached: shared between calls
    return out


def interpolate_poses(node_times_us: np.ndarray, node_poses: np.ndarray, query_us: np.ndarray) -> np.ndarray:
    """Sample poses (G, N, 3) given at node times (N,) at query times (T,) -> (G, T, 3).

    Query times are clamped to [first, last] node; x, y linear, heading unwrapped-linear-wrapped.
    """
    nodes = np.asarray(node_times_us, dtype=np.float64)
    query = np.clip(np.asarray(query_us), node_times_us[0], node_times_us[-1]).astype(np.float64)
    hi = np.clip(np.searchsorted(nodes, query, side="left"), 1, len(nodes) - 1)
    lo = hi - 1
    values = np.array(node_poses, dtype=np.float64, copy=True)
    values[..., 2] = np.unwrap(values[..., 2], axis=-1)
    y_lo, y_hi = values[:, lo], values[:, hi]
    slope = (y_hi - y_lo) / (nodes[hi] - nodes[lo])[:, None]
    out = slope * (query - nodes[lo])[:, None] + y_lo
    out[..., 2] = principal_value(out[..., 2])
    return out


def candidate_poses_to_global_many(ego_poses: np.ndarray, timestamps_us: Sequence[int], candidates: np.ndarray,
                                   interval_s: float = CANDIDATE_SAMPLING.interval_s) -> np.ndarray:
    """:func:`candidate_poses_to_global` of S scenes at once: ego poses (S, 3), timestamps (S,), candidates
    (S, G, K, 3) -> (S, G, 41, 3); element for element the same operations, so the same numbers."""
    candidates = np.asarray(candidates, dtype=np.float64)
    num_scenes, num_groups, num_poses = candidates.shape[:3]
    ego = np.asarray(ego_poses, dtype=np.float64).reshape(num_scenes, 3)
    # math.cos / math.sin per scene, as the single-scene path (numpy's vectorised versions may differ in the
    # last bit)
    c0 = np.array([math.cos(float(h)) for h in ego[:, 2]])[:, None, None]
    s0 = np.array([math.sin(float(h)) for h in ego[:, 2]])[:, None, None]
    absolute = compose(c0, s0, ego[:, 0, None, None], ego[:, 1, None, None], candidates)  # (S, G, K, 3)
    start = np.broadcast_to(ego[:, None, None, :], (num_scenes, num_groups, 1, 3))
    nodes = np.concatenate([start, absolute], axis=2)  # (S, G, K + 1, 3)
    node_times = np.array([[t, *candidate_node_times_us(int(t), num_poses, interval_s)] for t in timestamps_us],
                          dtype=np.int64).reshape(num_scenes, num_poses + 1)
    query = np.stack([sampling_times_us(int(t)) for t in timestamps_us]).reshape(num_scenes, -1)
    return _interpolate_rows(node_times, nodes, query)


def _interpolate_rows(node_times_us: np.ndarray, node_poses: np.ndarray, query_us: np.ndarray) -> np.ndarray:
    """:func:`interpolate_poses` per scene: node times (S, N), poses (S, G, N, 3), queries (S, T) -> (S, G, T, 3)."""
    nodes = np.asarray(node_times_us, dtype=np.float64)
    query = np.clip(np.asarray(query_us), node_times_us[:, :1], node_times_us[:, -1:]).astype(np.float64)
    num_nodes = nodes.shape[1]
    # searchsorted(side="left") per row: the number of nodes strictly before the query
    hi = np.clip((nodes[:, None, :] < query[:, :, None]).sum(axis=2), 1, num_nodes - 1)  # (S, T)
    lo = hi - 1
    values = np.array(node_poses, dtype=np.float64, copy=True)
    values[..., 2] = np.unwrap(values[..., 2], axis=-1)
    rows = np.arange(len(nodes))[:, None]
    n_lo, n_hi = nodes[rows, lo], nodes[rows, hi]  # (S, T)
    take = lambda idx: np.take_along_axis(values, idx[:, None, :, None], axis=2)  # noqa: E731  (S, G, T, 3)
    y_lo, y_hi = take(lo), take(hi)
    slope = (y_hi - y_lo) / (n_hi - n_lo)[:, None, :, None]
    out = slope * (query - n_lo)[:, None, :, None] + y_lo
    out[..., 2] = principal_value(out[..., 2])
    return out


def candidate_poses_to_global(
    ego_pose: np.ndarray, timestamp_us: int, candidates: np.ndarray, interval_s: float = CANDIDATE_SAMPLING.interval_s
) -> np.ndarray:
    """Ego-frame candidates (G, K, 3) -> 41 global rear-axle poses (G, 41, 3) at 0.1 s (t0 prepended)."""
    candidates = np.asarray(candidates, dtype=np.float64)
    num_groups, num_poses = candidates.shape[:2]
    absolute = relative_to_absolute(np.asarray(ego_pose, dtype=np.float64), candidates)
    start = np.broadcast_to(np.asarray(ego_pose, dtype=np.float64), (num_groups, 1, 3))
    nodes = np.concatenate([start, absolute], axis=1)
    node_times = np.concatenate(
        [[timestamp_us], candidate_node_times_us(timestamp_us, num_poses, interval_s)]
    ).astype(np.int64)
    return interpolate_poses(node_times, nodes, sampling_times_us(timestamp_us))


def reference_poses_to_steps(timestamp_us: int, poses: np.ndarray,
                             interval_s: float = SCORING_SAMPLING.interval_s) -> np.ndarray:
    """Global reference poses (N, 3), pose k at ``t0 + k * interval``, -> (41, 3) at the scoring times."""
    poses = np.asarray(poses, dtype=np.float64)
    step_us = int(round(interval_s * 1e6))
    node_times = timestamp_us + step_us * np.arange(len(poses), dtype=np.int64)
    return interpolate_poses(node_times, poses[None], sampling_times_us(timestamp_us))[0]
