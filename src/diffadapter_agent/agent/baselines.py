"""Reference agents in the same interface as `DiffAdapterAgent`.

* `ConstantVelocityAgent` — NAVSIM's: drive straight along the current heading at the current speed |v|.
* `EgoStatusMLPAgent` — NAVSIM's ego-status MLP: (vx, vy, ax, ay, driving command one-hot) = 8 inputs,
  three hidden layers of 512 with ReLU, 8×3 poses out, L1 loss. It sees no image and no history.
* `LogReplayAgent` — the logged human trajectory (NAVSIM's `HumanAgent`); privileged, needs the scene.
* `PDMClosedAgent` — the PDM-Closed reference of the scoring cache, sampled at 0.5 s; privileged.

All return NAVSIM `Trajectory`s from `compute_trajectory` and offer a batched `compute_trajectories`
(list of agent inputs [and scenes] -> (B, 8, 3) float32 array) that `pdms-eval` uses.

Privileged agents have `requires_scene = True`. Under NAVSIM the scene is NAVSIM's `Scene`; under
`pdms-eval` it is the bridge's scene window, and `pdms-eval` also attaches the scoring cache as
`scene.scenario` (the interchange dict of docs/scenario-format.md; only `PDMClosedAgent` reads it).
"""
from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from pdms.se2 import global_to_local, normalize_angle

from diffadapter_agent.agent.navsim_compat import (
    NUM_POSES,
    POSE_INTERVAL_S,
    AbstractAgent,
    AbstractFeatureBuilder,
    AbstractTargetBuilder,
    SensorConfig,
    Trajectory,
    init_abstract_agent,
    make_trajectory,
)
from diffadapter_agent.agent.targets import TrajectoryTargetBuilder, future_poses
from diffadapter_agent.training.distributed import check_device
from diffadapter_agent.model.checkpoint import (load_checkpoint, load_trainable_weights, save_checkpoint,
                                               trainable_state_dict)
from navsim_bridge.paths import resolve_paths
from navsim_bridge.scenes import SceneLoader

PDM_REFERENCE_INTERVAL_S = 0.1  # [s] spacing of the cached PDM-Closed poses


class ConstantVelocityAgent(AbstractAgent):
    """Straight ahead at the current speed: pose k = ((k+1)·0.5 s·|v|, 0, 0)."""

    def __init__(self) -> None:
        init_abstract_agent(self, requires_scene=False)

    def name(self) -> str:
        return "constant_velocity"

    def initialize(self) -> None:
        pass

    def get_sensor_config(self) -> SensorConfig:
        return SensorConfig.build_no_sensors()

    def compute_trajectories(self, agent_inputs: Sequence[Any], scenes: Optional[Sequence[Any]] = None) -> np.ndarray:
        velocities = np.array([np.asarray(a.ego_statuses[-1].ego_velocity, dtype=np.float64)[:2]
                               for a in agent_inputs]).reshape(-1, 2)  # (B, 2)
        speed = np.linalg.norm(velocities, axis=-1)  # (B,)
        times = POSE_INTERVAL_S * np.arange(1, NUM_POSES + 1)  # (8,)
        poses = np.zeros((len(agent_inputs), NUM_POSES, 3), dtype=np.float32)
        poses[:, :, 0] = speed[:, None] * times[None, :]
        return poses

    def compute_trajectory(self, agent_input: Any) -> Trajectory:
        return make_trajectory(self.compute_trajectories([agent_input])[0])


# ------------------------------------------------------------------------------------------------ ego-status MLP


class EgoStatusFeatureBuilder(AbstractFeatureBuilder):
    """`ego_status` (8,) float32 = current (vx, vy, ax, ay) + driving command one-hot (left, straight, right, unknown)."""

    def get_unique_name(self) -> str:
        return "ego_status_feature"

    def compute_features(self, agent_input: Any) -> Dict[str, torch.Tensor]:
        status = agent_input.ego_statuses[-1]
        values = np.concatenate([
            np.asarray(status.ego_velocity, dtype=np.float32).reshape(2),
            np.asarray(status.ego_acceleration, dtype=np.float32).reshape(2),
            np.asarray(status.driving_command, dtype=np.float32).reshape(4),
        ])
        return {"ego_status": torch.from_numpy(values)}


class EgoStatusMLPAgent(AbstractAgent):
    """NAVSIM's ego-status MLP baseline (8 -> 3 x hidden -> 8 x 3, L1 loss, Adam)."""

    checkpoint_kind = "ego_status_mlp"
    requires_checkpoint = True  # evaluation harnesses (pdms-eval) refuse to run it on random weights

    def __init__(self, hidden_layer_dim: int = 512, lr: float = 1e-4, checkpoint_path: Optional[str] = None,
                 device: str = "cpu") -> None:
        init_abstract_agent(self, requires_scene=False)
        self._hidden = int(hidden_layer_dim)
        self._lr = float(lr)
        self._checkpoint_path = checkpoint_path
        self._device = check_device(device)
        self._mlp = torch.nn.Sequential(
            torch.nn.Linear(8, self._hidden), torch.nn.ReLU(),
            torch.nn.Linear(self._hidden, self._hidden), torch.nn.ReLU(),
            torch.nn.Linear(self._hidden, self._hidden), torch.nn.ReLU(),
            torch.nn.Linear(self._hidden, NUM_POSES * 3),
        )

    def name(self) -> str:
        return "ego_status_mlp"

    def initialize(self) -> None:
        """Load the checkpoint (if one was given) and move to the device."""
        if self._checkpoint_path is not None:
            ckpt = load_checkpoint(self._checkpoint_path, expected_kind=self.checkpoint_kind)
            hidden = int(ckpt.config.get("hidden_layer_dim", self._hidden))
            if hidden != self._hidden:
                raise ValueError(f"{ckpt.path}: hidden_layer_dim {hidden} != agent's {self._hidden}; "
                                 f"construct the agent with hidden_layer_dim={hidden}")
            load_trainable_weights(self, ckpt)
        self.to(self._device)
        self.eval()

    def get_sensor_config(self) -> SensorConfig:
        return SensorConfig.build_no_sensors()

    def get_feature_builders(self) -> List[AbstractFeatureBuilder]:
        return [EgoStatusFeatureBuilder()]

    def get_target_builders(self) -> List[AbstractTargetBuilder]:
        return [TrajectoryTargetBuilder()]

    def forward(self, features: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        poses = self._mlp(features["ego_status"])  # (B, 24)
        return {"trajectory": poses.reshape(-1, NUM_POSES, 3)}

    def compute_loss(self, features: Dict[str, torch.Tensor], targets: Dict[str, torch.Tensor],
                     predictions: Dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.nn.functional.l1_loss(predictions["trajectory"], targets["trajectory"])

    def get_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self._mlp.parameters(), lr=self._lr)

    def compute_trajectories(self, agent_inputs: Sequence[Any], scenes: Optional[Sequence[Any]] = None) -> np.ndarray:
        self.eval()
        builder = EgoStatusFeatureBuilder()
        status = torch.stack([builder.compute_features(a)["ego_status"] for a in agent_inputs])  # (B, 8)
        with torch.no_grad():
            poses = self.forward({"ego_status": status.to(self._device)})["trajectory"]
        return poses.float().cpu().numpy()

    def compute_trajectory(self, agent_input: Any) -> Trajectory:
        return make_trajectory(self.compute_trajectories([agent_input])[0])

    def save(self, path: str, meta: Optional[dict] = None) -> None:
        save_checkpoint(path, trainable_state_dict(self), kind=self.checkpoint_kind,
                        config={"hidden_layer_dim": self._hidden, "lr": self._lr}, meta=meta)


def fit_ego_status_mlp(agent: EgoStatusMLPAgent, ego_status: torch.Tensor, trajectory: torch.Tensor, *,
                       epochs: int = 100, batch_size: int = 64, lr: Optional[float] = None,
                       seed: int = 0) -> list[float]:
    """Train the MLP on stacked features (N, 8) and targets (N, 8, 3) as NAVSIM does (Adam, L1); per-epoch losses.

    NAVSIM's defaults are 100 epochs, batch 64, lr 1e-4.
    """
    if ego_status.ndim != 2 or ego_status.shape[1] != 8:
        raise ValueError(f"ego_status must have shape (N, 8), got {tuple(ego_status.shape)}")
    if trajectory.shape != (ego_status.shape[0], NUM_POSES, 3):
        raise ValueError(f"trajectory must have shape ({ego_status.shape[0]}, {NUM_POSES}, 3), "
                         f"got {tuple(trajectory.shape)}")
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(agent._mlp.parameters(), lr=agent._lr if lr is None else lr)
    agent.train()
    losses = []
    n = ego_status.shape[0]
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator)
        total = 0.0
        for start in range(0, n, batch_size):
            idx = order[start:start + batch_size]
            pred = agent.forward({"ego_status": ego_status[idx].to(agent._device)})
            loss = agent.compute_loss({}, {"trajectory": trajectory[idx].to(agent._device)}, pred)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / n)
    agent.eval()
    return losses


# ------------------------------------------------------------------------------------------------ privileged


class LogReplayAgent(AbstractAgent):
    """The logged human trajectory (NAVSIM's `HumanAgent`); privileged: needs the scene's future."""

    def __init__(self) -> None:
        init_abstract_agent(self, requires_scene=True)

    def name(self) -> str:
        return "log_replay"

    def initialize(self) -> None:
        pass

    def get_sensor_config(self) -> SensorConfig:
        return SensorConfig.build_no_sensors()

    def compute_trajectories(self, agent_inputs: Sequence[Any], scenes: Optional[Sequence[Any]] = None) -> np.ndarray:
        if scenes is None:
            raise ValueError("log_replay is privileged: it needs the scenes (requires_scene=True)")
        return np.stack([future_poses(s) for s in scenes]).astype(np.float32)

    def compute_trajectory(self, agent_input: Any, scene: Any = None) -> Trajectory:
        return make_trajectory(self.compute_trajectories([agent_input], [scene])[0])


def pdm_reference_to_ego(reference_global: np.ndarray, ego_pose: np.ndarray,
                         reference_interval_s: float = PDM_REFERENCE_INTERVAL_S) -> np.ndarray:
    """Sample global PDM-Closed poses (N, 3) at t = 0.5 ... 4.0 s and express them in the ego frame (8, 3).

    Times beyond the last pose repeat it (as the scorer clamps). Heading is relative to the ego heading,
    wrapped to [-pi, pi] (NAVSIM ``normalize_angle``).
    """
    reference_global = np.asarray(reference_global, dtype=np.float64)
    if reference_global.ndim != 2 or reference_global.shape[1] != 3 or len(reference_global) < 2:
        raise ValueError(f"PDM reference must have shape (N >= 2, 3), got {reference_global.shape}")
    stride = POSE_INTERVAL_S / reference_interval_s
    idx = np.minimum(np.rint(stride * np.arange(1, NUM_POSES + 1)).astype(int), len(reference_global) - 1)
    picked = reference_global[idx]  # (8, 3)
    return global_to_local(picked, ego_pose, wrap=normalize_angle).astype(np.float32)


class PDMClosedAgent(AbstractAgent):
    """PDM-Closed, read from the scoring cache (`scene.scenario["pdm_reference"]`); privileged."""

    def __init__(self) -> None:
        init_abstract_agent(self, requires_scene=True)

    def name(self) -> str:
        return "pdm_closed"

    def initialize(self) -> None:
        pass

    def get_sensor_config(self) -> SensorConfig:
        return SensorConfig.build_no_sensors()

    @staticmethod
    def _from_scene(scene: Any) -> np.ndarray:
        scenario = getattr(scene, "scenario", None)
        if scenario is None:
            raise ValueError("pdm_closed reads the scoring cache: run it with pdms-eval, which attaches "
                             "scene.scenario (NAVSIM's own scripts do not)")
        reference = scenario["pdm_reference"]
        return pdm_reference_to_ego(np.asarray(reference["poses"]), np.asarray(scenario["ego"]["rear_axle"]),
                                    float(reference.get("interval_s", PDM_REFERENCE_INTERVAL_S)))

    def compute_trajectories(self, agent_inputs: Sequence[Any], scenes: Optional[Sequence[Any]] = None) -> np.ndarray:
        if scenes is None:
            raise ValueError("pdm_closed is privileged: it needs the scenes (requires_scene=True)")
        return np.stack([self._from_scene(s) for s in scenes]).astype(np.float32)

    def compute_trajectory(self, agent_input: Any, scene: Any = None) -> Trajectory:
        return make_trajectory(self.compute_trajectories([agent_input], [scene])[0])


def ego_status_training_data(split_name: str, data_root: Optional[str] = None,
                             max_scenes: Optional[int] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(ego_status (N, 8), trajectory (N, 8, 3)) of every scene of a split, read from the logs (no images)."""
    loader = SceneLoader.for_split_name(split_name, resolve_paths(data_root), max_scenes)
    builder = EgoStatusFeatureBuilder()
    features, targets = [], []
    for token in loader.tokens:
        window = loader.get_scene(token)
        features.append(builder.compute_features(window.get_agent_input(None, camera_names=()))["ego_status"])
        targets.append(torch.from_numpy(future_poses(window).astype(np.float32)))
    return torch.stack(features), torch.stack(targets)
