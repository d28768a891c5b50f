"""`scene_facts` on hand-built scenes of the junction road map (conftest): every fact checked against numbers
worked out by hand from the map and the frames."""
from __future__ import annotations

import numpy as np
import pytest

from navsim_bridge.facts import EGO_REAR_TO_FRONT, ROUTE_AHEAD, scene_facts
from navsim_bridge.scenes import SceneWindow



def _window(make_frame, speeds, objects=(), lights=(), route=("100", "120", "300"), x0=70.0, y=0.0):
    """4 history + 10 future frames along lane 1 (y = 0, +x); frame 3 at x0; `speeds` [m/s] per frame."""
    xs = [x0]
    for v in speeds[3:-1]:
        xs.append(xs[-1] + 0.5 * v)
    back = [x0 - 0.5 * speeds[0] * k for k in (3, 2, 1)]
    xs = back + xs
    frames = [make_frame(f"t{i:02d}", i, (xs[i], y, 0.0), (speeds[i], 0.0, 0.0, 0.0),
                         objects if i == 3 else (), roadblock_ids=route, traffic_lights=lights)
              for i in range(14)]
    return SceneWindow(frames, 4, 10)


def test_junction_scene_with_lead_light_and_road_users(junction_map, frame_factory):
    # ego at x = 70 in lane 1 (the right one of block 100's two lanes), 8 m/s, stopping over the next 4 s
    speeds = [8.0] * 4 + [6.5, 5.0, 3.5, 2.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0]
    objects = [
        ("lead", "vehicle", 20.0, 0.0, 0.0, 4.5, 2.0, 2.0, 0.0),  # in lane, 2 m/s: closing
        ("beside", "vehicle", 8.0, 3.5, 0.0, 4.5, 2.0, 8.0, 0.0),  # lane 2: not in path
        ("parked", "vehicle", 25.0, 0.2, 0.0, 4.5, 2.0, 0.0, 0.0),  # in path, stopped
        ("walker", "pedestrian", 15.0, 5.0, 0.0, 0.6, 0.6, 0.0, 1.0),  # bearing 0.32 rad: in view
        ("walker2", "pedestrian", 10.0, -20.0, 0.0, 0.6, 0.6, 0.0, 1.0),  # bearing -1.1 rad: out of view
        ("bike", "bicycle", 30.0, -2.5, 0.0, 1.8, 0.6, 4.0, 0.0),
    ]
    facts = scene_facts(_window(frame_factory, speeds, objects, lights=[(12, True), (11, False)]), junction_map)
    assert facts.speed == pytest.approx(8.0)
    assert facts.lead_gap == pytest.approx(20.0 - EGO_REAR_TO_FRONT - 2.25, abs=1e-6)
    assert facts.lead_closing and facts.lead_closing_speed == pytest.approx(8.0 - 2.0)
    # the route runs straight along lane 1 (y = 0) until the connector at x = 100: 5, 10 and 20 m ahead lie on it
    ahead = np.array(facts.route_ahead)
    assert ahead.shape == (len(ROUTE_AHEAD), 3)
    np.testing.assert_allclose(ahead[:3], [[5.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]], atol=1e-6)
    # 40 m of arc: 30 m straight, then 10 m of the left quarter circle of radius 20 m (0.5 rad turned)
    assert ahead[4, 2] == pytest.approx(0.5, abs=0.06)
    assert ahead[4, 0] == pytest.approx(30.0 + 20.0 * np.sin(0.5), abs=0.3)
    assert ahead[4, 1] == pytest.approx(20.0 * (1 - np.cos(0.5)), abs=0.3)
    assert facts.stopped_gap == pytest.approx(25.0 - EGO_REAR_TO_FRONT - 2.25, abs=1e-6)
    assert facts.stopped_kind == "vehicle"
    assert (facts.pedestrians, facts.cyclists) == (1, 1)
    assert (facts.num_lanes, facts.ego_lane) == (2, 2)
    # the route turns left on connector 12 (a quarter circle of radius 20 m starting at x = 100)
    assert facts.junction_gap == pytest.approx(30.0, abs=0.05)
    assert facts.junction_turn == pytest.approx(np.pi / 2, abs=0.1)  # baseline headings are per segment
    assert facts.signalised and facts.light_red
    assert facts.road_near == pytest.approx(0.0, abs=1e-6)  # x 70 .. 90: straight
    assert facts.road_far == pytest.approx(1.0, abs=0.05)  # s 90 .. 120: 10 m straight, then 20 m of the r = 20 m arc
    assert facts.longitudinal == "stop"
    assert facts.lateral == "follow lane"  # stops before the junction


def test_green_light_turning_and_empty_road(junction_map, frame_factory):
    # ego at x = 95 keeps 8 m/s through the left turn; no objects; the connector's light is not red
    speeds = [8.0] * 14
    window = _window(frame_factory, speeds, lights=[(12, False)], x0=95.0)
    facts = scene_facts(window, junction_map)
    assert facts.lead_gap is None and facts.stopped_gap is None and not facts.lead_closing
    assert facts.lead_closing_speed is None
    assert (facts.pedestrians, facts.cyclists) == (0, 0)
    assert facts.signalised and not facts.light_red
    assert facts.junction_gap == pytest.approx(5.0, abs=0.05)
    assert facts.road_near > 0.2  # into the left turn within 20 m
    # the logged frames drive straight on along +x past the junction start: ends 32 m ahead, speed kept
    assert facts.longitudinal == "keep speed"
    assert facts.lateral == "turn left"


def test_unsignalised_straight_route_speeding_up(junction_map, frame_factory):
    speeds = [4.0] * 4 + [5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 10.0, 10.0, 10.0, 10.0]
    facts = scene_facts(_window(frame_factory, speeds, route=("100", "110", "200"), x0=20.0), junction_map)
    assert facts.junction_gap is None  # the connector starts 80 m ahead, beyond the 60 m range
    assert not facts.signalised and not facts.light_red
    assert facts.longitudinal == "speed up"
    assert facts.road_near == pytest.approx(0.0, abs=1e-6) and facts.road_far == pytest.approx(0.0, abs=1e-6)
