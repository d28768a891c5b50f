"""The toy policy and toy reward of the RFT tests (test_rft_core.py, test_rft_trainer.py, test_rft_distributed.py).

The toy policy is a tiny MLP epsilon-network over a per-scene condition vector; a frozen linear "backbone" and a
trainable "history encoder" build the condition cache, so the cache has a frozen and a trainable part like the
real model's. The reward is exp(-distance to a per-token target), with PDMS-like sub-scores.

Imported by name (``from rft_fixtures import ...``): pytest puts this folder on ``sys.path`` for its test modules
(rootdir-relative "prepend" import mode, no ``__init__.py``), and Python does the same for the distributed test's
worker, which runs its test file as a script.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from diffadapter_agent.training.rft.rewards import GroupScores

T, C = 8, 3  # poses per trajectory, pose dimensions
D_COND = 4  # length of a scene's condition vector (FEATURES)
TOKENS = [f"tok{i}" for i in range(6)]


class ToyPolicy:
    """eps(x, s | cond) = MLP([x.flatten(), history(backbone(cond)), time features of s]).

    ``time_features``: ``"linear"`` (s / 100 as float32, one input) or ``"sincos"`` (sin and cos of s / 100 in the
    policy's dtype, two inputs). The weights are drawn from ``torch.manual_seed(seed)`` in a fixed order.
    """

    trajectory_shape = (T, C)

    def __init__(self, seed: int = 0, cond_dim: int = D_COND, dtype: torch.dtype = torch.float32,
                 time_features: str = "linear") -> None:
        if time_features not in ("linear", "sincos"):
            raise ValueError(f"time_features must be 'linear' or 'sincos', got {time_features!r}")
        self.time_features = time_features
        n_time = 1 if time_features == "linear" else 2
        torch.manual_seed(seed)
        self.module = nn.ModuleDict({
            "backbone": nn.Linear(cond_dim, 8),
            "history": nn.Linear(8, 8),
            "net": nn.Sequential(nn.Linear(T * C + 8 + n_time, 32), nn.Tanh(), nn.Linear(32, T * C)),
        }).to(dtype)
        for p in self.module["backbone"].parameters():
            p.requires_grad_(False)

    def encode(self, features: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            frozen = self.module["backbone"](features)  # (8,)
        return self.module["history"](frozen)  # (8,), the trainable part keeps its graph

    def predict_eps(self, cache: torch.Tensor, x_s: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        n = x_s.shape[0]
        if self.time_features == "linear":
            time = [s.float()[:, None] / 100.0]
        else:
            phase = s.to(x_s.dtype)[:, None] / 100.0
            time = [torch.sin(phase), torch.cos(phase)]
        inp = torch.cat([x_s.reshape(n, -1), cache.expand(n, -1), *time], dim=1)
        return self.module["net"](inp).reshape(n, T, C)


class ToyReward:
    """reward = exp(-mean squared distance of the final poses to a per-token target); sub-scores mimic PDMS."""

    def __init__(self) -> None:
        self.targets = {tok: np.full((T, C), 0.3 * (i % 3 - 1)) for i, tok in enumerate(TOKENS)}

    def __call__(self, tokens, trajectories):
        d = np.stack([((trajectories[i] - self.targets[t]) ** 2).mean(axis=(-1, -2)) for i, t in enumerate(tokens)])
        r = np.exp(-4.0 * d)
        ones = np.ones_like(r)
        return GroupScores(reward=r, score=r, nc=ones, dac=ones, ep=r, ttc=ones, comfort=ones)


FEATURES = {tok: torch.randn(D_COND, generator=torch.Generator().manual_seed(i)) for i, tok in enumerate(TOKENS)}
