"""Lane keeping (LK), NAVSIM v2.2 ``_calculate_lane_keeping``.

Per step t = 0 ... 40 the box centre's distance to the route centerline (shapely ``distance``) is compared
with the limit (0.5 m). Steps with the centre strictly inside an INTERSECTION polygon are skipped: they
neither count nor reset. LK = 0 once ``ceil(window / dt)`` (20) counted steps in a row exceed the limit,
else 1.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from ..geometry import CENTER


def lane_keeping(coords: np.ndarray, centerline: shapely.LineString, center_in_intersection: np.ndarray,
                 deviation_limit: float, window_s: float, interval_s: float) -> np.ndarray:
    """LK (P,) from footprints (P, T, 5, 2) and "centre in an intersection" flags (P, T)."""
    num_p, num_t = coords.shape[:2]
    centres = coords[:, :, CENTER].reshape(-1, 2)
    deviation = shapely.distance(shapely.points(centres), centerline).reshape(num_p, num_t)
    exceeds = deviation > deviation_limit
    required = int(math.ceil(window_s / interval_s))
    scores = np.ones(num_p)
    for p in range(num_p):
        run = 0
        for t in np.flatnonzero(~center_in_intersection[p]):
            run = run + 1 if exceeds[p, t] else 0
            if run >= required:
                scores[p] = 0.0
                break
    return scores
