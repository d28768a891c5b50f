"""Time to collision within bound (TTC), NAVSIM v1.1 ``_calculate_ttc``.

The ego footprint at step t is translated (not rotated) along its heading by ``speed_t * dt`` for
dt in {0, 0.3, 0.6, 0.9} s and tested against the objects of step ``t + dt / 0.1``. Steps where the ego
is slower than 0.005 m/s are skipped. A contact is an infraction if the object's centroid is ahead
(< 30 deg off the ego heading, seen from the rear axle), or if the ego is in multiple lanes, off the
drivable area or with its rear axle inside an intersection polygon at step t and the object is not
behind (> 150 deg). A contact that is no infraction puts the token on the proposal's ignore list.

As for NC, only the first contact of each (proposal, object) pair (in step, then projection order)
decides, so all contacts come from one bulk query.
"""

from __future__ import annotations

import numpy as np
import shapely

from ..config import PDMSConfig
from ..se2 import STATE_SE2, StateIndex
from ..geometry import CENTER, MULTIPLE_LANES, NON_DRIVABLE_AREA, ObjectTable, closed_ring
from ..geometry import first_hits, overlap_pairs, relative_angle, ring_bounds


def time_to_collision_within_bound(
    states: np.ndarray,
    coords: np.ndarray,
    areas: np.ndarray,
    in_intersection: np.ndarray,
    table: ObjectTable,
    cfg: PDMSConfig,
    scene_of: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """TTC (P,) in {0, 1} and the first infraction step (P,) (inf if none).

    states: (P, T, 11); coords: (P, T, 5, 2); areas: (P, T, 3); in_intersection: (P, T) bool;
    scene_of: (P,) scene of each proposal in a merged table (default: all scene 0).
    """
    num_p, num_t = states.shape[:2]
    future = np.asarray(cfg.ttc_future_steps, dtype=np.int64)
    num_f = len(future)
    scores = np.ones(num_p)
    steps = np.full(num_p, np.inf)

    speeds = np.hypot(states[..., StateIndex.VX], states[..., StateIndex.VY])  # (P, T)
    heading = states[..., StateIndex.HEADING]
    dxy = np.stack([np.cos(heading) * speeds, np.sin(heading) * speeds], axis=-1)  # (P, T, 2)
    shifts = future.astype(np.float64) * cfg.interval_s  # (F,) [s]

    scene_of = np.zeros(num_p, dtype=np.int64) if scene_of is None else scene_of
    needed = num_t + int(future.max())
    if (table.num_frames[scene_of] < needed).any():
        raise ValueError(f"TTC needs {needed} observation frames, a scene has {int(table.num_frames.min())}")
    moving = speeds >= cfg.stopped_speed_threshold  # (P, T)
    p_idx, t_idx = np.nonzero(moving)
    if len(p_idx) == 0:
        return scores, steps
    # footprint (p, t) translated by dxy * shift_f, as (N * F) boxes; rings only built for the GEOS fallback
    base = closed_ring(coords[p_idx, t_idx])  # (N, 5, 2)
    offsets = (dxy[p_idx, t_idx][:, None, :] * shifts[None, :, None]).reshape(-1, 2)  # (N * F, 2)
    source = np.repeat(np.arange(len(p_idx)), num_f)
    bounds = ring_bounds(base)[source] + np.tile(offsets, 2)
    centers = coords[p_idx, t_idx, CENTER][source] + offsets
    axes = np.stack([np.cos(heading[p_idx, t_idx]), np.sin(heading[p_idx, t_idx])], axis=1)[source]
    frames = (table.frame_offset[scene_of[p_idx]][:, None] + t_idx[:, None] + future[None, :]).reshape(-1)
    foot, rows = overlap_pairs(table, bounds, centers, axes, frames,
                               lambda idx: base[source[idx]] + offsets[idx][:, None, :])
    if len(foot) == 0:
        return scores, steps
    sample, proj = foot // num_f, foot % num_f
    p, t = p_idx[sample], t_idx[sample]
    first = first_hits(p, table.uid[rows], t * num_f + proj)
    p, t, r = p[first], t[first], rows[first]

    rear_axle = states[p, t, STATE_SE2]
    centroids = shapely.get_coordinates(shapely.centroid(table.polygons_of(r)))
    angle = relative_angle(rear_axle, centroids)
    ahead = angle < np.deg2rad(cfg.ahead_angle_deg)
    behind = angle > np.deg2rad(cfg.behind_angle_deg)
    exposed = areas[p, t, MULTIPLE_LANES] | areas[p, t, NON_DRIVABLE_AREA] | in_intersection[p, t]
    infraction = ahead | (exposed & ~behind)

    scores[p[infraction]] = 0.0
    np.minimum.at(steps, p[infraction], t[infraction].astype(np.float64))
    return scores, steps
