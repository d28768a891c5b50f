"""Settings and checkpoint writers of a DiffGRPO run (used by :mod:`diffadapter_agent.training.rft.trainer`).

``RFTConfig`` holds every knob of the loop with the paper's defaults; a ``Checkpointer`` writes the trainable
weights in the agent's checkpoint format (so ``pdms-eval --checkpoint`` loads an RFT run as it is) and reads them
back strictly. ``ModuleCheckpointer`` serves any module (tests, toy policies); the agent's own checkpointer lives
in :mod:`diffadapter_agent.training.rft.run`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Protocol

import torch

from diffadapter_agent.model.checkpoint import (load_checkpoint, load_trainable_weights, save_checkpoint,
                                               trainable_state_dict)
from diffadapter_agent.model.diffusion.samplers import SamplerConfig, StochasticSamplerConfig
from .grpo import GRPOConfig
from .losses import AnchorConfig, LogProbConfig


@dataclass(frozen=True)
class RFTConfig:
    """Settings of a DiffGRPO run (defaults: the paper's appendix and ReCogDrive's DiffGRPO)."""

    epochs: int = 10  # [epochs] passes over the training tokens
    scenes_per_step: int = 8  # [scenes] per optimizer step and rank (paper: 8 per device, 8 devices)
    lr: float = 1e-5  # [-] peak AdamW learning rate
    min_lr: float = 1e-6  # [-] end of the cosine
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 1.0  # [-] max global gradient norm; <= 0 disables clipping
    seed: int = 0
    max_steps: int | None = None  # [steps] stop after this many steps (smoke runs); None = all epochs
    checkpoint_every: int = 0  # [steps] extra checkpoints between epoch ends; 0 = only at epoch ends
    plot: bool = True  # rewrite the curves PNG at every checkpoint
    # [scenes] keep the frozen (VLM) part of this many scenes' condition caches in memory across steps, so a
    # scene's VLM forward runs once per run instead of once per step (needs a policy with ``rebind``; 0 = off).
    # Memory: K late layers x (keys + values + hidden) x condition length per scene -- small for the tiny
    # model, hundreds of MB per scene for an 8B backbone (there, precompute offline as ReCogDrive does).
    condition_cache_scenes: int = 0
    eval_seed: int = 12345  # seed of the initial noise of the deterministic evaluation (per token index)
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    logprob: LogProbConfig = field(default_factory=LogProbConfig)
    sampler: StochasticSamplerConfig = field(default_factory=StochasticSamplerConfig)
    eval_sampler: SamplerConfig = field(default_factory=SamplerConfig)

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"epochs ({self.epochs}) must be >= 1")
        if self.scenes_per_step < 1:
            raise ValueError(f"scenes_per_step ({self.scenes_per_step}) must be >= 1")
        if not 0.0 <= self.min_lr <= self.lr:
            raise ValueError(f"need 0 <= min_lr ({self.min_lr}) <= lr ({self.lr})")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps ({self.max_steps}) must be >= 1 or None")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every ({self.checkpoint_every}) must be >= 0")

    def to_dict(self) -> dict:
        return asdict(self)


class Checkpointer(Protocol):
    """Writes and reads the policy's checkpoints (the agent's own format, so evaluation loads RFT weights as-is)."""

    def save(self, path: Path, *, optimizer: torch.optim.Optimizer, trainer_state: Mapping[str, Any],
             meta: Mapping[str, Any]) -> Path: ...

    def load_weights(self, path: Path) -> None: ...


@dataclass(frozen=True)
class CheckpointSpec:
    """What a checkpoint carries besides the weights (kind, config, normalisation statistics, provenance)."""

    kind: str
    config: Mapping[str, Any]
    normalization: Mapping[str, Any] | None = None
    meta: Mapping[str, Any] = field(default_factory=dict)


class ModuleCheckpointer:
    """:class:`Checkpointer` for any module: its ``requires_grad`` parameters, strict loading (checkpoint.py)."""

    def __init__(self, module: torch.nn.Module, spec: CheckpointSpec) -> None:
        self.module = module
        self.spec = spec

    def save(self, path: Path, *, optimizer: torch.optim.Optimizer, trainer_state: Mapping[str, Any],
             meta: Mapping[str, Any]) -> Path:
        return save_checkpoint(path, trainable_state_dict(self.module), kind=self.spec.kind, config=self.spec.config,
                               normalization=self.spec.normalization, meta={**self.spec.meta, **meta},
                               optimizer=optimizer, trainer_state=trainer_state)

    def load_weights(self, path: Path) -> None:
        load_trainable_weights(self.module, load_checkpoint(path, expected_kind=self.spec.kind))
