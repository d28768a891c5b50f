"""BEV pictures: geometry helpers and a PNG written from an interchange scenario."""
import math

import numpy as np

from navsim_bridge.bev import box_corners, render_bev, score_title, to_ego


def _scenario():
    ego = [1000.0, 2000.0, math.pi / 2]
    road = [[990.0, 1990.0], [1010.0, 1990.0], [1010.0, 2080.0], [990.0, 2080.0]]
    lane = [[1000.0, 1990.0], [1003.5, 1990.0], [1003.5, 2080.0], [1000.0, 2080.0]]
    car = {"token": "car", "type": "vehicle", "pose": [1001.75, 2030.0, math.pi / 2], "size": [4.5, 2.0, 1.6],
           "velocity": [0.0, 2.0]}
    frames = [[dict(car, pose=[1001.75, 2030.0 + 0.2 * k, math.pi / 2])] for k in range(51)]
    reference = [[1001.75, 2000.0 + 0.8 * k, math.pi / 2] for k in range(51)]
    return {"token": "t0", "ego": {"rear_axle": ego, "velocity": [8, 0], "acceleration": [0, 0], "timestamp_us": 0},
            "pdm_reference": {"interval_s": 0.1, "poses": reference},
            "centerline": [[1001.75, 1990.0 + k, math.pi / 2] for k in range(90)], "route_lane_ids": ["lane"],
            "map": [{"token": "rb", "type": "ROADBLOCK", "polygon": road},
                    {"token": "lane", "type": "LANE", "polygon": lane}],
            "observation": {"interval_s": 0.1, "frames": frames}}


def test_frames_and_boxes():
    ego = np.array([10.0, 5.0, math.pi / 2])
    np.testing.assert_allclose(to_ego(np.array([10.0, 7.0]), ego), [2.0, 0.0], atol=1e-12)
    corners = box_corners(0.0, 0.0, 0.0, 4.0, 1.0, 1.0)[0]
    np.testing.assert_allclose(corners, [[4, 1], [-1, 1], [-1, -1], [4, -1]])
    assert score_title({"nc": 1, "dac": 0, "score": 0.5}) == "NC 1.00 · DAC 0.00 · PDMS 0.50"


def test_render_writes_a_png(tmp_path):
    candidate = np.stack([4.0 * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], axis=-1)
    t = np.arange(41) * 0.1
    simulated = np.stack([np.full(41, 1001.75), 2000.0 + 4.0 * t, np.full(41, math.pi / 2)], axis=-1)
    scores = {"nc": 1.0, "dac": 1.0, "ttc": 0.0, "comfort": 1.0, "ep": 0.8, "score": 0.63}
    path = render_bev(tmp_path / "bev" / "x.png", _scenario(), candidate, simulated, scores, title="test")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert [p.name for p in path.parent.iterdir()] == ["x.png"]  # no temporary left behind
