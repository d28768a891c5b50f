"""Signals of the synthetic world: the "clearance" rule (no vehicle in a connector of its group while it is red,
egos that stop at a red light) scored with NAVSIM v2.2's traffic-light compliance, and the "fixed-time" rule
that reproduces the first worlds."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from PIL import Image

from pdms.se2 import rotate

from navsim_bridge.logs import load_log
from navsim_bridge.maps.api import load_map
from navsim_bridge.maps.builder import MapBuilder
from navsim_bridge.synth import FrameOptions, WorldConfig, write_world
from navsim_bridge.synth.frames import build_log_frames, camera_rig
from navsim_bridge.synth.layouts import build_intersection
from navsim_bridge.synth.scenario import _signal_zones, plan_log
from navsim_bridge.synth.traffic import DT, LightSchedule, actor_corners

from pickle_digest import digest

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT.parent / "shared" / "golden" / "navsim-world"
_spec = importlib.util.spec_from_file_location("red_light_census", ROOT / "scripts" / "red_light_census.py")
census = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(census)


def test_holds_keep_the_group_yellow_and_the_others_red_then_resume_the_cycle():
    plain = LightSchedule((0, 1, 3), offset=2.5)
    # group 0 turns red at t = 8 - 2.5 = 5.5 s; held until 7.5 s
    held = LightSchedule((0, 1, 3), offset=2.5, holds=((0, 5.5, 7.5),))
    times = np.arange(0.0, 30.0, 0.1)
    for t in times:
        if t < 5.5:
            assert all(held.state(g, t) == plain.state(g, t) for g in (0, 1, 3))
        elif t < 7.5:
            assert held.state(0, t) == "yellow" and held.state(1, t) == held.state(3, t) == "red"
        else:  # the cycle resumes where it stopped, 2 s later
            assert all(held.state(g, t) == plain.state(g, t - 2.0) for g in (0, 1, 3)), t
    assert held.phase_time(0, 9.0) == pytest.approx(plain.phase_time(0, 7.0))
    assert plain.state(2, 1.0) == "green"  # a group the signal does not control


@pytest.mark.skipif(not GOLDEN.is_dir(), reason="needs ../shared/golden/navsim-world")
def test_census_tlc_equals_official_v22_raw_tlc_on_the_golden_world():
    """The census builds TLC's inputs as NAVSIM v2.2's metric caching does; on the official golden world its human
    and constant-velocity TLC equal the official raw TLC (before the human filter) of every token."""
    rows = census.census(GOLDEN / "world", "navtest")
    official = {}
    for line in (GOLDEN / "v2.2" / "scores.jsonl").read_text().splitlines():
        d = json.loads(line)
        official[d["token"], d["candidate"]] = d["raw"]["tlc"]
    assert len(rows) == 88
    for token, (_, human, cv) in rows.items():
        assert (human, cv) == (official[token, "human"], official[token, "constant_velocity"]), token
    assert census.summary(rows)["human_tlc0"] == 10  # the README's "known defect" of the fixed-time world


@pytest.fixture(scope="module")
def junction_world(tmp_path_factory):
    """3 junction logs x 24 frames under the default (clearance) rule: a red stop in navtrain and one in navtest."""
    root = tmp_path_factory.mktemp("junction_world")
    write_world(root, WorldConfig(n_scenes=33, seed=2, frames_per_log=24, test_fraction=0.5, render=False,
                                  intersection_share=1.0))
    return root


def test_the_human_never_runs_a_red_light_and_drive_on_planners_do(junction_world):
    manifest = json.loads((junction_world / "world.json").read_text())
    assert manifest["config"]["signals"] == "clearance"
    red_stops = {e["log_name"] for e in manifest["logs"] if e["red_stop"]}
    for split in ("navtrain", "navtest"):
        rows = census.census(junction_world, split)
        assert all(human == 1.0 for _, human, _ in rows.values()), split
        drive_on_fails = {log for log, human, cv in rows.values() if cv == 0.0}
        assert drive_on_fails & red_stops, split  # stop-for-red scenes in both splits


def test_red_stop_egos_stop_at_the_line_with_their_connector_listed_red(junction_world):
    manifest = json.loads((junction_world / "world.json").read_text())
    for entry in (e for e in manifest["logs"] if e["red_stop"]):
        frames = load_log(junction_world / "navsim_logs" / entry["data_split"] / f"{entry['log_name']}.pkl")
        route_connector = int(frames[0]["roadblock_ids"][1])
        speed = np.array([f["ego_dynamic_state"][0] for f in frames])
        assert speed[0] > 5.0 and speed.min() < 0.1  # it arrives at speed and comes to a stop
        k = int(np.argmax(speed < 0.1))
        lanes = load_map(junction_world / "maps", frames[0]["map_location"]).roadblock_or_connector(
            str(route_connector)).interior_ids
        lights = dict(frames[k]["traffic_lights"])
        assert all(lights[int(lane)] for lane in lanes)  # every connector of its route is red while it waits


@pytest.fixture(scope="module")
def red_stop_plan():
    """A 14.5 s junction log (simulated, not written) whose ego stops at a red light."""
    rng = np.random.default_rng([7, 0])
    layout = build_intersection(MapBuilder(), (1000.0, 2000.0, 0.7), rng)
    plan = plan_log(layout, rng, "red-stop", 14.5)
    assert plan.red_stop
    return plan


def test_no_vehicle_is_in_a_connector_of_its_group_while_it_is_red(red_stop_plan):
    """The rule itself, on the 10 Hz simulation (the ego and background traffic)."""
    plan = red_stop_plan
    zones = _signal_zones(plan.layout)
    corners = actor_corners(plan.actors, plan.states)
    assert plan.lights.holds  # the rule was needed here (background traffic was in its connectors at red)
    for i, actor in enumerate(plan.actors):
        if not actor.lights:
            continue
        group = next(iter(actor.lights.values()))
        for k in np.flatnonzero(plan.states[i, :, 5] > 0):
            if plan.lights.is_red(group, k * DT):
                assert not zones[group].intersects(shapely.Polygon(corners[i, k])), (i, k)


def test_a_red_stop_shows_its_red_light_in_cam_f0(red_stop_plan, tmp_path):
    plan, layout = red_stop_plan, red_stop_plan.layout
    opts = FrameOptions(640, 360)
    frames = build_log_frames(plan, "red-stop", "us-ma-boston", 30, tmp_path, opts, 0, 0)
    group = next(iter(plan.actors[0].lights.values()))
    speed = np.array([f["ego_dynamic_state"][0] for f in frames])
    k = int(np.argmax(speed < 0.1))
    assert speed[k] < 0.1 and plan.lights.is_red(group, k * 0.5)
    xyz, yaw, _ = next(h for h in layout.signal_heads if h[2] == group)
    cam = camera_rig(opts)["CAM_F0"]
    pose = plan.states[0, 5 * k, :3]
    face = xyz[:2] + rotate(np.array([0.2, 0.0]), yaw)  # the lamps' side of the housing
    (u, top), (_, bottom) = cam.project(cam.world_to_camera(np.array([[*face, xyz[2] + 0.6], [*face, xyz[2] - 0.6]]),
                                                            pose)).round().astype(int)
    assert 4 <= u < opts.image_width - 4 and 0 <= top < bottom < opts.image_height // 2  # in view, above the horizon
    img = np.asarray(Image.open(tmp_path / frames[k]["cams"]["CAM_F0"]["data_path"]), dtype=np.int64)
    head = img[top - 2:bottom + 3, u - 4:u + 5].reshape(-1, 3)
    redness = head[:, 0] - head[:, 1:].max(axis=1)
    greenness = head[:, 1] - np.maximum(head[:, 0], head[:, 2])
    assert redness.max() > 60 and greenness.max() < 30  # its red lamp is lit, its green lamp is not


def test_fixed_time_reproduces_the_first_worlds_logs(tmp_path):
    """Digests of two junction logs written by the code before the clearance rule (same options, no `signals`)."""
    manifest = write_world(tmp_path, WorldConfig(n_scenes=4, seed=4, frames_per_log=16, render=False,
                                                 intersection_share=1.0, signals="fixed-time"))
    expected = {
        "synth-0004-00000-intersection": "eb0c19e7eb37fa73607c046864b780da819ec7ae7052b7455b93e30b7cbf4487",
        "synth-0004-00001-intersection": "6dd90a0e868215e365592ca592717b84a751001aa2993b50603018be0a836515",
    }
    got = {e["log_name"]: digest(load_log(tmp_path / "navsim_logs" / e["data_split"] / f"{e['log_name']}.pkl"))
           for e in manifest["logs"]}
    assert got == expected


def test_an_unknown_signal_rule_is_refused(tmp_path):
    with pytest.raises(ValueError, match="signals must be one of"):
        write_world(tmp_path, WorldConfig(n_scenes=4, signals="yellow"))
