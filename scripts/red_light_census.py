"""Traffic-light compliance (NAVSIM v2.2 TLC) of the logged human and of constant velocity, per scene of a world.

Until the bridge writes v2 caches, this builds TLC's inputs the way NAVSIM v2.2's metric caching does:

* the red lights of step k = 0 ... 40 (10 Hz, t = 0 ... 4 s) are those of key frame ``k // 5`` after the
  current frame (``_interpolate_traffic_light_status``), and only lane connectors of the current frame's
  route roadblocks count (``_load_route_dicts`` + ``PDMObservation._get_traffic_light_geometries``), each
  with its map polygon;
* a candidate is its 8 poses (2 Hz, t = 0.5 ... 4 s) after the current pose, interpolated to 10 Hz and
  tracked by the LQR + kinematic bicycle rollout from the logged ego state (``pdms.api.simulate``); TLC is
  ``pdms.metrics.traffic_light.traffic_light_compliance`` of its footprints;
* the human is the logged future; constant velocity drives straight on at the current speed.

    python scripts/red_light_census.py DATA_ROOT [--split navtest] [--split navtrain]

prints, per split, the scenes where the human has TLC 0 and those where constant velocity has TLC 0 while
the human has TLC 1 (a planner that drives on runs a red light the logged human stopped for).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from pdms.api import simulate
from pdms.geometry import ego_coords
from pdms.metrics.traffic_light import traffic_light_compliance
from pdms.se2 import local_to_global

from navsim_bridge.logs import load_log, quaternion_yaw
from navsim_bridge.maps.api import load_map
from navsim_bridge.scenes import parse_split_file

HISTORY = 3          # current frame index in a 14-frame window
FUTURE = 8           # 2 Hz poses scored (4 s)
STEPS = 5 * FUTURE + 1


def _route_connectors(map_api, roadblock_ids) -> dict[str, object]:
    """Lane-connector id -> polygon, for the connectors inside the route's roadblock connectors."""
    out = {}
    for rid in dict.fromkeys(str(r) for r in roadblock_ids):
        block = map_api.roadblock_or_connector(rid)
        for lane_id in block.interior_ids:
            lane = map_api.lane_or_connector(lane_id)
            out[lane.id] = lane.polygon
    return out


def _pose(frame) -> np.ndarray:
    t = np.asarray(frame["ego2global_translation"], dtype=np.float64)
    return np.array([t[0], t[1], float(quaternion_yaw(frame["ego2global_rotation"]))])


def _to_10hz(poses: np.ndarray) -> np.ndarray:
    """(9, 3) poses at 2 Hz (t = 0 ... 4 s) -> (41, 3) at 10 Hz, linear in x, y and the unwrapped heading."""
    t2, t10 = np.arange(len(poses)) * 0.5, np.arange(STEPS) * 0.1
    heading = np.unwrap(poses[:, 2])
    return np.stack([np.interp(t10, t2, poses[:, 0]), np.interp(t10, t2, poses[:, 1]), np.interp(t10, t2, heading)],
                    axis=-1)


def scene_tlc(frames, index: int, map_api) -> tuple[float, float]:
    """(human TLC, constant-velocity TLC) of the scene whose current frame is ``frames[index]``."""
    current = frames[index]
    connectors = _route_connectors(map_api, current["roadblock_ids"])
    red = []
    for k in range(STEPS):
        lights = frames[index + k // 5]["traffic_lights"]
        red.append([(f"red_light_{c}", connectors[str(c)]) for c, is_red in lights
                    if bool(is_red) and str(c) in connectors])
    pose0 = _pose(current)
    dyn = np.asarray(current["ego_dynamic_state"], dtype=np.float64)
    state0 = np.zeros(11)
    state0[0:3], state0[3:5], state0[5:7] = pose0, dyn[:2], dyn[2:4]
    human = np.stack([_pose(f) for f in frames[index:index + FUTURE + 1]])
    speed = float(np.hypot(dyn[0], dyn[1]))
    cv = local_to_global(np.column_stack([0.5 * np.arange(FUTURE + 1) * speed, np.zeros(FUTURE + 1),
                                          np.zeros(FUTURE + 1)]), pose0)
    plans = np.stack([_to_10hz(human), _to_10hz(cv)])
    states = simulate(np.stack([state0, state0]), plans)
    tlc = traffic_light_compliance(ego_coords(states), red)
    return float(tlc[0]), float(tlc[1])


def census(data_root: Path, split: str) -> dict:
    """Per scene of ``split``: {token: (log name, human TLC, constant-velocity TLC)}."""
    data_root = Path(data_root)
    spec = parse_split_file(data_root / "splits" / f"{split}.yaml")
    tokens = set(spec.scene_filter.tokens or ())
    folder = data_root / "navsim_logs" / spec.data_split
    out = {}
    for log_name in spec.scene_filter.log_names:
        frames = load_log(folder / f"{log_name}.pkl")
        if not any(f["traffic_lights"] for f in frames):
            for i in range(HISTORY, len(frames) - 10):
                if frames[i]["token"] in tokens:
                    out[frames[i]["token"]] = (log_name, 1.0, 1.0)
            continue
        map_api = load_map(data_root / "maps", frames[0]["map_location"])
        for i in range(HISTORY, len(frames) - 10):
            if frames[i]["token"] in tokens:
                out[frames[i]["token"]] = (log_name, *scene_tlc(frames, i, map_api))
    return out


def summary(rows: dict) -> dict:
    human0 = [t for t, (_, h, _) in rows.items() if h == 0.0]
    stop = [t for t, (_, h, c) in rows.items() if h == 1.0 and c == 0.0]
    return {"scenes": len(rows), "human_tlc0": len(human0), "cv_tlc0_human_stops": len(stop),
            "logs_human_tlc0": len({rows[t][0] for t in human0}), "logs_cv_tlc0": len({rows[t][0] for t in stop})}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data_root")
    p.add_argument("--split", action="append", default=None, help="split name (repeatable; default navtest)")
    args = p.parse_args(argv)
    for split in args.split or ["navtest"]:
        s = summary(census(Path(args.data_root), split))
        print(f"{split}: {s['scenes']} scenes; human TLC 0: {s['human_tlc0']} scenes ({s['logs_human_tlc0']} logs); "
              f"constant velocity TLC 0 while the human stops: {s['cv_tlc0_human_stops']} scenes "
              f"({s['logs_cv_tlc0']} logs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
