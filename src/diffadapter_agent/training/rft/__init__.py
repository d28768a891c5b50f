"""DiffGRPO reinforcement fine-tuning of the trajectory denoiser with PDMS rewards (see docs/diffgrpo.md).

Modules: ``grpo`` (advantages, step weights, policy-gradient loss), ``losses`` (teacher-chain BC anchor,
SFT-reference regulariser, log-prob settings), ``rewards`` (batched PDMS rewards, in-memory scoring caches),
``policy`` (the policy contract and the frozen reference), ``model_policy`` (DiffAdapterVLA as that policy),
``config`` (``RFTConfig``, checkpoint writers), ``history`` (step and evaluation records on the training run log,
curves), ``trainer`` (``RFTTrainer``, the loop), ``run`` (``run_rft``: SFT checkpoint + split -> trainer). The
plumbing it shares with SFT (data preparation, run log, device and collectives, optimiser) is one level up, in
:mod:`diffadapter_agent.training`.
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
