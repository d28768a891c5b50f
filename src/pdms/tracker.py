"""Batched LQR trajectory tracker (NAVSIM v1.1 ``BatchLQRTracker`` semantics).

Per proposal, once per simulation, velocity and curvature profiles are fitted to the 41 reference poses by
regularised least squares. Then, at every step i, a one-step longitudinal LQR gives the acceleration that
moves the speed towards the profile speed at ``min(i + 10, 39)``, and a 10-step lateral LQR on the
linearised error dynamics (lateral error, heading error, steering angle) gives the steering rate; when
both the reference speed and the ego speed are <= 0.2 m/s a P controller stops the car instead.

The maths is NAVSIM's; the evaluation is rearranged for speed:

* The velocity fit ``min ||y - A x||^2 + lambda ||R x||^2`` has ``A^T A`` independent of the headings
  (``cos^2 + sin^2 = 1``) and ``A^T y = W^T u`` with ``u_k`` the displacement projected on the heading, so
  fit plus profile integration is one fixed (40, 40) matrix applied to ``u``.
* The curvature fit depends on the fitted speeds, but in the variables ``z = S x`` (predicted heading rate)
  its normal equations are tridiagonal and the curvature profile is ``z / dt`` (:func:`_curvature_regulariser`).
* The lateral dynamics ``M_k = I + a_k E_01 + b_k E_12`` (``a_k = v_k dt``, ``b_k = a_k / L``) are unit
  upper-triangular, and ``v_k = v_0 + k a dt`` is affine in k, so the 10-step products ``A``, ``B`` and
  the affine term ``g`` are quadratic polynomials in ``(v_0, a dt)``. Their coefficients are constants,
  except for ``g``, whose coefficients are moments of the curvature window and are precomputed for all
  40 steps at once (:class:`TrackingPlan`). What remains per step is a few dozen flops per proposal.

:func:`tracker_step` is written once for both numpy arrays (batched) and Python floats (one proposal at a
time, faster for small batches); ``ops`` supplies ``sin``, ``cos``, ``atan2``, ``where`` for either.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .config import TrackerConfig
from .se2 import normalize_angle


# ------------------------------------------------------------------------------------ profile fits

DENSE_SOLVE_LIMIT = 24  # proposals; above this the curvature systems are solved by the Thomas algorithm


def _integration_matrix(num: int, dt: float) -> np.ndarray:
    """(num, num) map from ``[x0, d_0 .. d_{num-2}]`` to the profile ``x0 + [0, cumsum(d * dt)]``."""
    integ = np.zeros((num, num))
    integ[:, 0] = 1.0
    integ[1:, 1:] = np.tril(np.full((num - 1, num - 1), dt))
    return integ


@lru_cache(maxsize=8)
def _velocity_fit_matrix(num: int, dt: float, jerk_penalty: float) -> np.ndarray:
    """(num, num) matrix H with ``velocity_profile = u @ H.T`` for heading-projected displacements u (P, num)."""
    weights = np.zeros((num, num))  # row k: coefficients of [v0, a_0..a_{num-2}] in displacement k / heading
    weights[:, 0] = dt
    weights[:, 1:] = np.tril(np.full((num, num - 1), dt * dt), k=-1)
    # NAVSIM means a first-difference ("jerk") matrix here, but its construction overwrites the
    # super-diagonal: row i penalises -a_i, and only the last row is a difference (a_{M-2} - a_{M-3}).
    diff = np.zeros((num - 2, num))
    idx = np.arange(num - 2)
    diff[idx, idx + 1] = -1.0
    diff[num - 3, num - 1] = 1.0
    normal = weights.T @ weights + jerk_penalty * diff.T @ diff
    solution = np.linalg.pinv(normal) @ weights.T  # (num, num): x = solution @ u
    return _integration_matrix(num, dt) @ solution


@lru_cache(maxsize=8)
def _curvature_regulariser(num: int, dt: float, rate_penalty: float, initial_penalty: float):
    """Diagonal (num,) and off-diagonal (num - 1,) of the penalty in predicted-heading-rate space.

    The curvature fit minimises ``||diag(v) S x - dh||^2 + x^T Q x`` over ``x = [kappa0, kappa_rate...]``
    with S lower-triangular (``S[k, 0] = dt``, ``S[k, j] = dt^2`` for 1 <= j <= k) and Q diagonal. With
    ``z = S x`` this is ``(diag(v^2) + S^-T Q S^-1) z = v * dh``, where ``S^-1`` is bidiagonal, so the
    penalty is tridiagonal, and the fitted curvature profile is simply ``z / dt``.
    """
    q = rate_penalty / dt**4
    diag = np.full(num, 2.0 * q)
    diag[0] = initial_penalty / dt**2 + q
    diag[-1] = q
    return diag, np.full(num - 1, -q)


def _solve_tridiagonal(diag: np.ndarray, off: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve symmetric tridiagonal systems: diag (P, M), shared off-diagonal (M - 1,), rhs (P, M)."""
    num = diag.shape[1]
    b, d = diag.T.copy(), rhs.T.copy()  # (M, P): one contiguous row per index
    c = np.empty((num - 1, diag.shape[0]))
    c[0] = off[0] / b[0]
    d[0] = d[0] / b[0]
    for i in range(1, num):
        m = b[i] - off[i - 1] * c[i - 1]
        if i < num - 1:
            c[i] = off[i] / m
        d[i] = (d[i] - off[i - 1] * d[i - 1]) / m
    for i in range(num - 2, -1, -1):
        d[i] -= c[i] * d[i + 1]
    return d.T


def _fit_curvature(velocity: np.ndarray, heading_delta: np.ndarray, cfg: TrackerConfig) -> np.ndarray:
    """Curvature profile (P, M) for fitted speeds (P, M) and heading increments (P, M)."""
    dt = cfg.discretization_time
    num_p, num = velocity.shape
    reg_diag, reg_off = _curvature_regulariser(num, dt, cfg.curvature_rate_penalty, cfg.initial_curvature_penalty)
    diag = velocity * velocity + reg_diag
    rhs = velocity * heading_delta
    if num_p > DENSE_SOLVE_LIMIT:  # many proposals: Thomas algorithm, vectorised over proposals
        z = _solve_tridiagonal(diag, reg_off, rhs)
    else:  # few proposals: LAPACK on the dense matrices is cheaper than 80 vector steps
        normal = np.zeros((num_p, num, num))
        idx = np.arange(num)
        normal[:, idx, idx] = diag
        normal[:, idx[1:], idx[:-1]] = reg_off
        normal[:, idx[:-1], idx[1:]] = reg_off
        z = np.linalg.solve(normal, rhs[..., None])[..., 0]
    return z / dt


def fit_profiles(poses: np.ndarray, cfg: TrackerConfig = TrackerConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and curvature profiles (P, M) fitted to poses (P, M+1, 3) sampled every ``dt``."""
    dt = cfg.discretization_time
    delta = np.diff(poses, axis=1)  # (P, M, 3)
    num = delta.shape[1]
    headings = poses[:, :-1, 2]
    projected = np.cos(headings) * delta[..., 0] + np.sin(headings) * delta[..., 1]  # (P, M)
    velocity = projected @ _velocity_fit_matrix(num, dt, cfg.jerk_penalty).T  # (P, M)

    heading_delta = normalize_angle(delta[..., 2])  # (P, M)
    curvature = _fit_curvature(velocity, heading_delta, cfg)
    return velocity, curvature


# ----------------------------------------------------------------------------------- the LQR step


@dataclass(frozen=True)
class LQRConstants:
    """Scalars of the closed-form LQR step (derived from :class:`TrackerConfig` and the wheel base)."""

    dt: float
    k_lon: float  # accel = k_lon * (v0 - v_ref)
    stop_gain: float
    stop_velocity: float
    q_lat: float
    q_head: float
    q_steer: float
    r_lat: float
    b_steer: float  # N dt
    sum_a: tuple[float, float]  # sum_k a_k = c0 v0 + c1 eps (eps = accel * dt)
    sum_ab: tuple[float, float, float]  # sum_{i>j} a_i b_j = c0 v0^2 + c1 v0 eps + c2 eps^2
    b_lat: tuple[float, float, float]  # (0) entry of the accumulated input column
    b_head: tuple[float, float]  # (1) entry of the accumulated input column
    inv_wheel_base: float

    @classmethod
    def build(cls, cfg: TrackerConfig, wheel_base: float) -> "LQRConstants":
        dt, n = cfg.discretization_time, cfg.tracking_horizon
        big_b = n * dt
        k = np.arange(n, dtype=np.float64)
        i, j = np.triu_indices(n, k=1)  # pairs j < i as (j, i)
        lo, hi = i, j  # lo < hi
        inv_l = 1.0 / wheel_base
        return cls(
            dt=dt,
            k_lon=-1.0 / (big_b * cfg.q_longitudinal * big_b + cfg.r_longitudinal) * big_b * cfg.q_longitudinal,
            stop_gain=cfg.stopping_proportional_gain,
            stop_velocity=cfg.stopping_velocity,
            q_lat=cfg.q_lateral[0],
            q_head=cfg.q_lateral[1],
            q_steer=cfg.q_lateral[2],
            r_lat=cfg.r_lateral,
            b_steer=big_b,
            sum_a=(dt * n, dt * k.sum()),
            sum_ab=(
                dt * dt * inv_l * len(lo),
                dt * dt * inv_l * float((lo + hi).sum()),
                dt * dt * inv_l * float((lo * hi).sum()),
            ),
            b_lat=(
                dt**3 * inv_l * float(lo.sum()),
                dt**3 * inv_l * float((lo * (lo + hi)).sum()),
                dt**3 * inv_l * float((lo * lo * hi).sum()),
            ),
            b_head=(dt * dt * inv_l * float(k.sum()), dt * dt * inv_l * float((k * k).sum())),
            inv_wheel_base=inv_l,
        )


@dataclass(frozen=True)
class TrackingPlan:
    """Per-step tracking references of P proposals, all (S, P) with S = number of simulated steps.

    ``g_head = -dt (v0 kappa_sum + eps kappa_moment)`` and
    ``g_lat = -dt^2 (v0^2 g2 + v0 eps g1 + eps^2 g0)`` are the affine terms of the lateral dynamics.
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    sin: np.ndarray
    cos: np.ndarray
    v_ref: np.ndarray
    kappa_sum: np.ndarray
    kappa_moment: np.ndarray
    g2: np.ndarray
    g1: np.ndarray
    g0: np.ndarray

    @classmethod
    def build(cls, poses: np.ndarray, cfg: TrackerConfig = TrackerConfig()) -> "TrackingPlan":
        """Plan for tracking poses (P, T, 3): steps 0 .. T-2."""
        velocity, curvature = fit_profiles(poses, cfg)
        num = velocity.shape[1]  # M = T - 1 profile samples
        n = cfg.tracking_horizon
        steps = np.arange(num)
        ref_idx = np.minimum(steps + n, num - 1)  # (S,)
        # curvature window kappa[i : ref_idx] padded with kappa[ref_idx]
        offsets = steps[:, None] + np.arange(n)[None, :]  # (S, N)
        window_idx = np.where(offsets < ref_idx[:, None], offsets, ref_idx[:, None])
        window = curvature[:, window_idx]  # (P, S, N)
        k = np.arange(n, dtype=np.float64)
        later = n - 1 - k  # number of steps after k
        later_sum = np.array([np.arange(m + 1, n).sum() for m in range(n)], dtype=np.float64)  # sum_{i>k} i
        dt = cfg.discretization_time
        ref = poses[:, :num]
        return cls(
            x=ref[..., 0].T.copy(),
            y=ref[..., 1].T.copy(),
            heading=ref[..., 2].T.copy(),
            sin=np.sin(ref[..., 2]).T.copy(),
            cos=np.cos(ref[..., 2]).T.copy(),
            v_ref=velocity[:, ref_idx].T.copy(),
            kappa_sum=(-dt * (window @ np.ones(n))).T.copy(),
            kappa_moment=(-dt * (window @ k)).T.copy(),
            g2=(-dt * dt * (window @ later)).T.copy(),
            g1=(-dt * dt * (window @ (later_sum + k * later))).T.copy(),
            g0=(-dt * dt * (window @ (k * later_sum))).T.copy(),
        )


def tracker_step(ops, c: LQRConstants, ref: tuple, x, y, heading, speed, steering):
    """Acceleration and steering-rate commands for one step.

    ref = (x, y, heading, sin, cos, v_ref, kappa_sum, kappa_moment, g2, g1, g0) of the proposal pose at the
    current index; arguments are numpy arrays (P,) or Python floats alike.
    """
    rx, ry, rh, rsin, rcos, v_ref, k_sum, k_mom, g2, g1, g0 = ref
    lateral0 = -(x - rx) * rsin + (y - ry) * rcos
    dh = heading - rh
    heading0 = ops.atan2(ops.sin(dh), ops.cos(dh))

    stop = (v_ref <= c.stop_velocity) & (speed <= c.stop_velocity)
    error_v = speed - v_ref
    accel = ops.where(stop, -c.stop_gain * error_v, c.k_lon * error_v)

    eps = accel * c.dt
    vv, ve, ee = speed * speed, speed * eps, eps * eps
    sum_a = c.sum_a[0] * speed + c.sum_a[1] * eps
    sum_b = sum_a * c.inv_wheel_base
    sum_ab = c.sum_ab[0] * vv + c.sum_ab[1] * ve + c.sum_ab[2] * ee
    g_lat = g2 * vv + g1 * ve + g0 * ee
    g_head = k_sum * speed + k_mom * eps
    e_lat = lateral0 + sum_a * heading0 + sum_ab * steering + g_lat
    e_head = heading0 + sum_b * steering + g_head
    e_head = ops.atan2(ops.sin(e_head), ops.cos(e_head))
    e_steer = ops.atan2(ops.sin(steering), ops.cos(steering))
    b_lat = c.b_lat[0] * vv + c.b_lat[1] * ve + c.b_lat[2] * ee
    b_head = c.b_head[0] * speed + c.b_head[1] * eps
    qb_lat, qb_head, qb_steer = c.q_lat * b_lat, c.q_head * b_head, c.q_steer * c.b_steer
    tail = qb_lat * e_lat + qb_head * e_head + qb_steer * e_steer
    denom = qb_lat * b_lat + qb_head * b_head + qb_steer * c.b_steer + c.r_lat
    rate = ops.where(stop, 0.0, -tail / denom)
    return accel, rate
