"""Times the official NAVSIM v1.1 ``pdm_score()`` on the golden scenarios, on this machine, in this sitting.

    PYTHONPATH=src $NAVSIM11_VENV/bin/python benchmarks/bench_official_v11.py \
        [--golden DIR] [--scenes N] [--repeat 3] [--json out.json]

Runs only where the real NAVSIM v1.1 devkit and nuplan-devkit are importable (the scratch venv ``venv11``); the
project never needs them. For every golden scenario it builds, from the interchange JSON (already decoded), the
official objects that ``MetricCache`` holds and ``pdm_score()`` reads: the initial ``EgoState`` (built from the
rear axle, its ego-frame velocity and acceleration), the PDM-Closed reference as an ``InterpolatedTrajectory`` of
pose-only EgoStates at 0.1 s, a ``PDMObservation`` filled with one ``DetectionsTracks`` per 10 Hz frame (what v1.1
metric caching does), the ``PDMDrivableMap`` of the map polygons, the centerline ``PDMPath`` and the route lane
ids; then it calls the official ``pdm_score(metric_cache, candidate, future_sampling, simulator, scorer)`` with
the default ``PDMSimulator`` / ``PDMScorer`` (40 poses at 0.1 s), both built once, as ``run_pdm_score.py`` does.

Build and score are timed per scene with ``time.process_time`` (one core: BLAS threads 1); each figure is the
best of ``--repeat`` passes (the pass with the smallest build + score). The ``json.loads`` of each scenario line
is timed too but reported apart, not counted in build + score (``pdms-score`` end to end does count its decoding). A timing counts only where the official scores
equal ``scores.jsonl`` (nc, dac, ddc, ep, ttc, comfort, score within 1e-9); the match count is printed, and the
exit status is 1 when any scene differs.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import sys
import time
from pathlib import Path

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import numpy as np  # noqa: E402

try:
    from nuplan.common.actor_state.agent import Agent
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.oriented_box import OrientedBox
    from nuplan.common.actor_state.scene_object import SceneObjectMetadata
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.static_object import StaticObject
    from nuplan.common.actor_state.tracked_objects import TrackedObjects
    from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from nuplan.planning.simulation.observation.observation_type import DetectionsTracks
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    import shapely.wkt
    from shapely.geometry import Polygon

    from navsim.common.dataclasses import Trajectory
    from navsim.evaluate.pdm_score import pdm_score
    from navsim.planning.metric_caching.metric_cache import MetricCache
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation import PDMObservation
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import PDMDrivableMap
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer, PDMScorerConfig
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath
except ImportError as _error:  # not the scratch venv with the official code
    print(f"bench_official_v11: official NAVSIM v1.1 / nuplan-devkit not importable ({_error}); "
          "run it with the Python of a venv holding NAVSIM v1.1 and nuplan-devkit v1.2", file=sys.stderr)
    sys.exit(2)

DEFAULT_GOLDEN = Path(__file__).resolve().parents[2] / "shared" / "golden" / "pdms-v1.1"
FIELDS = ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score")
TOLERANCE = 1e-9
VEHICLE = get_pacifica_parameters()
AGENT_TYPES = {"vehicle", "pedestrian", "bicycle"}
PROPOSAL_SAMPLING = TrajectorySampling(num_poses=40, interval_length=0.1)  # 4 s at 10 Hz (default config)
CANDIDATE_SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)  # 8 poses, NAVSIM v1.1 agents


def _ego_state(pose, time_us: int, velocity=(0.0, 0.0), acceleration=(0.0, 0.0), steering_angle=0.0,
               steering_rate=0.0, angular_velocity=0.0, angular_acceleration=0.0) -> EgoState:
    return EgoState.build_from_rear_axle(
        rear_axle_pose=StateSE2(*pose),
        rear_axle_velocity_2d=StateVector2D(*velocity),
        rear_axle_acceleration_2d=StateVector2D(*acceleration),
        tire_steering_angle=steering_angle,
        time_point=TimePoint(time_us),
        vehicle_parameters=VEHICLE,
        is_in_auto_mode=True,
        angular_vel=angular_velocity,
        angular_accel=angular_acceleration,
        tire_steering_rate=steering_rate,
    )


def _tracked_object(obj: dict, time_us: int):
    box = OrientedBox(StateSE2(*obj["pose"]), obj["size"][0], obj["size"][1], obj["size"][2])
    kind = obj["type"]
    metadata = SceneObjectMetadata(timestamp_us=time_us, token=obj["token"], track_id=None,
                                   track_token=obj["token"])
    object_type = TrackedObjectType[kind.upper()]
    if kind in AGENT_TYPES:
        return Agent(tracked_object_type=object_type, oriented_box=box,
                     velocity=StateVector2D(*obj["velocity"]), metadata=metadata)
    return StaticObject(tracked_object_type=object_type, oriented_box=box, metadata=metadata)


def _map_geometry(entry: dict):
    if "wkt" in entry:
        return shapely.wkt.loads(entry["wkt"])
    return Polygon(entry["polygon"], entry.get("holes") or None)


def build_metric_cache(scenario: dict) -> tuple[MetricCache, Trajectory]:
    """The official MetricCache and candidate Trajectory of one decoded interchange scenario."""
    ego = scenario["ego"]
    t0 = int(ego["timestamp_us"])
    ego_state = _ego_state(ego["rear_axle"], t0, ego["velocity"], ego["acceleration"],
                           ego.get("tire_steering_angle", 0.0), ego.get("tire_steering_rate", 0.0),
                           ego.get("angular_velocity", 0.0), ego.get("angular_acceleration", 0.0))

    reference = scenario["pdm_reference"]
    step_us = int(round(reference["interval_s"] * 1e6))
    trajectory = InterpolatedTrajectory(
        [_ego_state(pose, t0 + k * step_us) for k, pose in enumerate(reference["poses"])])

    frames = scenario["observation"]["frames"]
    observation = PDMObservation(TrajectorySampling(num_poses=50, interval_length=0.1), PROPOSAL_SAMPLING, 100,
                                 observation_sample_res=1)
    observation.update_detections_tracks([
        DetectionsTracks(TrackedObjects([_tracked_object(obj, t0 + k * 100_000) for obj in frame]))
        for k, frame in enumerate(frames)])

    entries = scenario["map"]
    drivable_map = PDMDrivableMap([e["token"] for e in entries], [SemanticMapLayer[e["type"]] for e in entries],
                                  np.array([_map_geometry(e) for e in entries], dtype=np.object_))

    metric_cache = MetricCache(
        file_path=Path(f"{scenario['token']}.pkl"), trajectory=trajectory, ego_state=ego_state,
        observation=observation, centerline=PDMPath([StateSE2(*p) for p in scenario["centerline"]]),
        route_lane_ids=list(scenario["route_lane_ids"]), drivable_area_map=drivable_map)
    candidate = scenario["candidate"]
    if candidate["interval_s"] != 0.5 or len(candidate["poses"]) != 8:
        raise ValueError(f"{scenario['token']}: candidate is not 8 poses at 0.5 s")
    return metric_cache, Trajectory(np.array(candidate["poses"], dtype=np.float64), CANDIDATE_SAMPLING)


def _results(result) -> dict:
    return {"nc": result.no_at_fault_collisions, "dac": result.drivable_area_compliance,
            "ddc": result.driving_direction_compliance, "ep": result.ego_progress,
            "ttc": result.time_to_collision_within_bound, "comfort": result.comfort, "score": result.score}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--golden", type=Path, default=DEFAULT_GOLDEN)
    parser.add_argument("--scenes", type=int, default=None, help="only the first N scenes")
    parser.add_argument("--repeat", type=int, default=3, help="passes; each figure is the best pass")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)

    try:
        with gzip.open(args.golden / "scenarios.jsonl.gz", "rt") as handle:
            lines = [line for line in handle if line.strip()]
        with open(args.golden / "scores.jsonl") as handle:
            official = {row["token"]: row for row in map(json.loads, handle) if row.get("token")}
    except (OSError, ValueError) as error:
        print(f"bench_official_v11: cannot read the golden set in {args.golden}: {error}", file=sys.stderr)
        return 2
    if args.scenes is not None:
        lines = lines[: args.scenes]
    tokens = [json.loads(line)["token"] for line in lines]

    simulator = PDMSimulator(PROPOSAL_SAMPLING)
    scorer = PDMScorer(PROPOSAL_SAMPLING, PDMScorerConfig())

    passes = []  # per pass: (decode_s, build_s, score_s) per scene
    mismatched: dict[str, float] = {}
    for _ in range(max(1, args.repeat)):
        times = []
        for line in lines:
            start = time.process_time()
            scenario = json.loads(line)
            decoded = time.process_time()
            metric_cache, candidate = build_metric_cache(scenario)
            built = time.process_time()
            result = pdm_score(metric_cache, candidate, PROPOSAL_SAMPLING, simulator, scorer)
            scored = time.process_time()
            times.append((decoded - start, built - decoded, scored - built))
            token = scenario["token"]
            ours = _results(result)
            diff = max(abs(float(ours[f]) - float(official[token][f])) for f in FIELDS)
            if not diff <= TOLERANCE:
                mismatched[token] = diff
        passes.append(np.array(times))

    best = min(passes, key=lambda t: t[:, 1:].sum())  # by build + score
    n = len(lines)
    matched = n - len(mismatched)
    decode_ms, build_ms, score_ms = (1e3 * best[:, i].mean() for i in range(3))
    golden_build = 1e3 * np.mean([official[t]["build_time_s"] for t in tokens])
    golden_score = 1e3 * np.mean([official[t]["time_s"] for t in tokens])
    print(f"official NAVSIM v1.1 pdm_score, {n} golden scenes, best of {len(passes)} passes, CPU time, one core")
    print(f"  scores equal to scores.jsonl (<= {TOLERANCE:g}): {matched}/{n}")
    for token, diff in sorted(mismatched.items()):
        print(f"  MISMATCH {token}: max |diff| {diff:.3g}")
    print(f"  (json.loads of the line, not counted below: {decode_ms:.3f} ms/scene)")
    print(f"  build  {build_ms:8.3f} ms/scene   (scores.jsonl build_time_s: {golden_build:.3f} ms)")
    print(f"  score  {score_ms:8.3f} ms/scene   (scores.jsonl time_s:       {golden_score:.3f} ms)")
    print(f"  build + score {build_ms + score_ms:8.3f} ms/scene   (scores.jsonl: "
          f"{golden_build + golden_score:.3f} ms)")
    if args.json is not None:
        args.json.write_text(json.dumps({
            "scenes": n, "passes": len(passes), "matched": matched, "mismatched": mismatched,
            "decode_ms_per_scene": decode_ms, "build_ms_per_scene": build_ms, "score_ms_per_scene": score_ms,
            "total_ms_per_scene": build_ms + score_ms,
            "golden_build_ms_per_scene": golden_build, "golden_score_ms_per_scene": golden_score}, indent=2) + "\n")
    return 0 if not mismatched else 1


if __name__ == "__main__":
    sys.exit(main())
