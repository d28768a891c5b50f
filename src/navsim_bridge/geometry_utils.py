"""Small SE(2) / quaternion helpers shared by the bridge modules.

Conventions (the ones NAVSIM and nuPlan use):

* a pose is ``(x, y, heading)``; heading in radians, counter-clockwise from +x;
* quaternions are ``[w, x, y, z]`` (pyquaternion order, as in OpenScene's ``ego2global_rotation``);
* "local" / "ego frame" means x forward along the heading, y to the left.

Everything is vectorised over leading dimensions and works in float64.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "wrap_angle",
    "yaw_to_quaternion",
    "quaternion_to_yaw",
    "quaternion_to_rotation_matrix",
    "rotation_matrix_z",
    "global_to_local",
    "local_to_global",
    "rotate",
    "polyline_headings",
    "polyline_arclength",
]


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_to_quaternion(yaw: np.ndarray | float) -> np.ndarray:
    """Rotation about +z by ``yaw`` as ``[w, x, y, z]``; shape ``(..., 4)``."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def quaternion_to_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rotation about z) of ``[w, x, y, z]`` quaternions, shape ``(..., 4) -> (...)``.

    The textbook z-y-x yaw, non-unit quaternions normalised. Not NAVSIM's bits: pyquaternion, which NAVSIM reads
    poses with, normalises only off-unit quaternions and writes ``w z - x y``; for that value use
    :func:`navsim_bridge.logs.quaternion_yaw`.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """``[w, x, y, z]`` (…, 4) -> rotation matrices (…, 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def rotation_matrix_z(yaw: np.ndarray | float) -> np.ndarray:
    """3x3 rotation about +z, shape ``(..., 3, 3)``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    o, i = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, o], -1), np.stack([s, c, o], -1), np.stack([o, o, i], -1)], -2)


def rotate(xy: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotate 2D vectors ``(..., 2)`` counter-clockwise by ``angle`` (broadcast)."""
    xy = np.asarray(xy, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def global_to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express global poses ``(..., 3)`` (or points ``(..., 2)``) in the frame of ``origin`` (3,)."""
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    xy = rotate(poses[..., :2] - origin[:2], -origin[2])
    if poses.shape[-1] == 2:
        return xy
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] - origin[2])], axis=-1)


def local_to_global(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Inverse of :func:`global_to_local`."""
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    xy = rotate(poses[..., :2], origin[2]) + origin[:2]
    if poses.shape[-1] == 2:
        return xy
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] + origin[2])], axis=-1)


def polyline_headings(xy: np.ndarray) -> np.ndarray:
    """Heading of each vertex of a polyline ``(N, 2)``: atan2 to the next vertex, the last repeats.

    This is nuPlan's ``discrete_path`` convention for baseline paths.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) < 2:
        raise ValueError(f"a polyline needs at least 2 vertices, got {len(xy)}")
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def polyline_arclength(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``(N,)`` of a polyline ``(N, 2)``, starting at 0."""
    xy = np.asarray(xy, dtype=np.float64)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])
