"""Optional NAVSIM integration: the agent base classes, with stand-ins when NAVSIM is not installed.

NAVSIM (and nuplan-devkit, which it needs) is an optional dependency. When it is importable, the classes
exported here *are* NAVSIM's (`AbstractAgent`, `AbstractFeatureBuilder`, `AbstractTargetBuilder`,
`SensorConfig`, `Trajectory`), so `DiffAdapterAgent` is a genuine NAVSIM agent that `run_pdm_score.py` and
`run_training.py` can instantiate. When it is not, small stand-ins with the same method names and fields are
used, so the very same agent class works standalone (with `navsim_bridge.evaluate` / `pdms-eval`).

Nothing here imports NAVSIM at call time; the decision is made once, at import.
"""
from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields
from typing import Any, Dict, List, Union

import numpy as np
import torch

from pdms.config import CANDIDATE_SAMPLING

NUM_HISTORY_FRAMES = 4  # t = -1.5, -1.0, -0.5, 0.0 s; index 3 is the current frame
NUM_POSES = CANDIDATE_SAMPLING.num_poses  # 8 output poses at 0.5 s spacing: t = 0.5 ... 4.0 s
POSE_INTERVAL_S = CANDIDATE_SAMPLING.interval_s  # [s]

try:  # pragma: no cover - runs where navsim + nuplan-devkit are installed (test_navsim_real.py)
    from navsim.agents.abstract_agent import AbstractAgent as _NavsimAbstractAgent
    from navsim.common.dataclasses import SensorConfig as _NavsimSensorConfig
    from navsim.common.dataclasses import Trajectory as _NavsimTrajectory
    from navsim.planning.training.abstract_feature_target_builder import (
        AbstractFeatureBuilder as _NavsimFeatureBuilder,
        AbstractTargetBuilder as _NavsimTargetBuilder,
    )

    NAVSIM_AVAILABLE = True
except ImportError:  # the standalone path
    NAVSIM_AVAILABLE = False


if NAVSIM_AVAILABLE:  # pragma: no cover
    AbstractAgent = _NavsimAbstractAgent
    AbstractFeatureBuilder = _NavsimFeatureBuilder
    AbstractTargetBuilder = _NavsimTargetBuilder
    SensorConfig = _NavsimSensorConfig
    Trajectory = _NavsimTrajectory
else:

    class AbstractFeatureBuilder(ABC):
        """Stand-in for NAVSIM's feature builder: agent input -> dict of unbatched tensors."""

        @abstractmethod
        def get_unique_name(self) -> str:
            """Name of the builder (NAVSIM uses it as the file name of its training cache)."""

        @abstractmethod
        def compute_features(self, agent_input: Any) -> Dict[str, torch.Tensor]:
            """Unbatched feature tensors of one sample."""

    class AbstractTargetBuilder(ABC):
        """Stand-in for NAVSIM's target builder: scene -> dict of unbatched tensors."""

        @abstractmethod
        def get_unique_name(self) -> str:
            """Name of the builder."""

        @abstractmethod
        def compute_targets(self, scene: Any) -> Dict[str, torch.Tensor]:
            """Unbatched target tensors of one sample."""

    @dataclass
    class SensorConfig:
        """Stand-in for NAVSIM's `SensorConfig`: per sensor `True`/`False` (all frames) or a list of frame indices."""

        cam_f0: Union[bool, List[int]] = False
        cam_l0: Union[bool, List[int]] = False
        cam_l1: Union[bool, List[int]] = False
        cam_l2: Union[bool, List[int]] = False
        cam_r0: Union[bool, List[int]] = False
        cam_r1: Union[bool, List[int]] = False
        cam_r2: Union[bool, List[int]] = False
        cam_b0: Union[bool, List[int]] = False
        lidar_pc: Union[bool, List[int]] = False

        @classmethod
        def build_no_sensors(cls) -> "SensorConfig":
            return cls()

        @classmethod
        def build_all_sensors(cls, include: Union[bool, List[int]] = True) -> "SensorConfig":
            return cls(**{f.name: include for f in fields(cls)})

        def get_sensors_at_iteration(self, iteration: int) -> List[str]:
            """Names of the sensors loaded at history frame `iteration` (as NAVSIM: a list, not a config)."""
            def at(value: Union[bool, List[int]]) -> bool:
                return value if isinstance(value, bool) else iteration in value

            return [f.name for f in fields(self) if at(getattr(self, f.name))]

    @dataclass
    class Trajectory:
        """Stand-in for NAVSIM's `Trajectory`: `poses` (8, 3) float32 (x, y, heading) in the current rear-axle frame."""

        poses: np.ndarray

        def __post_init__(self) -> None:
            if self.poses.ndim != 2 or self.poses.shape != (NUM_POSES, 3):
                raise ValueError(f"Trajectory.poses must have shape ({NUM_POSES}, 3), got {self.poses.shape}")

    class AbstractAgent(torch.nn.Module, ABC):
        """Stand-in for NAVSIM's `AbstractAgent` (same method names; see navsim/agents/abstract_agent.py)."""

        def __init__(self, requires_scene: bool = False) -> None:
            super().__init__()
            self.requires_scene = requires_scene

        @abstractmethod
        def name(self) -> str:
            """Name used in logs."""

        @abstractmethod
        def get_sensor_config(self) -> SensorConfig:
            """Which sensors of which history frames the agent reads."""

        @abstractmethod
        def initialize(self) -> None:
            """Called once per worker before inference: load weights, move to the device."""

        def forward(self, features: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
            raise NotImplementedError(f"{type(self).__name__} has no learned forward pass")

        def get_feature_builders(self) -> List[AbstractFeatureBuilder]:
            raise NotImplementedError(f"{type(self).__name__} has no feature builders (not trainable)")

        def get_target_builders(self) -> List[AbstractTargetBuilder]:
            raise NotImplementedError(f"{type(self).__name__} has no target builders (not trainable)")

        def compute_trajectory(self, agent_input: Any) -> Trajectory:
            self.eval()
            features: Dict[str, torch.Tensor] = {}
            for builder in self.get_feature_builders():
                features.update(builder.compute_features(agent_input))
            batched = {k: v.unsqueeze(0) for k, v in features.items()}
            with torch.no_grad():
                poses = self.forward(batched)["trajectory"].squeeze(0)
            return Trajectory(poses.detach().cpu().numpy().astype(np.float32))

        def compute_loss(self, features, targets, predictions) -> torch.Tensor:
            raise NotImplementedError(f"{type(self).__name__} has no loss (not trainable)")

        def get_optimizers(self):
            raise NotImplementedError(f"{type(self).__name__} has no optimizers (not trainable)")

        def get_training_callbacks(self) -> list:
            return []


def init_abstract_agent(agent: torch.nn.Module, requires_scene: bool) -> None:
    """Call the `AbstractAgent.__init__` of whichever NAVSIM version (or the stand-in) is in use.

    NAVSIM v1.1 takes `(requires_scene)`, NAVSIM v2 `(trajectory_sampling, requires_scene)`; the
    v2 default `compute_trajectory` wraps its output with `self._trajectory_sampling`.
    """
    params = inspect.signature(AbstractAgent.__init__).parameters
    if "trajectory_sampling" in params:  # pragma: no cover - NAVSIM v2
        AbstractAgent.__init__(agent, trajectory_sampling=make_trajectory_sampling(), requires_scene=requires_scene)
    else:
        AbstractAgent.__init__(agent, requires_scene=requires_scene)


def make_trajectory_sampling() -> Any:
    """NAVSIM's default output sampling (8 poses, 0.5 s) as nuPlan's `TrajectorySampling`, or None without nuplan."""
    try:  # pragma: no cover - needs nuplan-devkit
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    except ImportError:
        return None
    return TrajectorySampling(time_horizon=NUM_POSES * POSE_INTERVAL_S, interval_length=POSE_INTERVAL_S)


def make_trajectory(poses: np.ndarray) -> Trajectory:
    """A `Trajectory` (NAVSIM's or the stand-in) from (8, 3) poses, cast to float32 as NAVSIM agents emit."""
    poses = np.asarray(poses, dtype=np.float32)
    sampling = make_trajectory_sampling() if NAVSIM_AVAILABLE else None
    if sampling is not None:  # pragma: no cover
        return Trajectory(poses, sampling)
    return Trajectory(poses)


def current_frame_sensor_config() -> SensorConfig:
    """Front camera of the current frame only (`cam_f0=[3]`); ego statuses always come with the agent input."""
    return SensorConfig(
        cam_f0=[NUM_HISTORY_FRAMES - 1],
        cam_l0=False,
        cam_l1=False,
        cam_l2=False,
        cam_r0=False,
        cam_r1=False,
        cam_r2=False,
        cam_b0=False,
        lidar_pc=False,
    )
