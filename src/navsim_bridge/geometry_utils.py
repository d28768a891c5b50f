"""Quaternion, 3D rotation and polyline helpers of the bridge (the synthetic world and the map writer).

Quaternions are ``[w, x, y, z]`` (pyquaternion order, as in OpenScene's ``ego2global_rotation``); NAVSIM's yaw
of one is :func:`navsim_bridge.logs.quaternion_yaw`. Planar poses, angle wraps and frame changes are
:mod:`pdms.se2`. Everything is vectorised over leading dimensions and works in float64.
"""
from __future__ import annotations

import numpy as np

__all__ = ["yaw_to_quaternion", "rotation_matrix_z", "polyline_headings", "polyline_arclength"]


def yaw_to_quaternion(yaw: np.ndarray | float) -> np.ndarray:
    """Rotation about +z by ``yaw`` as ``[w, x, y, z]``; shape ``(..., 4)``."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def rotation_matrix_z(yaw: np.ndarray | float) -> np.ndarray:
    """3x3 rotation about +z, shape ``(..., 3, 3)``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    o, i = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, o], -1), np.stack([s, c, o], -1), np.stack([o, o, i], -1)], -2)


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
