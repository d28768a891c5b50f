"""Batched kinematic bicycle model about the rear axle (NAVSIM v1.1 ``BatchKinematicBicycleModel``).

One step of ``dt``:

1. first-order actuator delays: ``a' = a + dt / (dt + tau_a) (a_cmd - a)``;
   ``delta' = delta + dt / (dt + tau_delta) ((delta + dt * delta_rate_cmd) - delta)``,
   ``delta_rate' = (delta' - delta) / dt``;
2. explicit Euler with the *old* speed, heading and steering angle for x, y, heading; the speed integrates
   the delayed acceleration ``a'``; the steering angle integrates ``delta_rate'`` and is clipped to
   +-``max_steering_angle``;
3. lateral velocity and acceleration are zero; yaw rate ``v tan(delta) / L`` is taken from the new state and
   the yaw acceleration is its finite difference against the previous yaw rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import PACIFICA, BicycleConfig

TWO_PI = 2.0 * np.pi  # the new heading is wrapped by pdms.se2.principal_value, written inline for Python floats


@dataclass(frozen=True)
class BicycleConstants:
    """Scalars of one bicycle step."""

    dt: float
    accel_gain: float  # dt / (dt + tau_a)
    steering_gain: float  # dt / (dt + tau_delta)
    max_steering: float
    wheel_base: float

    @classmethod
    def build(cls, cfg: BicycleConfig, dt: float, wheel_base: float = PACIFICA.wheel_base) -> "BicycleConstants":
        return cls(dt, dt / (dt + cfg.accel_time_constant), dt / (dt + cfg.steering_angle_time_constant),
                   cfg.max_steering_angle, wheel_base)


def bicycle_step(ops, c: BicycleConstants, x, y, heading, speed, accel, steering, yaw_rate, accel_cmd, rate_cmd):
    """One step for numpy arrays (P,) or Python floats: returns the new
    (x, y, heading, speed, accel, steering, steering_rate, yaw_rate, yaw_accel)."""
    dt = c.dt
    new_accel = c.accel_gain * (accel_cmd - accel) + accel
    ideal_steering = dt * rate_cmd + steering
    delayed = c.steering_gain * (ideal_steering - steering) + steering
    new_rate = (delayed - steering) / dt
    new_x = x + speed * ops.cos(heading) * dt
    new_y = y + speed * ops.sin(heading) * dt
    new_heading = (heading + speed * ops.tan(steering) / c.wheel_base * dt + np.pi) % TWO_PI - np.pi
    new_speed = speed + new_accel * dt
    new_steering = ops.clip(steering + new_rate * dt, -c.max_steering, c.max_steering)
    new_yaw_rate = new_speed * ops.tan(new_steering) / c.wheel_base
    return new_x, new_y, new_heading, new_speed, new_accel, new_steering, new_rate, new_yaw_rate, \
        (new_yaw_rate - yaw_rate) / dt


class NumpyOps:
    """Array operations for the batched step functions."""

    sin, cos, tan, atan2, where, clip = np.sin, np.cos, np.tan, np.arctan2, np.where, np.clip
