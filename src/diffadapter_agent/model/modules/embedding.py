"""Trajectory token embedding (eq. traj-embedding) and the sinusoidal diffusion-step embedding.

    z0_{s,i} = LN( W_traj x_{s,i} + e_pos_i + e_type + e_time(s) ),   i = 1..H

W_traj maps a normalised waypoint (x, y, heading) into the VLM hidden space D; e_pos is a learned embedding per
future index, e_type one learned vector marking "trajectory token", and e_time a SiLU MLP of the sinusoidal
embedding of the diffusion step s. The LayerNorm keeps the new tokens at unit scale whatever the VLM's own
hidden-state scale; the frozen layers' RMSNorm sees them like any other token.
"""
from __future__ import annotations

import math

import torch
from torch import nn


def timestep_embedding(steps: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps. (B,) int/float -> (B, dim) as [cos | sin] (DDPM/ADM convention)."""
    if dim % 2:
        raise ValueError(f"timestep embedding dim ({dim}) must be even")
    if steps.dim() != 1:
        raise ValueError(f"steps must have shape (B,), got {tuple(steps.shape)}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float64, device=steps.device) / half)
    args = steps.to(torch.float64)[:, None] * freqs[None]  # (B, half)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def init_linear_(module: nn.Module, std: float) -> None:
    """Normal(0, std) weights and zero biases for every Linear below `module`."""
    for sub in module.modules():
        if isinstance(sub, nn.Linear):
            nn.init.normal_(sub.weight, std=std)
            if sub.bias is not None:
                nn.init.zeros_(sub.bias)


class TrajectoryEmbedding(nn.Module):
    """(x_s (B, H, d), step embedding (B, time_dim)) -> trajectory tokens (B, H, D)."""

    def __init__(self, pose_dim: int, num_poses: int, hidden_size: int, time_dim: int, init_std: float = 0.02):
        super().__init__()
        self.proj = nn.Linear(pose_dim, hidden_size)  # W_traj
        self.position = nn.Parameter(torch.zeros(num_poses, hidden_size))  # e_pos
        self.token_type = nn.Parameter(torch.zeros(hidden_size))  # e_type
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, hidden_size), nn.SiLU(), nn.Linear(hidden_size, hidden_size))
        self.norm = nn.LayerNorm(hidden_size)
        init_linear_(self, init_std)
        nn.init.normal_(self.position, std=init_std)
        nn.init.normal_(self.token_type, std=init_std)

    def forward(self, x: torch.Tensor, time_features: torch.Tensor) -> torch.Tensor:
        if x.dim() != 3 or x.shape[1:] != (self.position.shape[0], self.proj.in_features):
            raise ValueError(f"x must have shape (B, {self.position.shape[0]}, {self.proj.in_features}), "
                             f"got {tuple(x.shape)}")
        e_time = self.time_mlp(time_features)[:, None]  # (B, 1, D)
        return self.norm(self.proj(x) + self.position[None] + self.token_type + e_time)
