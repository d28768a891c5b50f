"""Trajectory readout (eq. trajectory-readout): eps_hat = W_out · FinalNorm(Z^L) + b_out.

The final norm is the frozen VLM's own `language_model.norm` (passed in at call time, so it is neither copied
nor stored in the trainable state); W_out is the only trainable part.
"""
from __future__ import annotations

import torch
from torch import nn


class TrajectoryReadout(nn.Module):
    def __init__(self, hidden_size: int, pose_dim: int, init_std: float = 0.02):
        super().__init__()
        self.out = nn.Linear(hidden_size, pose_dim)
        nn.init.normal_(self.out.weight, std=init_std)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor, final_norm: nn.Module) -> torch.Tensor:
        """z (..., H, D) in the backbone dtype -> eps_hat (..., H, d) in the readout dtype."""
        normed = final_norm(z)
        return self.out(normed.to(self.out.weight.dtype))
