"""Pieces of the synthetic world: camera calibration, signals, driving command, driver behaviour, helpers."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from navsim_bridge.geometry_utils import yaw_to_quaternion
from navsim_bridge.logs import quaternion_yaw
from navsim_bridge.maps import MapBuilder
from navsim_bridge.synth.frames import FrameOptions, camera_rig, driving_command
from navsim_bridge.synth.layouts import build_intersection
from navsim_bridge.synth.paths import RoutePath
from navsim_bridge.synth.render import BoxItem, SceneRenderer
from navsim_bridge.synth.traffic import (
    EGO_REAR_TO_FRONT, EGO_SIZE, Actor, DriverParams, LightSchedule, boxes_overlap, simulate, stop_positions,
)
from pdms.se2 import local_to_global


def test_yaw_to_quaternion_reads_back_as_navsim_reads_it():
    yaw = np.array([-3.0, -0.4, 0.0, 1.2, 3.1])
    q = yaw_to_quaternion(yaw)
    np.testing.assert_allclose([quaternion_yaw(x) for x in q], yaw, atol=1e-12)


def test_box_overlap_matches_shapely():
    rng = np.random.default_rng(0)
    def corners(x, y, h, l, w):
        c, s = np.cos(h), np.sin(h)
        loc = np.array([[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2]])
        return np.column_stack([x + c * loc[:, 0] - s * loc[:, 1], y + s * loc[:, 0] + c * loc[:, 1]])
    a = np.array([corners(*rng.uniform([-5, -5, -3, 1, 1], [5, 5, 3, 6, 3])) for _ in range(300)])
    b = np.array([corners(*rng.uniform([-5, -5, -3, 1, 1], [5, 5, 3, 6, 3])) for _ in range(300)])
    expected = shapely.intersects(shapely.polygons(a), shapely.polygons(b))
    assert (boxes_overlap(a, b) == expected).all() and 0 < expected.sum() < 300


def test_camera_calibration_matches_the_rendered_pixels():
    opts = FrameOptions(image_width=320, image_height=180)
    cam = camera_rig(opts)["CAM_F0"]
    renderer = SceneRenderer([(shapely.box(-1000, -1000, 1000, 1000), (90, 90, 90), 1)])
    ego = np.array([664000.0, 3997000.0, 0.4])
    # a red box 20 m ahead of the camera and 3 m to the left, 1.55 m high (centre at the camera height)
    p = local_to_global(np.array([[cam.t_cam_in_ego[0] + 20.0, 3.0, 0.0]]), ego)[0]
    img = renderer.render(cam, ego, [BoxItem(p[0], p[1], 0.0, 3.1, ego[2], 0.2, 1.0, (255, 0, 0))])
    red = (img[..., 0] > 120) & (img[..., 1] < 30) & (img[..., 2] < 30)  # any shade of the red faces
    v, u = np.nonzero(red)
    f, cx, cy = cam.K[0, 0], cam.K[0, 2], cam.K[1, 2]
    assert abs(u.mean() - (cx - f * 3.0 / 20.0)) < 1.5
    assert abs(v.mean() - cy) < 1.5
    assert abs((u.max() - u.min() + 1) - f * 1.0 / 20.0) < 2.5  # 1 m wide at 20 m


def test_light_schedule_phases_are_exclusive():
    lights = LightSchedule((0, 1, 3), offset=4.2)
    times = np.arange(0.0, 60.0, 0.1)
    states = np.array([[lights.state(g, t) for g in (0, 1, 3)] for t in times])
    assert ((states != "red").sum(axis=1) <= 1).all()
    for k in range(3):
        assert {"green", "yellow", "red"} == set(states[:, k])
    assert lights.is_red(0, 0.0) == (lights.state(0, 0.0) == "red")
    assert lights.state(7, 1.0) == "green"  # an unsignalled group


def test_driving_command_follows_the_route_20m_ahead():
    straight = RoutePath.from_polyline(np.column_stack([np.linspace(0, 100, 101), np.zeros(101)]))
    assert driving_command(straight, 10.0).tolist() == [0, 1, 0, 0]
    t = np.linspace(0, np.pi / 2, 100)
    left = RoutePath.from_polyline(np.column_stack([15 * np.sin(t), 15 * (1 - np.cos(t))]))
    right = RoutePath.from_polyline(np.column_stack([15 * np.sin(t), -15 * (1 - np.cos(t))]))
    assert driving_command(left, 0.0).tolist() == [1, 0, 0, 0]
    assert driving_command(right, 0.0).tolist() == [0, 0, 1, 0]


@pytest.fixture(scope="module")
def junction():
    return build_intersection(MapBuilder(), (587000.0, 4475000.0, 0.3), np.random.default_rng(5))


def _ego_route(junction, turn: str):
    app = junction.approaches[0]
    for lane in app.in_lanes:
        for cid, out, t in junction.successors[lane]:
            if t == turn:
                return junction.lane_path([lane, cid, out])
    raise AssertionError(turn)


def test_ego_stops_at_a_red_light_and_goes_at_green(junction):
    path = _ego_route(junction, "straight")
    stops = stop_positions(path, junction.light_group)
    stop_s, group = min(stops.items())
    groups = tuple(sorted({a.arm for a in junction.approaches}))
    lights = LightSchedule(groups, offset=0.0)
    period = lights.green + lights.yellow + lights.all_red
    # choose the offset so the ego's group turns green at t = 12 s
    lights = LightSchedule(groups, offset=(groups.index(group) * period - 12.0) % (period * len(groups)))
    ego = Actor(kind="vehicle", size=EGO_SIZE, track="ego", path=path, s0=stop_s - 60.0, v0=10.0, cruise=11.0,
                lights=stops, params=DriverParams(), is_ego=True)
    states = simulate([ego], 20.0, lights)[0]
    s = np.array([path.project(p[None, :2], 0, path.length)[0][0] for p in states[:, :2]])
    red = np.array([lights.state(group, k * 0.1) != "green" for k in range(len(states))])
    front = s + EGO_REAR_TO_FRONT
    assert front[red & (np.arange(len(s)) < 110)].max() <= stop_s + 0.5, "crossed the stop line on red"
    speed = np.hypot(states[:, 3], states[:, 4])
    assert speed[100:115].min() < 0.1 and front[-1] > stop_s + 5.0, "waited, then drove on at green"
    assert np.abs(np.diff(states[:, 6]) / 0.1).max() < 8.5  # jerk-limited


def test_ego_keeps_its_distance_to_a_lead_that_stops(junction):
    path = _ego_route(junction, "left")
    ego = Actor(kind="vehicle", size=EGO_SIZE, track="ego", path=path, s0=10.0, v0=10.0, cruise=11.0,
                params=DriverParams(), is_ego=True)
    lead = Actor(kind="vehicle", size=(4.6, 1.9, 1.6), track="lead", path=path, s0=35.0, v0=10.0, cruise=11.0,
                 events=[(2.0, 30.0, 0.0)], params=DriverParams(a_max=1.8, b_comf=2.5, b_max=6.0))
    states = simulate([ego, lead], 15.0)
    s_ego = np.array([path.project(p[None, :2], 0, path.length)[0][0] for p in states[0, :, :2]])
    s_lead = np.array([path.project(p[None, :2], 0, path.length)[0][0] for p in states[1, :, :2]])
    gap = s_lead - 2.3 - (s_ego + EGO_REAR_TO_FRONT)
    assert gap.min() > 1.5 and np.hypot(*states[0, -1, 3:5]) < 0.2
