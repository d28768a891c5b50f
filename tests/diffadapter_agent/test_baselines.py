"""Baselines: constant velocity, the ego-status MLP, log replay and PDM-Closed in the agent interface."""
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from diffadapter_agent.agent.baselines import (
    ConstantVelocityAgent,
    EgoStatusFeatureBuilder,
    EgoStatusMLPAgent,
    LogReplayAgent,
    PDMClosedAgent,
    fit_ego_status_mlp,
    pdm_reference_to_ego,
)
from diffadapter_agent.model.checkpoint import CheckpointError


def _input(vx=5.0, vy=0.0, ax=0.0, ay=0.0, command=(0, 1, 0, 0)):
    status = SimpleNamespace(ego_pose=np.zeros(3, np.float32), ego_velocity=np.array([vx, vy], np.float32),
                             ego_acceleration=np.array([ax, ay], np.float32),
                             driving_command=np.array(command))
    return SimpleNamespace(ego_statuses=[status] * 4, cameras=[], lidars=[])


def test_constant_velocity_drives_along_the_heading_at_the_current_speed():
    agent = ConstantVelocityAgent()
    agent.initialize()
    traj = agent.compute_trajectory(_input(vx=3.0, vy=4.0))  # |v| = 5 m/s
    assert traj.poses.shape == (8, 3) and traj.poses.dtype == np.float32
    np.testing.assert_allclose(traj.poses[:, 0], 5.0 * 0.5 * np.arange(1, 9), rtol=1e-6)
    assert np.all(traj.poses[:, 1:] == 0)
    batch = agent.compute_trajectories([_input(vx=0.0), _input(vx=10.0)])
    assert batch.shape == (2, 8, 3) and batch[0, -1, 0] == 0 and batch[1, -1, 0] == pytest.approx(40.0)
    assert agent.requires_scene is False


def test_ego_mlp_is_navsims_shape_and_learns(tmp_path):
    torch.manual_seed(0)
    agent = EgoStatusMLPAgent(hidden_layer_dim=32, lr=1e-3)
    sizes = [tuple(p.shape) for p in agent.parameters()]
    assert sizes == [(32, 8), (32,), (32, 32), (32,), (32, 32), (32,), (24, 32), (24,)]
    feats = EgoStatusFeatureBuilder().compute_features(_input(vx=2.0, ax=1.0, command=(1, 0, 0, 0)))["ego_status"]
    assert feats.tolist() == [2.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    speeds = torch.linspace(0, 10, 64)
    x = torch.zeros(64, 8)
    x[:, 0], x[:, 5] = speeds, 1.0
    y = torch.zeros(64, 8, 3)
    y[:, :, 0] = speeds[:, None] * 0.5 * torch.arange(1, 9)[None]
    losses = fit_ego_status_mlp(agent, x, y, epochs=60, batch_size=16)
    assert losses[-1] < 0.3 * losses[0]
    agent.save(str(tmp_path / "mlp"))
    loaded = EgoStatusMLPAgent(hidden_layer_dim=32, checkpoint_path=str(tmp_path / "mlp"))
    loaded.initialize()
    inputs = [_input(vx=4.0), _input(vx=8.0)]
    np.testing.assert_array_equal(loaded.compute_trajectories(inputs), agent.compute_trajectories(inputs))
    with pytest.raises(ValueError, match="hidden_layer_dim 32 != agent's 64"):
        EgoStatusMLPAgent(hidden_layer_dim=64, checkpoint_path=str(tmp_path / "mlp")).initialize()
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        EgoStatusMLPAgent(checkpoint_path=str(tmp_path / "nope")).initialize()


def test_log_replay_returns_the_logged_future():
    future = np.cumsum(np.ones((8, 3)), axis=0)
    scene = SimpleNamespace(get_future_trajectory=lambda n: future[:n])
    agent = LogReplayAgent()
    assert agent.requires_scene
    np.testing.assert_allclose(agent.compute_trajectory(_input(), scene).poses, future)
    with pytest.raises(ValueError, match="privileged"):
        agent.compute_trajectories([_input()])


def test_pdm_closed_samples_the_cached_reference_in_the_ego_frame():
    ego = np.array([100.0, 50.0, math.pi / 2])  # facing +y
    t = 0.1 * np.arange(51)
    reference = np.stack([np.full(51, 100.0), 50.0 + 2.0 * t, np.full(51, math.pi / 2)], axis=-1)
    local = pdm_reference_to_ego(reference, ego)
    np.testing.assert_allclose(local[:, 0], 2.0 * 0.5 * np.arange(1, 9), atol=1e-5)
    np.testing.assert_allclose(local[:, 1:], 0.0, atol=1e-5)
    scene = SimpleNamespace(scenario={"ego": {"rear_axle": ego.tolist()},
                                      "pdm_reference": {"interval_s": 0.1, "poses": reference.tolist()}})
    np.testing.assert_allclose(PDMClosedAgent().compute_trajectory(_input(), scene).poses, local)
    short = reference[:12]  # 1.1 s: later poses repeat the last one
    assert np.allclose(pdm_reference_to_ego(short, ego)[2:], pdm_reference_to_ego(short, ego)[-1])
    with pytest.raises(ValueError, match="scene.scenario"):
        PDMClosedAgent().compute_trajectory(_input(), SimpleNamespace())
