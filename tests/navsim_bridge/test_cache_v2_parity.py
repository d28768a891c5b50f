"""The bridge's NAVSIM v2.2 scoring caches equal the official v2.2 metric caches of navsim-world.

``navsim-bridge cache --metric epdms`` (``CacheConfig(metric="epdms")``) builds format-2 scenarios from the
world's OpenScene-layout logs and nuPlan maps; ``pdms`` reads them and the official ``run_metric_caching.py``
folder (``pdms.navsim_cache``) into ``Scene`` objects, which must agree field by field, and EPDMS of the log
replay and constant velocity on the bridge's scenes must equal the official per-token scores (<= 1e-6).

The suite runs two of the eight logs (22 of the 88 tokens): ``00016-intersection``, whose route connector is
red at every step (red-light tokens and polygons, TLC), and ``00000-corridor``, whose PDM-Closed reference
differs between the v1.1 and v2.2 selections. ``NAVSIM_WORLD_ALL_LOGS=1`` runs all 88 tokens.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely

import pdms
from navsim_bridge.cache import store
from navsim_bridge.cache.build import CacheConfig, build_scene_cache
from navsim_bridge.cache.mapview import load_road_map
from navsim_bridge.cache.runner import build_split_cache
from navsim_bridge.cli import main
from navsim_bridge.logs import load_log
from navsim_bridge.scenes import load_split, split_windows
from pdms.csv_io import read_trajectories
from pdms.epdms import METRICS, score_epdms_batch
from pdms.navsim_cache import cache_files, load_scene

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pdms"))
from navsim_world import CANDIDATES, GOLDEN, needs_golden, official_scores  # noqa: E402

pytestmark = needs_golden
LOGS = None if os.environ.get("NAVSIM_WORLD_ALL_LOGS") else ("synth-0078-00000-corridor",
                                                             "synth-0078-00016-intersection")
TOL_SCORE = 1e-6
# [m] / [rad] / ...: largest differences allowed, field by field. Exact where NAVSIM's arithmetic is reproduced
# bit for bit; the rest differs by platform rounding (numpy's arctan2 and LAPACK's 3x3 inverse at UTM magnitudes).
TOLERANCES = {
    "start_time_s": 0.0, "red_light_polygon": 0.0, "observation_polygon": 0.0, "observation_pose_xy": 0.0,
    "observation_size": 0.0, "map_polygon": 0.0, "ego_velocity": 0.0, "ego_acceleration": 0.0,
    "observation_heading": 1e-14, "observation_velocity": 1e-13, "ego_rear_axle": 1e-14,
    "past_human_states": 1e-14, "centerline": 1e-12, "human_trajectory": 1e-8, "pdm_reference": 1e-8,
}


def _world_split():
    return load_split(GOLDEN / "world" / "splits" / "navtest.yaml")


@pytest.fixture(scope="module")
def official():
    """token -> the official v2.2 scene of the chosen logs, in metadata order."""
    return {token: load_scene(file, token, log) for token, log, file in cache_files(GOLDEN / "v2.2" / "metric_cache")
            if LOGS is None or log in LOGS}


@pytest.fixture(scope="module")
def bridge(official, tmp_path_factory):
    """token -> the bridge's v2 scene, built into a cache folder and read back as pdms reads it."""
    out = tmp_path_factory.mktemp("v2cache")
    world = GOLDEN / "world"
    summary = build_split_cache(_world_split(), world / "navsim_logs" / "test", world / "maps", out,
                                tokens=list(official), config=CacheConfig(metric="epdms"), progress=False)
    assert summary.built == len(official) and not summary.failures
    return {s.scene.token: s.scene for s in pdms.load_scenarios(out)}


def _polygon_diff(a, b) -> float:
    ca, cb = shapely.get_coordinates(a), shapely.get_coordinates(b)
    return float(np.abs(ca - cb).max()) if ca.shape == cb.shape else math.inf


def _angle_diff(a, b) -> float:
    return float(np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))).max(initial=0.0))


def test_every_v2_field_equals_the_official_cache(bridge, official):
    assert set(bridge) == set(official)
    worst = dict.fromkeys(TOLERANCES, 0.0)
    wrong = []

    def at_most(name, value):
        worst[name] = max(worst[name], float(value))

    for token, ref in official.items():
        got = bridge[token]
        v, o = got.v2, ref.v2
        assert v is not None and o is not None
        for name in ("log_name", "frame_type", "traffic_agents"):
            if getattr(v, name) != getattr(o, name):
                wrong.append((token, name, getattr(v, name), getattr(o, name)))
        at_most("start_time_s", abs(v.start_time_s - o.start_time_s))
        for step, (mine, theirs) in enumerate(zip(v.red_lights, o.red_lights, strict=True)):
            if [t for t, _ in mine] != [t for t, _ in theirs]:
                wrong.append((token, f"red_lights[{step}]", [t for t, _ in mine], [t for t, _ in theirs]))
                continue
            for (_, a), (_, b) in zip(mine, theirs):
                at_most("red_light_polygon", _polygon_diff(a, b))
        at_most("human_trajectory", np.abs(v.human_trajectory[:, :2] - o.human_trajectory[:, :2]).max())
        at_most("human_trajectory", _angle_diff(v.human_trajectory[:, 2], o.human_trajectory[:, 2]))
        if not np.array_equal(v.past_human.time_us, o.past_human.time_us):
            wrong.append((token, "past_human.time_us", v.past_human.time_us, o.past_human.time_us))
        at_most("past_human_states", np.abs(v.past_human.states - o.past_human.states).max())

        a, b = got.observation, ref.observation
        if (a.num_frames, a.tokens, a.types) != (b.num_frames, b.tokens, b.types) or \
                not np.array_equal(a.frame, b.frame):
            wrong.append((token, "observation rows (frames, tokens, types)"))
            continue
        at_most("observation_pose_xy", np.abs(a.poses[:, :2] - b.poses[:, :2]).max(initial=0.0))
        at_most("observation_heading", _angle_diff(a.poses[:, 2], b.poses[:, 2]))
        at_most("observation_size", np.abs(a.sizes - b.sizes).max(initial=0.0))
        at_most("observation_velocity", np.abs(a.velocities - b.velocities).max(initial=0.0))
        for pa, pb in zip(a.table.polygons, b.table.polygons):
            at_most("observation_polygon", _polygon_diff(pa, pb))

        if got.ego.timestamp_us != ref.ego.timestamp_us:
            wrong.append((token, "ego.timestamp_us"))
        at_most("ego_rear_axle", np.abs(got.ego.rear_axle - ref.ego.rear_axle).max())
        at_most("ego_velocity", np.abs(got.ego.velocity - ref.ego.velocity).max())
        at_most("ego_acceleration", np.abs(got.ego.acceleration - ref.ego.acceleration).max())
        at_most("pdm_reference", np.abs(got.reference_poses - ref.reference_poses).max())
        at_most("centerline", np.abs(got.centerline - ref.centerline).max()
                if got.centerline.shape == ref.centerline.shape else math.inf)
        if got.route_lane_ids != ref.route_lane_ids:
            wrong.append((token, "route_lane_ids"))
        if [m.token for m in got.map_objects] != [m.token for m in ref.map_objects]:
            wrong.append((token, "map tokens"))
        else:
            for ma, mb in zip(got.map_objects, ref.map_objects):
                at_most("map_polygon", _polygon_diff(ma.polygon, mb.polygon))
    assert not wrong, wrong[:5]
    assert {k: v for k, v in worst.items() if not v <= TOLERANCES[k]} == {}, worst
    assert sum(len(f) for s in bridge.values() for f in s.v2.red_lights) > 0  # the subset has red lights


@pytest.mark.parametrize("candidate", CANDIDATES)
def test_epdms_on_the_bridge_caches_equals_official(bridge, official, candidate):
    trajectories = read_trajectories(GOLDEN / "trajectories" / f"{candidate}.csv").trajectories
    expected = official_scores("v2.2")
    tokens = list(official)  # metadata order: each token after its 0.5 s predecessor (EC pairs)
    results = score_epdms_batch([(bridge[t], trajectories[t]) for t in tokens])
    wrong = []
    for token, r in zip(tokens, results):
        ref = expected[(token, candidate)]
        got = {m: getattr(r, m)[0] for m in (*METRICS, "ec")} | {"epdms": r.score[0]}
        got |= {"raw_" + m: r.raw[m][0] for m in METRICS}
        want = {m: ref[m] for m in (*METRICS, "ec", "epdms")} | {"raw_" + m: ref["raw"][m] for m in METRICS}
        for name, value in got.items():
            if want[name] is None:
                ok = value is None or math.isnan(value)
            else:
                ok = abs(float(value) - float(want[name])) <= TOL_SCORE
            if not ok:
                wrong.append((token, name, value, want[name]))
    assert not wrong, wrong[:5]


def test_a_v1_cache_folder_is_never_taken_for_v2(official, tmp_path, capsys):
    world = GOLDEN / "world"
    token = next(iter(official))
    out = tmp_path / "cache"
    args = (_world_split(), world / "navsim_logs" / "test", world / "maps", out)
    build_split_cache(*args, tokens=[token], progress=False)  # v1.1 (metric pdms)
    assert store.folder_metric(out) == "pdms"
    with pytest.raises(store.CacheStoreError, match="holds pdms caches .* not epdms caches"):
        build_split_cache(*args, tokens=[token], config=CacheConfig(metric="epdms"), progress=False)
    (out / store.FORMAT_FILE).unlink()  # a folder from before the marker: judged by its scenarios
    with pytest.raises(store.CacheStoreError, match="holds pdms caches"):
        build_split_cache(*args, tokens=[token], config=CacheConfig(metric="epdms"), progress=False)
    code = main(["cache", "--split", str(world / "splits" / "navtest.yaml"), "--data-root", str(world),
                 "--out", str(out), "--metric", "epdms", "--tokens", token, "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "holds pdms caches (format version 1)" in err
    assert main(["cache", "--split", str(world / "splits" / "navtest.yaml"), "--data-root", str(world),
                 "--out", str(tmp_path / "v2"), "--metric", "epdms", "--tokens", token, "--no-progress"]) == 0
    assert store.folder_metric(tmp_path / "v2") == "epdms"
    scene = pdms.load_scenarios(tmp_path / "v2")[0].scene
    assert scene.v2 is not None and scene.observation.num_frames == 41


def test_v2_red_lights_follow_the_logged_route_not_the_corrected_one():
    """NAVSIM v2.2 takes the cache's red lights from the frame's ``roadblock_ids`` as logged (the processor's own
    ``_load_route_dicts``), PDM-Closed from its corrected route; navsim-world's routes need no correction, so the
    route is broken here: without block 1189 the correction puts it back, the cache's red lights stay empty."""
    world = GOLDEN / "world"
    only = dataclasses.replace(_world_split().scene_filter, max_scenes=None, log_names=None,
                               tokens=("1ce23c1e7e243403",))
    window = next(split_windows(load_log(world / "navsim_logs" / "test" / "synth-0078-00016-intersection.pkl"), only))
    road = load_road_map(world / "maps", window.map_name)
    config = CacheConfig(metric="epdms")
    logged = build_scene_cache(window, road, config)
    assert {light["token"] for step in logged["v2"]["red_lights"] for light in step} == {"red_light_1192"}
    broken = copy.copy(window)
    broken.frames = list(window.frames)
    broken.frames[window.current_index] = dict(window.current_frame, roadblock_ids=["1099", "1154"])
    cache = build_scene_cache(broken, road, config)
    assert cache["meta"]["route_roadblock_ids"] == ["1099", "1189", "1154"]  # corrected: 1189 is back
    assert all(step == [] for step in cache["v2"]["red_lights"])
