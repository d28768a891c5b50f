"""Pose normalisation: fitting, round trips, clipping, JSON storage."""

import json

import numpy as np
import pytest
import torch

from diffadapter_agent.model.diffusion import NORMALIZER_FILENAME, PoseNormalizer, fit_pose_normalizer


def training_poses(n=500, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0, 15, size=(n, 1))
    t = np.arange(1, 9) * 0.5
    x = speed * t
    y = rng.normal(0, 0.3, size=(n, 1)) * t**2
    h = np.arctan2(np.gradient(y, axis=1), np.maximum(np.gradient(x, axis=1), 1e-3))
    return np.stack([x, y, h], axis=-1)  # (n, 8, 3)


def test_minmax_maps_training_range_to_unit_box():
    poses = training_poses()
    norm = fit_pose_normalizer(poses)
    n = norm.normalize(poses)
    assert norm.shape == (3,)
    np.testing.assert_allclose(n.reshape(-1, 3).min(0), -1.0, atol=1e-12)
    np.testing.assert_allclose(n.reshape(-1, 3).max(0), 1.0, atol=1e-12)


@pytest.mark.parametrize("per_pose", [False, True])
def test_round_trip_numpy_and_torch(per_pose):
    poses = training_poses()
    norm = fit_pose_normalizer(poses, per_pose=per_pose, margin=0.05)
    assert norm.shape == ((8, 3) if per_pose else (3,))
    np.testing.assert_allclose(norm.unnormalize(norm.normalize(poses), clip=False), poses, atol=1e-10)
    pt = torch.as_tensor(poses, dtype=torch.float32)
    back = norm.unnormalize(norm.normalize(pt))
    assert isinstance(back, torch.Tensor) and back.dtype == torch.float32
    torch.testing.assert_close(back, pt, atol=1e-4, rtol=1e-5)


def test_clipping():
    norm = PoseNormalizer(low=(0.0, -10.0, -1.0), high=(60.0, 10.0, 1.0))
    far = np.array([[[120.0, 0.0, 0.0]]])
    assert norm.normalize(far)[0, 0, 0] == pytest.approx(3.0)
    assert norm.normalize(far, clip=True)[0, 0, 0] == 1.0
    assert norm.unnormalize(np.array([[[3.0, 0.0, 0.0]]]))[0, 0, 0] == pytest.approx(60.0)
    assert norm.unnormalize(np.array([[[3.0, 0.0, 0.0]]]), clip=False)[0, 0, 0] == pytest.approx(120.0)


def test_percentile_fit_is_inside_minmax():
    poses = training_poses()
    poses[0, 7, 0] = 500.0  # an outlier
    mm = fit_pose_normalizer(poses)
    pc = fit_pose_normalizer(poses, method="percentile", percentile=1.0)
    assert mm.high_array[0] == 500.0
    assert pc.high_array[0] < 100.0 and pc.low_array[0] >= mm.low_array[0]


def test_degenerate_coordinate_is_widened():
    poses = training_poses()
    poses[..., 2] = 0.0
    norm = fit_pose_normalizer(poses, min_range=0.02)
    assert norm.high_array[2] - norm.low_array[2] == pytest.approx(0.02)
    assert np.all(norm.normalize(poses)[..., 2] == 0.0)


def test_json_save_load_next_to_checkpoint(tmp_path):
    norm = fit_pose_normalizer(training_poses(), method="percentile", percentile=0.5, per_pose=True)
    path = norm.save(tmp_path)
    assert path.name == NORMALIZER_FILENAME
    loaded = PoseNormalizer.load(tmp_path)
    assert loaded == norm
    data = json.loads(path.read_text())
    assert data["coordinates"] == ["x", "y", "heading"] and data["method"] == "percentile"


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="high <= low"):
        PoseNormalizer(low=(0.0, 0.0, 0.0), high=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="NaN"):
        fit_pose_normalizer(np.full((2, 8, 3), np.nan))
    with pytest.raises(ValueError, match=r"shape \(N, H, d\)"):
        fit_pose_normalizer(np.zeros((8, 3)))
    with pytest.raises(ValueError, match="do not end in"):
        PoseNormalizer(low=(0.0, 0.0), high=(1.0, 1.0)).normalize(np.zeros((8, 3)))
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="bad.json: field 'format'"):
        PoseNormalizer.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="not found"):
        PoseNormalizer.load(tmp_path / "missing.json")
