"""History trajectory encoder (paper, "History Trajectory Encoder"): ego-motion history -> context g_t (D,).

For T_h history positions q_i = (x, y, heading) in the current ego frame with validity m_i:

    r_i  = [q_i, dq^xy_i, m_i, rho_t]                 7-dim descriptor, dq^xy_1 = 0
    u_i  = m_i · LN(W r_i)
    u~_i = u_i + DWConv3(u)_i                         depthwise over time, kernel 3, zero padding
    u_bar = sum_i m_i u~_i / max(sum_i m_i, 1)        masked mean
    v    = u_bar + f_temp(u_bar)                      f_temp: LayerNorm - Linear - SiLU - Linear
    g_t  = v + f_out(LN(v))                           f_out: Linear - GELU - Linear

rho_t is a valid-history statistic supplied with the input, else the fraction of valid positions. Choices where
the paper is silent (docs/model.md): invalid positions are zeroed before the descriptor is formed, and dq^xy_i
is 0 whenever q_{i-1} or q_i is invalid, so no invalid value reaches a valid token. g_t is computed once per
sample and shared by all adapters and denoising steps.

Extension, not in the paper (`DiffAdapterConfig.ego_status_input`, default off; docs/model.md): the current ego
status e = [velocity (2) m/s, acceleration (2) m/s^2, driving command (4) one-hot], scaled by `STATUS_SCALE`,
is embedded by f_stat: Linear - SiLU - Linear and added before the output block:

    v    = u_bar + f_temp(u_bar) + f_stat(e · STATUS_SCALE)

so the speed reaches g_t as a number instead of only through the (LayerNorm-ed) pose tokens.

Extension, not in the paper (`DiffAdapterConfig.slot_readout`, default off; docs/model.md): what the frozen VLM
states at its scene slots, as numbers a (B, F) (`backbone.slots.stated_values`: each slot's expected value in
units of its range, and the probability of no lead vehicle), joins the ego status at f_stat's input:

    v    = u_bar + f_temp(u_bar) + f_stat([e · STATUS_SCALE, a])          (either part alone without the other)

one MLP over both, so the first layer can already combine the speed with where the road goes.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from diffadapter_agent.model.modules.embedding import init_linear_

DESCRIPTOR_DIM = 7
STATUS_DIM = 8  # current ego status: velocity x, y [m/s], acceleration x, y [m/s^2], command one-hot (4)
# per-channel factors applied to the status before f_stat: velocity in units of 10 m/s, acceleration in units of
# 2 m/s^2, the one-hot command as is (keeps every channel of order 1 on NAVSIM-like data)
STATUS_SCALE = (0.1, 0.1, 0.5, 0.5, 1.0, 1.0, 1.0, 1.0)


def history_descriptor(poses: torch.Tensor, valid: torch.Tensor, rho: Optional[torch.Tensor] = None
                       ) -> torch.Tensor:
    """(B, T, 3) poses, (B, T) validity, optional (B,) rho -> (B, T, 7) descriptors r_i."""
    if poses.dim() != 3 or poses.shape[-1] != 3:
        raise ValueError(f"history poses must have shape (B, T, 3), got {tuple(poses.shape)}")
    if valid.shape != poses.shape[:2]:
        raise ValueError(f"history valid must have shape {tuple(poses.shape[:2])}, got {tuple(valid.shape)}")
    m = valid.to(poses.dtype)
    q = torch.where(valid[..., None].bool(), poses, torch.zeros_like(poses))
    dxy = torch.zeros_like(q[..., :2])
    pair_valid = (m[:, 1:] * m[:, :-1])[..., None]
    dxy[:, 1:] = (q[:, 1:, :2] - q[:, :-1, :2]) * pair_valid
    if rho is None:
        rho = m.mean(dim=1)
    if rho.shape != poses.shape[:1]:
        raise ValueError(f"history rho must have shape ({poses.shape[0]},), got {tuple(rho.shape)}")
    rho_col = rho.to(poses.dtype)[:, None, None].expand(-1, poses.shape[1], 1)
    return torch.cat([q, dxy, m[..., None], rho_col], dim=-1)


class HistoryEncoder(nn.Module):
    """(poses (B, T, 3), valid (B, T), rho (B,) | None, status (B, 8) | None) -> g_t (B, D).

    `use_status=True` (the ego-status extension above) gives f_stat the status, `status` is then required;
    `slot_dim` F > 0 (the slot-readout extension) gives it the slot values, `slots` (B, F) is then required.
    """

    def __init__(self, hidden_size: int, mlp_ratio: float = 1.0, init_std: float = 0.02, use_status: bool = False,
                 slot_dim: int = 0):
        super().__init__()
        inner = max(1, int(round(hidden_size * mlp_ratio)))
        self.proj = nn.Linear(DESCRIPTOR_DIM, hidden_size)
        self.proj_norm = nn.LayerNorm(hidden_size)
        self.temporal_conv = nn.Conv1d(hidden_size, hidden_size, kernel_size=3, padding=1, groups=hidden_size)
        self.f_temp = nn.Sequential(nn.LayerNorm(hidden_size), nn.Linear(hidden_size, inner), nn.SiLU(),
                                    nn.Linear(inner, hidden_size))
        self.out_norm = nn.LayerNorm(hidden_size)
        self.f_out = nn.Sequential(nn.Linear(hidden_size, inner), nn.GELU(), nn.Linear(inner, hidden_size))
        self.use_status = bool(use_status)
        self.slot_dim = int(slot_dim)
        numbers = STATUS_DIM * self.use_status + self.slot_dim  # f_stat's input width
        self.f_stat = (nn.Sequential(nn.Linear(numbers, inner), nn.SiLU(), nn.Linear(inner, hidden_size))
                       if numbers else None)
        init_linear_(self, init_std)
        nn.init.normal_(self.temporal_conv.weight, std=init_std)
        nn.init.zeros_(self.temporal_conv.bias)

    def forward(self, poses: torch.Tensor, valid: torch.Tensor, rho: Optional[torch.Tensor] = None,
                status: Optional[torch.Tensor] = None, slots: Optional[torch.Tensor] = None) -> torch.Tensor:
        dtype = self.proj.weight.dtype
        valid = valid.bool()
        r = history_descriptor(poses.to(dtype), valid, None if rho is None else rho.to(dtype))  # (B, T, 7)
        m = valid.to(dtype)[..., None]  # (B, T, 1)
        u = self.proj_norm(self.proj(r)) * m  # (B, T, D)
        u = u + self.temporal_conv(u.transpose(1, 2)).transpose(1, 2)  # u~
        pooled = (u * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)  # (B, D)
        v = pooled + self.f_temp(pooled)
        numbers = []  # f_stat's input parts, (B, 8) and (B, F)
        if self.use_status:
            if status is None or status.shape != (poses.shape[0], STATUS_DIM):
                got = None if status is None else tuple(status.shape)
                raise ValueError(f"ego_status_input needs the ego status of shape ({poses.shape[0]}, {STATUS_DIM}), "
                                 f"got {got}")
            scale = torch.tensor(STATUS_SCALE, dtype=dtype, device=v.device)  # (8,)
            numbers.append(status.to(device=v.device, dtype=dtype) * scale)
        if self.slot_dim:
            if slots is None or tuple(slots.shape) != (poses.shape[0], self.slot_dim):
                got = None if slots is None else tuple(slots.shape)
                raise ValueError(f"slot_readout needs the stated slot values of shape ({poses.shape[0]}, "
                                 f"{self.slot_dim}), got {got}")
            numbers.append(slots.to(device=v.device, dtype=dtype))
        if numbers:
            v = v + self.f_stat(torch.cat(numbers, dim=-1))
        return v + self.f_out(self.out_norm(v))
