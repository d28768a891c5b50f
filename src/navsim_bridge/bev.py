"""Bird's-eye-view pictures of one scored scene (matplotlib, written as PNG).

Everything is drawn in the ego frame at t0, turned so that the ego drives up the page (ego x -> up,
ego y -> left). Drawn, bottom to top:

* the drivable-area map (roadblocks, intersections, car parks; grey), lanes and lane connectors (thin outlines),
  on-route lanes (light blue), the route centerline (dotted);
* tracked objects at t0 (vehicles blue, pedestrians/bicycles orange, static objects dark grey) with faint boxes
  at 1, 2, 3 and 4 s and their centre paths;
* the PDM-Closed reference (green, 0 ... 4 s), the agent's 8 poses (red markers) and the ego footprints of the
  *simulated* agent trajectory every 0.5 s (red outlines) - the states the score was computed on;
* the ego box at t0 (black).

The title carries the sub-scores NC, DAC, TTC, C, EP and the PDMS (with ``table=pdms.results.EPDMS``: NC ... EC
and the EPDMS). Input is the interchange scenario dict of
the scoring cache (`docs/scenario-format.md`) plus the scores and simulated states the caller computed
(`pdms-eval --plots`: `navsim_bridge.evaluate.render_plots`); this module only draws.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pdms.atomic_files import atomic_path
from pdms.config import PACIFICA
from pdms.results import PDMS, REPORT_KEYS, ResultTable
from pdms.se2 import global_to_local as to_ego

DRIVABLE_TYPES = ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA", "DRIVABLE_AREA")
LANE_TYPES = ("LANE", "LANE_CONNECTOR")
AGENT_COLORS = {"vehicle": "#1f5fbf", "pedestrian": "#e08a00", "bicycle": "#e08a00"}
STATIC_COLOR = "#555555"
STEPS_PER_S = 10  # observation and simulation run at 10 Hz


def box_corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, front: np.ndarray | float,
                rear: np.ndarray | float, half_width: np.ndarray | float) -> np.ndarray:
    """Corners (N, 4, 2) of boxes extending `front` ahead of / `rear` behind the reference point."""
    x, y, heading = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (x, y, heading))
    c, s = np.cos(heading), np.sin(heading)
    lon = np.stack([np.broadcast_to(front, x.shape), -np.broadcast_to(rear, x.shape),
                    -np.broadcast_to(rear, x.shape), np.broadcast_to(front, x.shape)], axis=-1)  # (N, 4)
    hw = np.broadcast_to(half_width, x.shape)[:, None]
    lat = np.concatenate([hw, hw, -hw, -hw], axis=-1)  # (N, 4)
    cx = x[:, None] + c[:, None] * lon - s[:, None] * lat
    cy = y[:, None] + s[:, None] * lon + c[:, None] * lat
    return np.stack([cx, cy], axis=-1)


def _page(xy: np.ndarray) -> np.ndarray:
    """Ego frame -> page coordinates (ego forward = up, ego left = left)."""
    return np.stack([-xy[..., 1], xy[..., 0]], axis=-1)


def _ring(obj: Mapping[str, Any]) -> np.ndarray | None:
    if "polygon" in obj:
        return np.asarray(obj["polygon"], dtype=np.float64)
    if "wkt" in obj:
        import shapely

        geom = shapely.from_wkt(obj["wkt"])
        if geom.geom_type == "Polygon":
            return np.asarray(geom.exterior.coords, dtype=np.float64)
    return None


def _view_box(points: Sequence[np.ndarray], margin: float = 12.0, min_half: float = 25.0) -> tuple:
    pts = np.concatenate([p.reshape(-1, 2) for p in points if p.size], axis=0)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2
    half = max(min_half, float(np.max(hi - lo)) / 2 + margin)
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def score_title(scores: Mapping[str, float], table: ResultTable = PDMS) -> str:
    """'NC 1.00 · DAC 1.00 · ... · PDMS 0.87' from a mapping with keys nc, dac, ttc, comfort, ep, score (EPDMS:
    its metrics in column order)."""
    keys = REPORT_KEYS if table is PDMS else table.keys
    return " · ".join(f"{table.label(key)} {float(scores[key]):.2f}" for key in keys if key in scores)


def render_bev(path: str | os.PathLike, scenario: Mapping[str, Any], candidate: np.ndarray,
               simulated: np.ndarray | None, scores: Mapping[str, float], title: str = "",
               table: ResultTable = PDMS) -> Path:
    """Draw one scene (interchange dict), the agent's (8, 3) ego-frame poses and its simulated states (41, >=3
    global rear-axle x, y, heading) into a PNG at `path` (written atomically). Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as PolygonPatch

    ego = scenario["ego"]["rear_axle"]
    route = set(scenario.get("route_lane_ids", []))
    fig, ax = plt.subplots(figsize=(7.5, 7.5), dpi=110)

    for obj in scenario.get("map", []):
        ring = _ring(obj)
        if ring is None or len(ring) < 3:
            continue
        page = _page(to_ego(ring, ego))
        if obj["type"] in DRIVABLE_TYPES:
            ax.add_patch(PolygonPatch(page, closed=True, facecolor="#dcdcdc", edgecolor="#c4c4c4", lw=0.5, zorder=1))
        elif obj["type"] in LANE_TYPES:
            on_route = obj.get("token") in route
            ax.add_patch(PolygonPatch(page, closed=True, facecolor="#cfe3f7" if on_route else "none",
                                      edgecolor="#9aa7b4", lw=0.4, alpha=0.8, zorder=2))
    centerline = np.asarray(scenario.get("centerline", []), dtype=np.float64)
    if centerline.size:
        cl = _page(to_ego(centerline[:, :2], ego))
        ax.plot(cl[:, 0], cl[:, 1], ls=":", color="#5b7a99", lw=1.0, zorder=3, label="route centerline")

    frames = scenario["observation"]["frames"]
    for step in (10, 20, 30, 40, 0):
        if step >= len(frames):
            continue
        for obj in frames[step]:
            color = AGENT_COLORS.get(obj["type"], STATIC_COLOR)
            x, y, h = obj["pose"]
            length, width = obj["size"][0], obj["size"][1]
            corners = box_corners(x, y, h, length / 2, length / 2, width / 2)[0]
            page = _page(to_ego(corners, ego))
            if step == 0:
                ax.add_patch(PolygonPatch(page, closed=True, facecolor=color, edgecolor="black", lw=0.6,
                                          alpha=0.85, zorder=6))
            else:
                ax.add_patch(PolygonPatch(page, closed=True, facecolor="none", edgecolor=color, lw=0.5,
                                          alpha=0.25 + 0.1 * (4 - step // 10), zorder=5))

    ref = np.asarray(scenario["pdm_reference"]["poses"], dtype=np.float64)
    ref = ref[: 4 * STEPS_PER_S + 1]
    ref_page = _page(to_ego(ref[:, :2], ego))
    ax.plot(ref_page[:, 0], ref_page[:, 1], color="#2e9e3e", lw=2.0, zorder=7, label="PDM-Closed reference")

    view_points = [ref_page, _page(np.asarray(candidate, dtype=np.float64)[:, :2])]
    if simulated is not None:
        sim = np.asarray(simulated, dtype=np.float64)
        sim_page = _page(to_ego(sim[:, :2], ego))
        ax.plot(sim_page[:, 0], sim_page[:, 1], color="#c0392b", lw=1.0, alpha=0.7, zorder=8)
        steps = np.arange(5, len(sim), 5)
        corners = box_corners(sim[steps, 0], sim[steps, 1], sim[steps, 2], PACIFICA.front_length,
                              PACIFICA.rear_length, PACIFICA.half_width)
        for i, c in enumerate(corners):
            ax.add_patch(PolygonPatch(_page(to_ego(c, ego)), closed=True, facecolor="none", edgecolor="#c0392b",
                                      lw=0.8, alpha=0.35 + 0.6 * (i + 1) / len(corners), zorder=8,
                                      label="simulated ego footprint" if i == 0 else None))
        view_points.append(sim_page)
    cand = _page(np.asarray(candidate, dtype=np.float64)[:, :2])
    ax.plot(cand[:, 0], cand[:, 1], "o-", color="#e74c3c", ms=4, lw=1.2, zorder=9, label="agent poses")
    ego_box = _page(box_corners(0.0, 0.0, 0.0, PACIFICA.front_length, PACIFICA.rear_length, PACIFICA.half_width)[0])
    ax.add_patch(PolygonPatch(ego_box, closed=True, facecolor="white", edgecolor="black", lw=1.5, zorder=10))

    x0, x1, y0, y1 = _view_box(view_points + [ego_box])
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("lateral offset [m], right positive (= -ego y)")
    ax.set_ylabel("ego x [m] (forward)")
    head = f"{title}\n" if title else ""
    ax.set_title(head + score_title(scores, table), fontsize=9)
    ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    out = Path(path)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)
    return out
