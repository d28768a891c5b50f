"""pdms.se2: the frame changes invert each other, the wraps keep their intervals, the variants keep their bits."""
import math

import numpy as np

from pdms.interpolation import candidate_poses_to_global, candidate_poses_to_global_many
from pdms.se2 import (
    STATE_DIM, STATE_SE2, StateIndex, absolute_to_relative, global_to_local, local_to_global, normalize_angle,
    principal_value, relative_to_absolute, rotate,
)


def test_state_index_is_navsims_layout():
    assert [i.name for i in StateIndex] == ["X", "Y", "HEADING", "VX", "VY", "AX", "AY", "STEERING",
                                            "STEERING_RATE", "YAW_RATE", "YAW_ACCEL"]
    assert [int(i) for i in StateIndex] == list(range(11)) and STATE_DIM == 11
    assert np.arange(11)[STATE_SE2].tolist() == [0, 1, 2]


def test_the_two_wraps_and_their_intervals():
    angles = np.array([-3 * math.pi, -math.pi, -0.5, 0.0, 2.0, math.pi, 7.0])
    wrapped = principal_value(angles)
    assert ((wrapped >= -math.pi) & (wrapped < math.pi)).all()
    assert principal_value(math.pi) == -math.pi  # [-pi, pi)
    assert normalize_angle(math.pi) == math.pi  # [-pi, pi]
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    np.testing.assert_allclose(normalize_angle(angles), np.arctan2(np.sin(angles), np.cos(angles)), rtol=0, atol=0)


def test_se2_relative_absolute_inverse():
    origin = np.array([10.0, -3.0, 0.7])
    poses = np.array([[12.0, 1.0, 3.0], [-4.0, 2.0, -2.9]])
    rel = absolute_to_relative(origin, poses)
    back = relative_to_absolute(origin, rel)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.cos(back[:, 2]), np.cos(poses[:, 2]), atol=1e-12)
    assert np.all(np.abs(rel[:, 2]) <= np.pi)


def test_ego_frame_to_global():
    ego = np.array([10.0, 5.0, math.pi / 2])
    poses = np.array([[2.0, 1.0, 0.3]])
    np.testing.assert_allclose(relative_to_absolute(ego, poses), [[9.0, 7.0, 0.3 + math.pi / 2]], atol=1e-12)
    np.testing.assert_allclose(local_to_global(poses, ego), [[9.0, 7.0, 0.3 + math.pi / 2]], atol=1e-12)


def test_element_wise_global_local_round_trip():
    origin = np.array([664000.0, 3997000.0, 0.7])
    poses = np.array([[664010.0, 3997003.0, 1.0], [663990.0, 3996990.0, -2.5]])
    np.testing.assert_allclose(local_to_global(global_to_local(poses, origin), origin)[:, :2], poses[:, :2])
    ahead = local_to_global(np.array([[10.0, 0.0, 0.0]]), origin)[0]
    np.testing.assert_allclose(ahead[:2], origin[:2] + 10 * np.array([np.cos(0.7), np.sin(0.7)]))
    np.testing.assert_allclose(global_to_local(poses[:, :2], origin), global_to_local(poses, origin)[:, :2],
                               rtol=0, atol=0)  # points and poses, one formula
    local = global_to_local(poses, origin)
    assert ((local[:, 2] >= -np.pi) & (local[:, 2] < np.pi)).all()
    np.testing.assert_array_equal(global_to_local(poses, origin, wrap=normalize_angle)[:, 2],
                                  normalize_angle(poses[:, 2] - origin[2]))


def test_matrix_and_element_wise_global_to_local_agree_to_rounding():
    rng = np.random.default_rng(3)
    origin = np.array([664123.25, 3997456.5, 2.4])
    poses = np.column_stack([origin[:2] + rng.uniform(-60, 60, (50, 2)), rng.uniform(-np.pi, np.pi, 50)])
    np.testing.assert_allclose(absolute_to_relative(origin, poses), global_to_local(poses, origin, normalize_angle),
                               rtol=0, atol=1e-9)


def test_composition_is_the_3x3_matrix_product():
    rng = np.random.default_rng(0)
    origin = np.array([331.5, -1204.25, -2.8])
    poses = np.column_stack([rng.uniform(-40, 40, (20, 2)), rng.uniform(-3, 3, 20)])

    def matrix(p):
        c, s = np.cos(p[2]), np.sin(p[2])
        return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])

    expected = [matrix(origin) @ matrix(p) for p in poses]
    expected = np.array([[m[0, 2], m[1, 2], math.atan2(m[1, 0], m[0, 0])] for m in expected])
    np.testing.assert_allclose(relative_to_absolute(origin, poses), expected, rtol=0, atol=1e-9)


def test_one_composition_for_one_scene_and_for_many():
    rng = np.random.default_rng(1)
    egos = np.column_stack([rng.uniform(-1e3, 1e3, (3, 2)), rng.uniform(-np.pi, np.pi, 3)])
    candidates = np.concatenate([rng.uniform(0, 30, (3, 2, 8, 2)), rng.uniform(-1, 1, (3, 2, 8, 1))], axis=-1)
    times = [0, 10**6, 2 * 10**6]
    many = candidate_poses_to_global_many(egos, times, candidates)
    for k in range(3):
        np.testing.assert_array_equal(many[k], candidate_poses_to_global(egos[k], times[k], candidates[k]))


def test_rotate_turns_counter_clockwise():
    np.testing.assert_allclose(rotate(np.array([[1.0, 0.0], [0.0, 2.0]]), math.pi / 2), [[0.0, 1.0], [-2.0, 0.0]],
                               atol=1e-15)
