"""Closed-loop rollout: LQR tracker + kinematic bicycle over 40 steps (NAVSIM ``PDMSimulator``).

``simulate`` is batched over proposals; proposals of different scenes may share one batch because the
initial state may be given per proposal. The per-step recursion is inherently sequential; its body runs
either on numpy arrays over all proposals (large batches) or on Python floats one proposal at a time
(small batches, where numpy's per-call overhead would dominate). Both run the same step functions.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .bicycle import BicycleConstants, NumpyOps, bicycle_step
from .config import PACIFICA, BicycleConfig, TrackerConfig
from .se2 import STATE_DIM, StateIndex
from .tracker import LQRConstants, TrackingPlan, tracker_step

# the state columns the tracker and bicycle step carry from one step to the next
CARRIED = [StateIndex.X, StateIndex.Y, StateIndex.HEADING, StateIndex.VX, StateIndex.AX, StateIndex.STEERING,
           StateIndex.YAW_RATE]
SCALAR_BATCH_LIMIT = 20  # batches up to this many proposals run the per-proposal float loop (measured crossover)


class ScalarOps:
    """Python-float operations for the step functions."""

    sin, cos, tan, atan2 = math.sin, math.cos, math.tan, math.atan2

    @staticmethod
    def where(cond, a, b):
        return a if cond else b

    @staticmethod
    def clip(value, low, high):
        return min(max(value, low), high)


def _rollout_numpy(init: np.ndarray, plan: TrackingPlan, lqr: LQRConstants, bike: BicycleConstants,
                   out: np.ndarray) -> None:
    x, y, h, v, a, d, w = (init[:, i].copy() for i in CARRIED)
    refs = list(zip(plan.x, plan.y, plan.heading, plan.sin, plan.cos, plan.v_ref, plan.kappa_sum,
                    plan.kappa_moment, plan.g2, plan.g1, plan.g0))
    for step, ref in enumerate(refs, start=1):
        accel_cmd, rate_cmd = tracker_step(NumpyOps, lqr, ref, x, y, h, v, d)
        x, y, h, v, a, d, rate, w_new, alpha = bicycle_step(NumpyOps, bike, x, y, h, v, a, d, w, accel_cmd, rate_cmd)
        w = w_new
        out[:, step] = np.stack([x, y, h, v, np.zeros_like(x), a, np.zeros_like(x), d, rate, w, alpha], axis=-1)


def _rollout_scalar(init: np.ndarray, plan: TrackingPlan, lqr: LQRConstants, bike: BicycleConstants,
                    out: np.ndarray) -> None:
    columns = [plan.x, plan.y, plan.heading, plan.sin, plan.cos, plan.v_ref, plan.kappa_sum, plan.kappa_moment,
               plan.g2, plan.g1, plan.g0]
    per_prop = np.stack(columns, axis=-1).transpose(1, 0, 2).tolist()  # [proposal][step] -> 11 floats
    start = init[:, CARRIED].tolist()
    rows = []
    for refs, (x, y, h, v, a, d, w) in zip(per_prop, start):
        for ref in refs:
            accel_cmd, rate_cmd = tracker_step(ScalarOps, lqr, ref, x, y, h, v, d)
            x, y, h, v, a, d, rate, w_new, alpha = bicycle_step(ScalarOps, bike, x, y, h, v, a, d, w,
                                                                accel_cmd, rate_cmd)
            w = w_new
            rows.append((x, y, h, v, 0.0, a, 0.0, d, rate, w, alpha))
    out[:, 1:] = np.array(rows).reshape(init.shape[0], -1, STATE_DIM)


@lru_cache(maxsize=16)
def _constants(tracker: TrackerConfig, bicycle: BicycleConfig) -> tuple[LQRConstants, BicycleConstants]:
    return (LQRConstants.build(tracker, PACIFICA.wheel_base),
            BicycleConstants.build(bicycle, tracker.discretization_time, PACIFICA.wheel_base))


def simulate(
    initial_state: np.ndarray,
    poses: np.ndarray,
    tracker: TrackerConfig = TrackerConfig(),
    bicycle: BicycleConfig = BicycleConfig(),
) -> np.ndarray:
    """Simulate proposals.

    initial_state: (11,) shared or (P, 11) per proposal, NAVSIM ``StateIndex`` layout (rear axle).
    poses: (P, T, 3) global rear-axle poses to track, one per 0.1 s step (T = 41 for the PDM score).
    Returns (P, T, 11) simulated states; step 0 is the initial state.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[2] != 3 or poses.shape[1] < 3:
        raise ValueError(f"simulate: poses must have shape (P, T >= 3, 3), got {poses.shape}")
    num_props, num_steps = poses.shape[:2]
    init = np.asarray(initial_state, dtype=np.float64)
    if init.shape not in ((STATE_DIM,), (num_props, STATE_DIM)):
        raise ValueError(f"simulate: initial_state must have shape (11,) or ({num_props}, 11), got {init.shape}")
    if not (np.isfinite(poses).all() and np.isfinite(init).all()):
        raise ValueError("simulate: poses and initial_state must be finite")
    init = np.broadcast_to(init, (num_props, STATE_DIM))

    plan = TrackingPlan.build(poses, tracker)
    lqr, bike = _constants(tracker, bicycle)
    states = np.empty((num_props, num_steps, STATE_DIM))
    states[:, 0] = init
    if num_props <= SCALAR_BATCH_LIMIT:
        _rollout_scalar(init, plan, lqr, bike, states)
    else:
        _rollout_numpy(init, plan, lqr, bike, states)
    return states
