"""Traffic-light compliance (TLC), NAVSIM v2.2 ``_calculate_traffic_light_compliance``.

TLC = 0 if at some step t = 0 ... 40 the ego footprint intersects (touching counts) the polygon of a lane
connector whose light is red at that step, else 1.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import shapely

from ..geometry import closed_ring


def traffic_light_compliance(coords: np.ndarray, red_lights: Sequence[Sequence[tuple[str, shapely.Polygon]]]
                             ) -> np.ndarray:
    """TLC (P,) from footprints (P, T, 5, 2) and per-step red lights (T lists of (token, polygon))."""
    num_p, num_t = coords.shape[:2]
    frames = [t for t in range(num_t) for _ in red_lights[t]]
    scores = np.ones(num_p)
    if not frames:
        return scores
    polys = np.array([poly for t in range(num_t) for _, poly in red_lights[t]], dtype=object)
    frames = np.asarray(frames)
    ego = shapely.polygons(closed_ring(coords[:, frames]))  # (P, R)
    hit = shapely.intersects(ego, polys[None, :]).any(axis=1)
    scores[hit] = 0.0
    return scores
