"""The logged future trajectory of a scene: NAVSIM's training target, and what the privileged agents replay."""
from __future__ import annotations

from typing import Any, Dict

import numpy as np
import torch

from diffadapter_agent.agent.navsim_compat import NUM_POSES, AbstractTargetBuilder


def future_poses(scene: Any, num_poses: int = NUM_POSES) -> np.ndarray:
    """(num_poses, 3) float64 logged future poses in the current rear-axle frame, from a NAVSIM or bridge scene.

    NAVSIM's `Scene.get_future_trajectory` returns a `Trajectory` (its `poses`), the bridge's window the array.
    """
    result = scene.get_future_trajectory(num_poses)
    return np.asarray(getattr(result, "poses", result), dtype=np.float64)


class TrajectoryTargetBuilder(AbstractTargetBuilder):
    """`trajectory` (8, 3) float32: the logged future poses in the current rear-axle frame."""

    def get_unique_name(self) -> str:
        return "trajectory_target"

    def compute_targets(self, scene: Any) -> Dict[str, torch.Tensor]:
        return {"trajectory": torch.from_numpy(future_poses(scene).astype(np.float32))}
