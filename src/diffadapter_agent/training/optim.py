"""Optimizer and learning-rate schedule of SFT: AdamW with linear warm-up then cosine decay to a floor.

Paper (appendix, Training Protocol), SFT: learning rate 1e-5, 500 warm-up steps, cosine decay to 1e-6. It names
no optimiser, weight decay, betas or clipping for SFT; our choices: AdamW with PyTorch's betas (0.9, 0.999),
weight decay 1e-4 and clipping at 1.0 (the decay and clip values the paper gives for RFT). The parameters given
here are float32 master weights (`DiffAdapterConfig.trainable_torch_dtype`), so the AdamW moments are float32.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import torch


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-5  # peak learning rate
    min_lr: float = 1e-6  # floor reached at the end of the cosine
    warmup_steps: int = 500  # optimizer steps of linear warm-up from ~0 to `lr`
    total_steps: int = 10_000  # optimizer steps of the whole run (warm-up included)
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0  # max global grad norm; <= 0 disables clipping

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0 <= self.min_lr <= self.lr:
            raise ValueError(f"min_lr must be in [0, lr={self.lr}], got {self.min_lr}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.total_steps < 1:
            raise ValueError(f"total_steps must be >= 1, got {self.total_steps}")


def lr_at(step: int, cfg: OptimConfig) -> float:
    """Learning rate of optimizer step `step` (0-based): linear warm-up, then cosine from `lr` to `min_lr`.

    Warm-up: lr·(step+1)/warmup_steps, so the first step already moves. After `total_steps` the floor holds.
    """
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    decay_steps = max(cfg.total_steps - cfg.warmup_steps, 1)
    progress = min((step - cfg.warmup_steps) / decay_steps, 1.0)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


def build_optimizer(params: Iterable[torch.nn.Parameter], cfg: OptimConfig) -> torch.optim.AdamW:
    """AdamW over `params` (only trainable ones are kept)."""
    trainable = [p for p in params if p.requires_grad]
    if not trainable:
        raise ValueError("no trainable parameters to optimise")
    return torch.optim.AdamW(trainable, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """Per-step scheduler following `lr_at` (call `.step()` after every optimizer step)."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_at(step, cfg) / cfg.lr)
