"""No at-fault collisions (NC), NAVSIM v1.1 ``_calculate_no_at_fault_collision``.

For every proposal, NAVSIM walks the 41 steps, queries the ego footprint against that step's objects and
classifies each contact (first match wins):

1. ego speed ``hypot(vx, vy) <= 0.05`` m/s: stopped ego -> not at fault;
2. object stopped (static type, or first-occurrence speed ``<= 0.05``): at fault;
3. object centroid more than 150 deg off the ego heading (seen from the rear axle): rear -> not at fault;
4. front bumper segment (FL-FR) intersects the object: front -> at fault;
5. otherwise lateral: at fault only if the ego is in multiple lanes or off the drivable area at that step.

An at-fault contact caps NC at 0 (agents) or 0.5 (static objects); a not-at-fault contact puts the token on
the proposal's ignore list for the remaining steps. Hence only each (proposal, object) pair's *first*
contact matters: all contacts are found in one bulk query and only first contacts are classified.
"""

from __future__ import annotations

import numpy as np
import shapely

from ..config import PDMSConfig
from ..se2 import STATE_SE2, StateIndex
from ..geometry import CENTER, FRONT_LEFT, FRONT_RIGHT, MULTIPLE_LANES, NON_DRIVABLE_AREA, ObjectTable, closed_ring
from ..geometry import first_hits, overlap_pairs, relative_angle, ring_bounds


def no_at_fault_collisions(
    states: np.ndarray, coords: np.ndarray, areas: np.ndarray, table: ObjectTable, cfg: PDMSConfig,
    scene_of: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NC (P,), first at-fault collision step (P,) (inf if none), and steps with any contact (P,).

    states: (P, T, 11); coords: (P, T, 5, 2) ego corners + centre; areas: (P, T, 3) ego-area flags;
    scene_of: (P,) scene of each proposal in a merged table (default: all scene 0).
    """
    num_p, num_t = states.shape[:2]
    scores = np.ones(num_p)
    steps = np.full(num_p, np.inf)
    scene_of = np.zeros(num_p, dtype=np.int64) if scene_of is None else scene_of
    if (table.num_frames[scene_of] < num_t).any():
        raise ValueError(f"NC needs {num_t} observation frames, a scene has {int(table.num_frames.min())}")
    frames = (table.frame_offset[scene_of][:, None] + np.arange(num_t)[None, :]).reshape(-1)
    rings = closed_ring(coords).reshape(-1, 5, 2)
    heading = states[..., StateIndex.HEADING].reshape(-1)
    axes = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    foot, rows = overlap_pairs(table, ring_bounds(rings), coords[:, :, CENTER].reshape(-1, 2), axes, frames,
                               lambda idx: rings[idx])
    prop, step = foot // num_t, foot % num_t
    contact_steps = np.zeros(num_p, dtype=np.int64)
    if len(foot) == 0:
        return scores, steps, contact_steps
    np.add.at(contact_steps, np.unique(foot) // num_t, 1)

    first = first_hits(prop, table.uid[rows], step)
    p, t, r = prop[first], step[first], rows[first]
    u = table.uid[r]
    state = states[p, t]
    ego_stopped = np.hypot(state[:, StateIndex.VX], state[:, StateIndex.VY]) <= cfg.collision_stopped_speed_threshold
    track_stopped = ~table.unique_is_agent[u] | (table.unique_speed[u] <= cfg.collision_stopped_speed_threshold)
    polys = table.polygons_of(r)
    centroids = shapely.get_coordinates(shapely.centroid(polys))
    behind = relative_angle(state[:, STATE_SE2], centroids) > np.deg2rad(cfg.behind_angle_deg)
    bumper = shapely.linestrings(np.stack([coords[p, t, FRONT_LEFT], coords[p, t, FRONT_RIGHT]], axis=1))
    front = shapely.intersects(bumper, polys)
    lateral_at_fault = areas[p, t, MULTIPLE_LANES] | areas[p, t, NON_DRIVABLE_AREA]
    active = ~ego_stopped & ~track_stopped & ~behind
    at_fault = ~ego_stopped & (track_stopped | (active & (front | lateral_at_fault)))

    value = np.where(table.unique_is_agent[u], 0.0, cfg.static_collision_score)
    np.minimum.at(scores, p[at_fault], value[at_fault])
    np.minimum.at(steps, p[at_fault], t[at_fault].astype(np.float64))
    return scores, steps, contact_steps
