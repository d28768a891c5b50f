"""Attention masks for the condition stream and the joint [condition, trajectory] sequence.

Masks are built as boolean "may attend" tensors and turned into additive float masks (0 where allowed,
`finfo(dtype).min` where not) with `additive_mask`. Hugging Face's eager attention *adds* the mask to the logits,
so a boolean mask would be silently wrong there; sdpa accepts both. The float mask must be in the query dtype.

Glossary: B batch, Lc condition tokens (padded), M trajectory tokens, L = Lc + M.

The paper's joint mask (eq. asymmetric-joint-mask), rows = queries, columns = keys::

                 condition keys j            trajectory keys j
    condition    M_cond (causal, valid j)    blocked ("asymmetric") | open ("bidirectional" ablation)
    trajectory   open iff j is valid         open (bidirectional among the M tokens)

Padding rows of the condition (invalid queries) attend to themselves only: a fully blocked row is a NaN
hazard (softmax of all -inf after a low-precision cast), and the values of those rows are never read.
"""
from __future__ import annotations

import torch

from diffadapter_agent.model.config import ATTENTION_MODES


def _check_valid(valid: torch.Tensor) -> torch.Tensor:
    if valid.dim() != 2:
        raise ValueError(f"valid must have shape (B, Lc), got {tuple(valid.shape)}")
    return valid.bool()


def additive_mask(allowed: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Bool "may attend" (..., Q, K) -> additive float mask in `dtype` (0 allowed, finfo.min blocked)."""
    zero = torch.zeros((), dtype=dtype, device=allowed.device)
    blocked = torch.full((), torch.finfo(dtype).min, dtype=dtype, device=allowed.device)
    return torch.where(allowed, zero, blocked)


def condition_mask(valid: torch.Tensor) -> torch.Tensor:
    """The VLM's own mask M_cond: causal over valid keys, pad rows see themselves. (B, Lc) -> (B, 1, Lc, Lc)."""
    valid = _check_valid(valid)
    lc = valid.shape[1]
    idx = torch.arange(lc, device=valid.device)
    causal = idx[None, :] <= idx[:, None]  # (Lc, Lc): key j <= query i
    allowed = causal[None] & valid[:, None, :] & valid[:, :, None]  # (B, Lc, Lc) valid query, valid key j <= i
    allowed = allowed | (torch.eye(lc, dtype=torch.bool, device=valid.device)[None] & ~valid[:, :, None])
    return allowed[:, None]


def trajectory_mask(valid: torch.Tensor, num_traj: int) -> torch.Tensor:
    """Rows of the trajectory tokens: valid condition keys + all trajectory keys. -> (B, 1, M, Lc + M)."""
    valid = _check_valid(valid)
    b = valid.shape[0]
    traj = torch.ones(b, num_traj, num_traj, dtype=torch.bool, device=valid.device)
    cond = valid[:, None, :].expand(b, num_traj, valid.shape[1])
    return torch.cat([cond, traj], dim=-1)[:, None]


def joint_mask(valid: torch.Tensor, num_traj: int, mode: str = "asymmetric") -> torch.Tensor:
    """The joint mask of eq. (asymmetric-joint-mask). (B, Lc) -> bool (B, 1, Lc + M, Lc + M).

    `mode="bidirectional"` is the paper's attention ablation: the condition -> trajectory block is opened
    (valid condition queries may read every trajectory token); everything else is unchanged.
    """
    if mode not in ATTENTION_MODES:
        raise ValueError(f"mode ({mode!r}) must be one of {ATTENTION_MODES}")
    valid = _check_valid(valid)
    b, lc = valid.shape
    cond_rows_cond = condition_mask(valid)[:, 0]  # (B, Lc, Lc)
    open_block = mode == "bidirectional"
    cond_rows_traj = valid[:, :, None].expand(b, lc, num_traj) & open_block  # (B, Lc, M)
    cond_rows = torch.cat([cond_rows_cond, cond_rows_traj], dim=-1)  # (B, Lc, L)
    traj_rows = trajectory_mask(valid, num_traj)[:, 0]  # (B, M, L)
    return torch.cat([cond_rows, traj_rows], dim=1)[:, None]
