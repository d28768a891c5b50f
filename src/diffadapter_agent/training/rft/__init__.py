"""DiffGRPO reinforcement fine-tuning of the trajectory denoiser with PDMS rewards (see docs/diffgrpo.md).

Modules: ``grpo`` (advantages, step weights, policy-gradient loss), ``losses`` (teacher-chain BC anchor,
SFT-reference regulariser, log-prob settings), ``rewards`` (batched PDMS rewards, in-memory scoring caches),
``policy`` (the policy contract and the frozen reference), ``history`` (step log, curves), ``trainer`` (the loop).
"""

from .grpo import GRPOConfig, GroupAdvantages, group_advantages, policy_gradient_loss, step_weights
from .losses import AnchorConfig, LogProbConfig
from .policy import FrozenReference, ScenePolicy

__all__ = [
    "AnchorConfig",
    "FrozenReference",
    "GRPOConfig",
    "GroupAdvantages",
    "LogProbConfig",
    "ScenePolicy",
    "group_advantages",
    "policy_gradient_loss",
    "step_weights",
]
