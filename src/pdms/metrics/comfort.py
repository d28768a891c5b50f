"""Comfort, NAVSIM v1.1 ``pdm_comfort_metrics.ego_is_comfortable``: six terms, all must hold.

| term | signal | filter (Savitzky-Golay, ``mode='interp'``) | bound (strict) |
|---|---|---|---|
| lon. acceleration | AX | window 41, order 2 | (-4.05, 2.40) m/s^2 |
| lat. acceleration | AY | window 41, order 2 | abs < 4.89 m/s^2 |
| jerk magnitude | hypot(AX, AY) | window 8 order 2, then derivative window 41 order 2 | abs < 8.37 m/s^3 |
| lon. jerk | AX | window 8 order 2, then derivative window 41 order 2 | abs < 4.13 m/s^3 |
| yaw acceleration | unwrapped heading | 2nd derivative, window 5, order 3 | abs < 1.93 rad/s^2 |
| yaw rate | unwrapped heading | 1st derivative, window 5, order 2 | abs < 0.95 rad/s |

Every filter output is rounded to 8 decimals. The filters are linear, so each is applied as a fixed
(T, T) matrix obtained from ``scipy.signal.savgol_filter`` on the identity.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from ..config import PACIFICA, ComfortBounds
from ..se2 import StateIndex

DECIMALS = 8


@lru_cache(maxsize=32)
def _savgol_matrix(num: int, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """(num, num) matrix S with ``savgol_filter(y, ...) == y @ S`` along the last axis."""
    window = min(window, num)
    return savgol_filter(np.eye(num), window, order, deriv=deriv, delta=delta, axis=-1)


def _filter(signal: np.ndarray, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    return np.round(signal @ _savgol_matrix(signal.shape[-1], window, order, deriv, delta), DECIMALS)


def _phase_unwrap(headings: np.ndarray) -> np.ndarray:
    """Headings shifted by multiples of 2 pi so that successive differences are at most pi."""
    two_pi = 2.0 * np.pi
    adjust = np.zeros_like(headings)
    adjust[..., 1:] = np.cumsum(np.round(np.diff(headings, axis=-1) / two_pi), axis=-1)
    return headings - two_pi * adjust


def _delta(num_t: int, interval_s: float) -> float:
    """The mean time step [s] of num_t steps interval_s apart, as the filters' ``delta``."""
    return float(np.diff(np.arange(num_t).astype(np.float64) * interval_s).mean())


def _rear_axle_acceleration(states: np.ndarray) -> np.ndarray:
    """(P, T) magnitude of the rear-axle acceleration of states (P, T, 11)."""
    return np.hypot(states[..., StateIndex.AX], states[..., StateIndex.AY])


def comfort_values(states: np.ndarray, interval_s: float = 0.1) -> dict[str, np.ndarray]:
    """The six filtered signals (P, T) of states (P, T, 11)."""
    num_t = states.shape[1]
    delta = _delta(num_t, interval_s)
    ax, ay = states[..., StateIndex.AX], states[..., StateIndex.AY]
    heading = _phase_unwrap(states[..., StateIndex.HEADING])
    return {
        "lon_acceleration": _filter(ax, num_t, 2),
        "lat_acceleration": _filter(ay, num_t, 2),
        "jerk": _filter(_filter(_rear_axle_acceleration(states), 8, 2), num_t, 2, deriv=1, delta=delta),
        "lon_jerk": _filter(_filter(ax, 8, 2), num_t, 2, deriv=1, delta=delta),
        "yaw_acceleration": _filter(heading, 5, 3, deriv=2, delta=delta),
        "yaw_rate": _filter(heading, 5, 2, deriv=1, delta=delta),
    }


def _within_bounds(v: dict[str, np.ndarray], bounds: ComfortBounds) -> np.ndarray:
    """(P, 6) bool: each of the six signals (v1.1 or v2.2) strictly within its bounds at every step."""
    def within(x: np.ndarray, low: float, high: float) -> np.ndarray:
        return ((x > low) & (x < high)).all(axis=-1)

    return np.stack(
        [
            within(v["lon_acceleration"], bounds.min_lon_accel, bounds.max_lon_accel),
            within(v["lat_acceleration"], -bounds.max_abs_lat_accel, bounds.max_abs_lat_accel),
            within(v["jerk"], -bounds.max_abs_mag_jerk, bounds.max_abs_mag_jerk),
            within(v["lon_jerk"], -bounds.max_abs_lon_jerk, bounds.max_abs_lon_jerk),
            within(v["yaw_acceleration"], -bounds.max_abs_yaw_accel, bounds.max_abs_yaw_accel),
            within(v["yaw_rate"], -bounds.max_abs_yaw_rate, bounds.max_abs_yaw_rate),
        ],
        axis=-1,
    )


def comfort_terms(states: np.ndarray, bounds: ComfortBounds = ComfortBounds(), interval_s: float = 0.1) -> np.ndarray:
    """(P, 6) bool: lon. acc, lat. acc, jerk, lon. jerk, yaw acc, yaw rate within bounds at every step."""
    return _within_bounds(comfort_values(states, interval_s), bounds)


# ------------------------------------------------------------------------------------------ NAVSIM v2.2
#
# v2.2 changes the filters (``pdm_comfort_metrics`` of v2.2), bounds unchanged:
#
# | term | signal | filter |
# |---|---|---|
# | lon. / lat. acceleration | box-centre AX / AY (AX + d w^2 + d alpha, AY; d: rear axle -> centre) | 8, order 2 |
# | jerk magnitude | hypot(AX, AY) at the rear axle | window 8 order 2, then derivative window 15 order 2 |
# | lon. jerk | box-centre AX | window 8 order 2, then derivative window 15 order 2 |
# | yaw acceleration / rate | unwrapped heading | as v1.1 (window 5; order 3 / 2) |
#
# Windows are capped at the number of steps. Two-frame extended comfort compares two plans with the
# signals acceleration = hypot(AX, AY) (window 8), its derivative (window 15), yaw rate (1st derivative,
# window 5, order 2) and yaw acceleration (2nd derivative, window 5, order **2**).


def _center_ax(states: np.ndarray) -> np.ndarray:
    d = PACIFICA.rear_axle_to_center
    return states[..., StateIndex.AX] + d * states[..., StateIndex.YAW_RATE] ** 2 + d * states[..., StateIndex.YAW_ACCEL]


def comfort_values_v2(states: np.ndarray, interval_s: float = 0.1) -> dict[str, np.ndarray]:
    """The six v2.2 filtered signals (P, T) of states (P, T, 11)."""
    num_t = states.shape[1]
    delta = _delta(num_t, interval_s)
    ax_c = _center_ax(states)
    heading = _phase_unwrap(states[..., StateIndex.HEADING])
    return {
        "lon_acceleration": _filter(ax_c, 8, 2),
        "lat_acceleration": _filter(states[..., StateIndex.AY], 8, 2),
        "jerk": _filter(_filter(_rear_axle_acceleration(states), 8, 2), 15, 2, deriv=1, delta=delta),
        "lon_jerk": _filter(_filter(ax_c, 8, 2), 15, 2, deriv=1, delta=delta),
        "yaw_acceleration": _filter(heading, 5, 3, deriv=2, delta=delta),
        "yaw_rate": _filter(heading, 5, 2, deriv=1, delta=delta),
    }


def comfort_terms_v2(states: np.ndarray, bounds: ComfortBounds = ComfortBounds(),
                     interval_s: float = 0.1) -> np.ndarray:
    """(P, 6) bool, v2.2 filters: lon. acc, lat. acc, jerk, lon. jerk, yaw acc, yaw rate within bounds."""
    return _within_bounds(comfort_values_v2(states, interval_s), bounds)


EXTENDED_COMFORT_TERMS = ("acceleration", "jerk", "yaw_rate", "yaw_accel")


def extended_comfort_rms(current: np.ndarray, previous: np.ndarray, interval_s: float = 0.1) -> np.ndarray:
    """(P, 4) RMS over time of the difference of the two-frame features of states (P, T, 11) each."""
    num_t = current.shape[1]
    delta = _delta(num_t, interval_s)

    def features(states: np.ndarray) -> list[np.ndarray]:
        acc = _filter(_rear_axle_acceleration(states), 8, 2)
        heading = _phase_unwrap(states[..., StateIndex.HEADING])
        return [acc, _filter(acc, 15, 2, deriv=1, delta=delta), _filter(heading, 5, 2, deriv=1, delta=delta),
                _filter(heading, 5, 2, deriv=2, delta=delta)]

    diffs = [a - b for a, b in zip(features(current), features(previous))]
    return np.stack([np.sqrt(np.mean(d**2, axis=1)) for d in diffs], axis=-1)
