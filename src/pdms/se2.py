"""SE(2) poses, angle wraps and the ego state layout: the one geometric vocabulary of pdms, navsim_bridge and
the agent.

Conventions (NAVSIM / nuPlan): a pose is ``(x, y, heading)``, heading in radians counter-clockwise from +x;
"local" / "ego frame" means x forward along the origin's heading, y to its left. Everything is float64.

Where NAVSIM and nuPlan compute the same thing in two ways that differ in the last bit, both are here under
their own names, each docstring naming the function it reproduces and the operations that set its bits:

* two angle wraps: :func:`principal_value` (nuPlan, ``[-pi, pi)``, a modulo) and :func:`normalize_angle`
  (NAVSIM, ``[-pi, pi]``, ``arctan2(sin, cos)``);
* global -> local: :func:`absolute_to_relative` (NAVSIM's, a BLAS matrix product: AgentInput's bits) and
  :func:`global_to_local` (written out per element);
* local -> global: :func:`relative_to_absolute` (nuPlan's 3x3 ``StateSE2`` composition, heading from the
  composed matrix: the scored proposals' bits) and :func:`local_to_global` (NAVSIM's ``rotate_state_se2``
  then a translation: the annotated boxes' bits).

The constants of the vehicle and of trajectory sampling live beside the scorer's configuration, in
:mod:`pdms.config` (``PACIFICA``, ``CANDIDATE_SAMPLING``).
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Callable

import numpy as np

__all__ = [
    "StateIndex", "STATE_DIM", "STATE_SE2", "POINT", "VELOCITY", "ACCELERATION",
    "principal_value", "normalize_angle", "rotate", "absolute_to_relative", "global_to_local",
    "relative_to_absolute", "compose", "local_to_global",
]


class StateIndex(IntEnum):
    """Columns of an ego state array ``(..., 11)``, rear axle (NAVSIM ``StateIndex``)."""

    X = 0  # [m]
    Y = 1  # [m]
    HEADING = 2  # [rad]
    VX = 3  # [m/s] longitudinal, ego frame
    VY = 4  # [m/s] lateral, ego frame
    AX = 5  # [m/s^2] longitudinal, ego frame
    AY = 6  # [m/s^2] lateral, ego frame
    STEERING = 7  # [rad] tire steering angle
    STEERING_RATE = 8  # [rad/s]
    YAW_RATE = 9  # [rad/s] angular velocity
    YAW_ACCEL = 10  # [rad/s^2] angular acceleration


STATE_DIM = len(StateIndex)  # 11
STATE_SE2 = slice(StateIndex.X, StateIndex.HEADING + 1)  # x, y, heading
POINT = slice(StateIndex.X, StateIndex.Y + 1)  # x, y
VELOCITY = slice(StateIndex.VX, StateIndex.VY + 1)  # vx, vy
ACCELERATION = slice(StateIndex.AX, StateIndex.AY + 1)  # ax, ay


# ----------------------------------------------------------------------------------------------- angle wraps


def principal_value(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to ``[-pi, pi)`` as ``(angle + pi) % 2 pi - pi``: nuPlan ``principal_value`` (default ``min_=-pi``),
    which its ``AngularInterpolator`` and the kinematic bicycle model apply."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def normalize_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to ``[-pi, pi]`` as ``arctan2(sin, cos)``: NAVSIM ``normalize_angle`` (``pdm_geometry_utils`` and
    ``navsim_scenario_utils``). Not the bits of :func:`principal_value`: an angle already in range comes back
    changed in the last bit."""
    return np.arctan2(np.sin(angle), np.cos(angle))


# -------------------------------------------------------------------------------------------- global <-> local


def rotate(xy: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotate 2D vectors ``(..., 2)`` counter-clockwise by ``angle`` (broadcast): ``(c x - s y, s x + c y)``
    with numpy's ``cos`` / ``sin``, bit for bit NAVSIM ``rotate_vector`` (``navsim_scenario_utils``)."""
    xy = np.asarray(xy, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def absolute_to_relative(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Express global poses ``(N, 3)`` in the frame of ``origin`` (3,); heading by :func:`normalize_angle`.

    Bit for bit NAVSIM v1.1's ``convert_absolute_to_relative_se2_array(StateSE2(*origin), poses)``
    (``pdm_geometry_utils``), which builds the AgentInput's ego poses: the same numpy operations on the same
    array layouts, in the same order. The rotation is a matrix product ``(N, 2) @ (2, 2)`` as there: numpy hands
    it to BLAS, whose kernels may fuse multiply-adds, so the element-wise :func:`global_to_local` would differ
    from NAVSIM in the last bit. Same numpy and BLAS, same bits.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[-1] != 3:
        raise ValueError(f"poses must be (N, 3) x, y, heading, got shape {poses.shape}")
    origin_x, origin_y, origin_heading = origin[0], origin[1], origin[2]
    theta = -origin_heading
    origin_array = np.array([[origin_x, origin_y, origin_heading]], dtype=np.float64)  # (1, 3)
    rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])  # (2, 2)
    relative = poses - origin_array  # (N, 3), a new C-contiguous array
    relative[..., :2] = relative[..., :2] @ rotation.T
    relative[:, 2] = normalize_angle(relative[:, 2])
    return relative


def global_to_local(poses: np.ndarray, origin: np.ndarray,
                    wrap: Callable[[np.ndarray], np.ndarray] = principal_value) -> np.ndarray:
    """Express global poses ``(..., 3)`` (or points ``(..., 2)``) in the frame of ``origin`` (3,), element-wise.

    ``x = c dx + s dy``, ``y = -s dx + c dy`` (``c, s`` numpy's cos / sin of the origin heading) and the heading
    ``wrap(heading - origin heading)``, :func:`principal_value` by default (nuPlan's convention);
    ``wrap=normalize_angle`` gives NAVSIM's ``[-pi, pi]``. For AgentInput's bits use :func:`absolute_to_relative`.
    """
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = poses[..., 0] - origin[0], poses[..., 1] - origin[1]
    xy = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
    if poses.shape[-1] == 2:
        return xy
    return np.concatenate([xy, wrap(poses[..., 2:3] - origin[2])], axis=-1)


def compose(cos0: np.ndarray | float, sin0: np.ndarray | float, x0: np.ndarray | float, y0: np.ndarray | float,
            poses: np.ndarray) -> np.ndarray:
    """``T_origin @ T_pose`` of 3x3 SE(2) matrices, written out, for an origin given by the cosine and sine of its
    heading and its position (scalars, or arrays broadcasting against ``poses[..., 0]``): poses ``(..., 3)`` ->
    ``(..., 3)``, heading ``arctan2`` of the composed rotation (so in ``[-pi, pi]``).

    Bit for bit nuPlan ``relative_to_absolute_poses`` (``StateSE2.as_matrix`` products, ``from_matrix``) as
    NAVSIM's ``transform_trajectory`` uses it: each entry is the dot product ``c x + (-s) y + x0 * 1`` in that
    order. The caller chooses how the cosine is computed (see :func:`relative_to_absolute`).
    """
    xr, yr, hr = poses[..., 0], poses[..., 1], poses[..., 2]
    cr, sr = np.cos(hr), np.sin(hr)
    x = cos0 * xr + (-sin0) * yr + x0
    y = sin0 * xr + cos0 * yr + y0
    heading = np.arctan2(sin0 * cr + cos0 * sr, cos0 * cr + (-sin0) * sr)
    return np.stack([x, y, heading], axis=-1)


def relative_to_absolute(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Ego-frame poses ``(..., 3)`` composed with the origin pose (3,) -> global poses ``(..., 3)``, heading in
    ``[-pi, pi]``: :func:`compose` with ``math.cos`` / ``math.sin`` of the origin heading (nuPlan builds
    ``StateSE2.as_matrix`` from a Python float; numpy's vectorised cos may differ from libm's in the last bit).
    This is how a candidate trajectory reaches the scorer (NAVSIM ``transform_trajectory``)."""
    poses = np.asarray(poses, dtype=np.float64)
    heading = float(origin[2])
    return compose(math.cos(heading), math.sin(heading), origin[0], origin[1], poses)


def local_to_global(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Poses ``(..., 3)`` (or points ``(..., 2)``) in the frame of ``origin`` (3,) -> global, element-wise.

    x, y bit for bit NAVSIM's ``gt_boxes_oriented_box`` (``navsim_scenario_utils``): :func:`rotate` by the origin
    heading (``rotate_state_se2``), then the origin position added. Heading ``normalize_angle(heading + origin
    heading)``; NAVSIM wraps the box heading a second time after the translation.
    """
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    xy = rotate(poses[..., :2], origin[2]) + origin[:2]
    if poses.shape[-1] == 2:
        return xy
    return np.concatenate([xy, normalize_angle(poses[..., 2:3] + origin[2])], axis=-1)
