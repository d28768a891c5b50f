"""The bridge's ego statuses are bit for bit those of NAVSIM v1.1's ``AgentInput.from_scene_dict_list``.

Issue 11 §2: two of fifteen scenes got different trajectories under NAVSIM's runner and under ``pdms-eval``
because history poses differed in their last bits (y ~ 7.98617853e-11 vs 7.98617339e-11). Offline (no navsim
here) the comparison is against a *reference transcription*: NAVSIM's, pyquaternion's and nuPlan's statements
re-typed below in their own order, kept apart from ``navsim_bridge``. Equality is of the bytes (``tobytes``),
so a -0.0 for a 0.0 or a float64 for a float32 fails too. Where pyquaternion or navsim are importable the same
frames are also run through the real ones.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from navsim_bridge.agent_input import build_agent_input, build_ego_statuses
from navsim_bridge.logs import quaternion_yaw

# =============================================================================================================
# Reference transcription (NOT project code): the operations NAVSIM v1.1 performs, statement by statement.
#   navsim/common/dataclasses.py            AgentInput.from_scene_dict_list (tag v1.1)
#   pyquaternion 0.9.9 quaternion.py        Quaternion(*args), _sum_of_squares, is_unit, norm, _normalise,
#                                           yaw_pitch_roll
#   nuplan state_representation.py          StateSE2(x, y, heading): stores the three values as given
#   navsim pdm_geometry_utils.py            convert_absolute_to_relative_se2_array, normalize_angle
# =============================================================================================================


class _RefQuaternion:
    """pyquaternion's ``Quaternion`` as far as ``Quaternion(*q).yaw_pitch_roll[0]`` goes."""

    def __init__(self, *args):
        # more than one positional argument -> _validate_number_sequence(args, 4)
        self.q = np.asarray([float(e) for e in args])

    def _sum_of_squares(self):
        return np.dot(self.q, self.q)

    def is_unit(self, tolerance=1e-14):
        return abs(1.0 - self._sum_of_squares()) < tolerance

    @property
    def norm(self):
        return math.sqrt(self._sum_of_squares())

    def _normalise(self):
        if not self.is_unit():
            n = self.norm
            if n > 0:
                self.q = self.q / n

    @property
    def yaw(self):
        self._normalise()
        return np.arctan2(2 * (self.q[0] * self.q[3] - self.q[1] * self.q[2]),
                          1 - 2 * (self.q[2] ** 2 + self.q[3] ** 2))


class _RefStateSE2:
    def __init__(self, x, y, heading):
        self.x, self.y, self.heading = x, y, heading


def _ref_normalize_angle(angle):
    return np.arctan2(np.sin(angle), np.cos(angle))


def _ref_convert_absolute_to_relative_se2_array(origin, state_se2_array):
    assert state_se2_array.shape[-1] == 3
    theta = -origin.heading
    origin_array = np.array([[origin.x, origin.y, origin.heading]], dtype=np.float64)
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    points_rel = state_se2_array - origin_array
    points_rel[..., :2] = points_rel[..., :2] @ R.T
    points_rel[:, 2] = _ref_normalize_angle(points_rel[:, 2])
    return points_rel


def _ref_ego_statuses(scene_dict_list, num_history_frames):
    """(pose, velocity, acceleration, driving_command) per history frame, as from_scene_dict_list builds them."""
    global_ego_poses = []
    for frame_idx in range(num_history_frames):
        ego_translation = scene_dict_list[frame_idx]["ego2global_translation"]
        ego_quaternion = _RefQuaternion(*scene_dict_list[frame_idx]["ego2global_rotation"])
        global_ego_pose = np.array([ego_translation[0], ego_translation[1], ego_quaternion.yaw], dtype=np.float64)
        global_ego_poses.append(global_ego_pose)
    local_ego_poses = _ref_convert_absolute_to_relative_se2_array(
        _RefStateSE2(*global_ego_poses[-1]), np.array(global_ego_poses, dtype=np.float64))
    out = []
    for frame_idx in range(num_history_frames):
        ego_dynamic_state = scene_dict_list[frame_idx]["ego_dynamic_state"]
        out.append((np.array(local_ego_poses[frame_idx], dtype=np.float32),
                    np.array(ego_dynamic_state[:2], dtype=np.float32),
                    np.array(ego_dynamic_state[2:], dtype=np.float32),
                    scene_dict_list[frame_idx]["driving_command"]))
    return out


# =============================================================================================================
# Synthetic frames: UTM-scale and local coordinates, straight (the issue's near-zero lateral offsets), turning,
# standing, reversing, headings across +-pi; quaternions unit, off-unit below and above pyquaternion's 1e-14,
# scaled, negated, pitched / rolled; dynamic states as lists, float64 and float32 arrays.

UTM_ORIGINS = ((664_430.17, 3_997_672.58), (331_220.4, 4_690_970.1), (587_380.9, 4_475_210.3), (365_530.2, 143_300.7),
               (0.0, 0.0), (12.5, -7.25))


def _quaternion(rng, yaw, kind):
    half = 0.5 * yaw
    if kind == "planar":
        return np.array([np.cos(half), 0.0, 0.0, np.sin(half)])
    if kind == "list":
        return [float(np.cos(half)), 0.0, 0.0, float(np.sin(half))]
    if kind == "scaled":  # clearly not unit: pyquaternion normalises
        return np.array([np.cos(half), 0.0, 0.0, np.sin(half)]) * rng.uniform(0.5, 3.0)
    if kind == "near_unit":  # |1 - q.q| straddles 1e-14: some normalised, some not
        return np.array([np.cos(half), 0.0, 0.0, np.sin(half)]) * (1.0 + rng.choice([3e-15, 6e-15, -4e-15, 2e-14]))
    if kind == "negated":
        return -np.array([np.cos(half), 0.0, 0.0, np.sin(half)])
    # "tilted": a small pitch and roll, where pyquaternion's yaw formula (w z - x y) is not the textbook one
    pitch, roll = rng.normal(0.0, 0.03, 2)
    cy, sy = np.cos(half), np.sin(half)
    cp, sp, cr, sr = np.cos(pitch / 2), np.sin(pitch / 2), np.cos(roll / 2), np.sin(roll / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def synthetic_scene(seed: int, num_frames: int = 4) -> list[dict]:
    rng = np.random.default_rng(seed)
    x0, y0 = UTM_ORIGINS[seed % len(UTM_ORIGINS)]
    heading = rng.uniform(-np.pi, np.pi) if seed % 5 else rng.choice([np.pi - 1e-9, -np.pi + 1e-9, np.pi / 2, 0.0])
    motion = ("straight", "turn", "stand", "reverse")[seed % 4]
    kind = ("planar", "list", "scaled", "near_unit", "negated", "tilted")[(seed // 4) % 6]
    speed = 0.0 if motion == "stand" else rng.uniform(0.5, 20.0) * (-1.0 if motion == "reverse" else 1.0)
    yaw_rate = rng.normal(0.0, 0.3) if motion == "turn" else 0.0
    x, y = x0 + rng.uniform(-500, 500), y0 + rng.uniform(-500, 500)
    frames = []
    for i in range(num_frames):
        yaw = heading + yaw_rate * 0.5 * i
        dyn = [speed, rng.normal(0, 0.2), rng.normal(0, 1.0), rng.normal(0, 0.5)]
        stored = (dyn, np.array(dyn, dtype=np.float64), np.array(dyn, dtype=np.float32))[i % 3]
        frames.append({
            "token": f"s{seed}-{i}",
            "ego2global_translation": np.array([x, y, rng.uniform(0, 30)]),
            "ego2global_rotation": _quaternion(rng, yaw, kind),
            "ego_dynamic_state": stored,
            "driving_command": np.eye(4, dtype=np.int64)[rng.integers(4)],
            "cams": {},
        })
        x += speed * 0.5 * np.cos(yaw)  # the ego moves along its heading: lateral offsets cancel to ~1e-10
        y += speed * 0.5 * np.sin(yaw)
    return frames


def _bits_equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _assert_statuses_match_reference(frames, num_history_frames):
    ours = build_ego_statuses(frames[:num_history_frames])
    reference = _ref_ego_statuses(frames, num_history_frames)
    assert len(ours) == num_history_frames
    for i, (status, (pose, velocity, acceleration, command)) in enumerate(zip(ours, reference)):
        where = f"{frames[0]['token']} frame {i}"
        assert _bits_equal(status.ego_pose, pose), f"{where}: ego_pose {status.ego_pose!r} != NAVSIM {pose!r}"
        assert _bits_equal(status.ego_velocity, velocity), where
        assert _bits_equal(status.ego_acceleration, acceleration), where
        assert _bits_equal(status.driving_command, command), where


@pytest.mark.parametrize("num_history_frames", [4, 1, 2, 8])
def test_ego_statuses_are_bit_identical_to_the_reference_transcription(num_history_frames):
    for seed in range(240):
        _assert_statuses_match_reference(synthetic_scene(seed, num_history_frames), num_history_frames)


def test_the_issue_case_near_zero_lateral_offset_is_bit_identical():
    """Straight driving at UTM coordinates: the history's lateral offsets are rounding residue (~1e-10 m).

    Those residues keep all their float32 digits, so they carry the float64 operation order straight into the
    agent input. The frames are checked to be such a case, and a textbook rotation (``cos*dx + sin*dy``
    written out) to give other bits there, so this test can tell NAVSIM's order from another one.
    """
    found = 0
    for seed in range(0, 400, 4):  # motion "straight"
        frames = synthetic_scene(seed)
        lateral = np.array([abs(float(s.ego_pose[1])) for s in build_ego_statuses(frames)[:3]])
        if not np.any((lateral > 0) & (lateral < 1e-9)):
            continue
        found += 1
        _assert_statuses_match_reference(frames, 4)
    assert found >= 20, f"only {found} straight scenes with sub-nm lateral offsets"

    textbook_differs = 0
    for seed in range(0, 400, 4):
        frames = synthetic_scene(seed)
        reference = np.stack([r[0] for r in _ref_ego_statuses(frames, 4)])
        poses = np.array([[f["ego2global_translation"][0], f["ego2global_translation"][1],
                           _RefQuaternion(*f["ego2global_rotation"]).yaw] for f in frames])
        cos, sin = np.cos(poses[-1, 2]), np.sin(poses[-1, 2])
        dx, dy = poses[:, 0] - poses[-1, 0], poses[:, 1] - poses[-1, 1]
        textbook = np.stack([cos * dx + sin * dy, -sin * dx + cos * dy,
                             _ref_normalize_angle(poses[:, 2] - poses[-1, 2])], axis=-1).astype(np.float32)
        textbook_differs += not _bits_equal(textbook, reference)
    assert textbook_differs > 0, "no frame here tells NAVSIM's rotation order from the written-out one"


def test_pyquaternion_normalisation_threshold_and_yaw_sign():
    yaw = 0.7
    unit = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    for q in (unit, unit * (1 + 4e-15), unit * (1 + 2e-14), unit * 3.0, -unit, list(unit)):
        assert _bits_equal(quaternion_yaw(q), _RefQuaternion(*q).yaw), q
    # within 1e-14 of unit the quaternion is used unscaled (always normalising would change its last bits)
    off = unit * (1 + 4e-15)
    assert quaternion_yaw(off) == np.arctan2(2 * (off[0] * off[3]), 1 - 2 * off[3] ** 2)
    # pyquaternion's yaw is atan2(2 (w z - x y), ...), not the textbook + x y
    tilted = np.array([0.9, 0.2, 0.3, 0.1])
    tilted = tilted / np.linalg.norm(tilted)
    w, x, y, z = tilted
    assert quaternion_yaw(tilted) == pytest.approx(np.arctan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z)), abs=1e-15)
    assert abs(quaternion_yaw(tilted) - np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))) > 0.1


# =============================================================================================================
# Against the real libraries, where installed (skipped otherwise)


def test_yaw_equals_real_pyquaternion():
    pyquaternion = pytest.importorskip("pyquaternion", reason="needs pyquaternion (a NAVSIM dependency)")
    checked = 0
    for seed in range(240):
        for frame in synthetic_scene(seed):
            q = frame["ego2global_rotation"]
            assert _bits_equal(quaternion_yaw(q), np.float64(pyquaternion.Quaternion(*q).yaw_pitch_roll[0])), q
            checked += 1
    assert checked == 960


def _write_images(frames, root: Path) -> None:
    rng = np.random.default_rng(0)
    for frame in frames:
        for name, cam in frame["cams"].items():
            path = root / cam["data_path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray((rng.random((24, 32, 3)) * 255).astype(np.uint8)).save(path)


@pytest.mark.navsim
def test_agent_input_equals_real_navsim_from_scene_dict_list(tmp_path, frame_factory):
    pytest.importorskip("nuplan", reason="needs nuplan-devkit")
    dataclasses = pytest.importorskip("navsim.common.dataclasses", reason="needs navsim v1.1")
    sensor_config = dataclasses.SensorConfig(cam_f0=[3], cam_l0=False, cam_l1=False, cam_l2=False, cam_r0=False,
                                             cam_r1=False, cam_r2=False, cam_b0=False, lidar_pc=False)
    for seed in range(120):
        frames = synthetic_scene(seed, 6)
        for i, frame in enumerate(frames):  # a full OpenScene-like frame: cameras, lidar path
            full = frame_factory(frame["token"], i)
            full.update({k: v for k, v in frame.items() if k != "cams"})
            frames[i] = full
        if seed < 3:
            _write_images(frames[3:4], tmp_path)
        theirs = dataclasses.AgentInput.from_scene_dict_list(
            frames, tmp_path, 4, sensor_config if seed < 3 else dataclasses.SensorConfig.build_no_sensors())
        ours = build_agent_input(frames, tmp_path, 4, camera_names=("CAM_F0",) if seed < 3 else ())
        for i, (a, b) in enumerate(zip(ours.ego_statuses, theirs.ego_statuses)):
            for field in ("ego_pose", "ego_velocity", "ego_acceleration", "driving_command"):
                assert _bits_equal(getattr(a, field), getattr(b, field)), f"scene {seed} frame {i} {field}"
        if seed < 3:
            assert _bits_equal(ours.cameras[3].cam_f0.image, theirs.cameras[3].cam_f0.image)
            for field in ("sensor2lidar_rotation", "sensor2lidar_translation", "intrinsics", "distortion"):
                assert _bits_equal(getattr(ours.cameras[3].cam_f0, field), getattr(theirs.cameras[3].cam_f0, field))
            assert theirs.cameras[2].cam_f0.image is None and ours.cameras[2].cam_f0.image is None
