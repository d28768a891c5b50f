"""DiffAdapter A_l: the layer-specific trajectory update after frozen late layer l (eqs. adapter-temporal-self,
adapter-cross-attn and the text that follows them).

With Z~ (B, N, H, D) the trajectory slice after the frozen layer, C~ (B, Lc, D) that layer's condition states,
g_t (B, D) the history context and s the diffusion step (bottleneck width d = 384, 8 heads by default):

    [a_tmp, b_tmp, a_self, b_self, g_tmp, g_self, g_hist, g_ffn] = MLP_SiLU(sinusoid(s))
    u0 = W_down LN(Z~)
    u1 = u0 + tanh(g_tmp)  ⊙ DWConv3(AdaLN(u0; a_tmp, b_tmp))          AdaLN(x) = LN(x)(1 + a) + b
    u2 = u1 + tanh(g_self) ⊙ SelfAttn(AdaLN(u1; a_self, b_self))        bidirectional over the H waypoints
    u3 = u2 + CrossAttn(LN(u2), W_c LN(C~), W_c LN(C~))                 invalid condition keys excluded
    u4 = u3 + tanh(g_hist) ⊙ MLP_GELU([LN(u3), W_g g_t])                history fusion (absent without history)
    u5 = u4 + tanh(g_ffn)  ⊙ FFN_GELU(LN(u4))
    Z  = Z~ + W_up u5                                                   outer residual

Initialisation (docs/model.md): W_up and the last layer of the step MLP are zero, so a new adapter is exactly
the identity (Z = Z~) with all gates at tanh(0) = 0 and AdaLN reduced to LN, as in adaLN-Zero (DiT) and
zero-initialised LoRA/ControlNet branches; the first optimizer step moves W_up, after which the gates and the
branches receive gradient. The cross-attention has no gate in the paper and none here.

W_c LN(C~) and the cross-attention key/value projections depend only on the scene, not on s or x_s, so
`condition_memory` computes them once per scene and they are shared by the N samples and the denoising steps.
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import torch
from torch import nn
from torch.nn import functional as F

from diffadapter_agent.model.modules.embedding import init_linear_

Memory = Tuple[torch.Tensor, torch.Tensor]  # cross-attention keys and values, each (B, heads, Lc, head_dim)


class AdapterStats(NamedTuple):
    """Per-sample activation statistics of one adapter call (paper, "Layer-wise Dynamic Analysis")."""

    update_rms: torch.Tensor  # (B, N) RMS(dZ), dZ = W_up u5
    input_rms: torch.Tensor  # (B, N) RMS(Z_in), Z_in = Z~
    cross_rms: torch.Tensor  # (B, N) RMS(R_cross), the cross-attention residual in the bottleneck


def _rms(x: torch.Tensor) -> torch.Tensor:
    """RMS over the last two axes (tokens, channels), computed in float64."""
    return x.to(torch.float64).pow(2).mean(dim=(-2, -1)).sqrt()


class BottleneckAttention(nn.Module):
    """Multi-head attention in the adapter bottleneck (own q/k/v/out projections)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.head_dim = dim // heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)

    def split(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, dim) -> (B, heads, L, head_dim)."""
        b, length, _ = x.shape
        return x.view(b, length, self.heads, self.head_dim).transpose(1, 2)

    def keys_values(self, source: torch.Tensor) -> Memory:
        return self.split(self.k(source)), self.split(self.v(source))

    def forward(self, query: torch.Tensor, memory: Memory, bias: Optional[torch.Tensor] = None) -> torch.Tensor:
        """query (B, Q, dim), memory (B, heads, Lk, head_dim) x 2, bias additive (B, 1, 1, Lk) -> (B, Q, dim)."""
        q = self.split(self.q(query))
        keys, values = memory
        out = F.scaled_dot_product_attention(q, keys, values, attn_mask=bias)  # (B, heads, Q, head_dim)
        b, _, length, _ = out.shape
        return self.out(out.transpose(1, 2).reshape(b, length, self.heads * self.head_dim))


def _adaln(x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    return F.layer_norm(x, x.shape[-1:]) * (1 + scale) + shift


class DiffAdapter(nn.Module):
    """One DiffAdapter. Dimensions: D VLM hidden, d bottleneck, time_dim sinusoid width."""

    def __init__(self, hidden_size: int, dim: int = 384, heads: int = 8, time_dim: int = 256,
                 ffn_ratio: float = 4.0, use_history: bool = True, init_std: float = 0.02):
        super().__init__()
        inner = max(1, int(round(dim * ffn_ratio)))
        self.dim = dim
        self.use_history = use_history
        self.n_mod = 8 if use_history else 7
        self.in_norm = nn.LayerNorm(hidden_size)
        self.down = nn.Linear(hidden_size, dim)  # W_down
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, dim), nn.SiLU(), nn.Linear(dim, self.n_mod * dim))
        self.temporal_conv = nn.Conv1d(dim, dim, kernel_size=3, padding=1, groups=dim)
        self.self_attn = BottleneckAttention(dim, heads)
        self.cross_norm = nn.LayerNorm(dim)
        self.cond_norm = nn.LayerNorm(hidden_size)
        self.cond_proj = nn.Linear(hidden_size, dim)  # W_c
        self.cross_attn = BottleneckAttention(dim, heads)
        if use_history:
            self.hist_proj = nn.Linear(hidden_size, dim)  # W_g
            self.hist_norm = nn.LayerNorm(dim)
            self.hist_mlp = nn.Sequential(nn.Linear(2 * dim, inner), nn.GELU(), nn.Linear(inner, dim))
        self.ffn_norm = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, inner), nn.GELU(), nn.Linear(inner, dim))
        self.up = nn.Linear(dim, hidden_size)  # W_up
        init_linear_(self, init_std)
        nn.init.normal_(self.temporal_conv.weight, std=init_std)
        nn.init.zeros_(self.temporal_conv.bias)
        # near-identity start: exact identity output, gates tanh(0) = 0, AdaLN = LN
        nn.init.zeros_(self.up.weight)
        nn.init.zeros_(self.up.bias)
        nn.init.zeros_(self.time_mlp[-1].weight)
        nn.init.zeros_(self.time_mlp[-1].bias)

    def condition_memory(self, condition: torch.Tensor) -> Memory:
        """C~ (B, Lc, D) -> cross-attention keys/values of W_c LN(C~), each (B, heads, Lc, head_dim)."""
        dtype = self.cond_proj.weight.dtype
        return self.cross_attn.keys_values(self.cond_proj(self.cond_norm(condition.to(dtype))))

    def forward(self, z: torch.Tensor, memory: Memory, cond_bias: torch.Tensor, time_features: torch.Tensor,
                history: Optional[torch.Tensor] = None, with_stats: bool = False):
        """Update the trajectory slice.

        Args:
            z: (B, N, H, D) trajectory states after the frozen layer (any dtype; returned in the same dtype).
            memory: `condition_memory(C~)` of the B scenes.
            cond_bias: (B, 1, 1, Lc) additive mask over condition keys (0 valid, finfo.min invalid).
            time_features: (B, N, time_dim) sinusoidal step embedding per sample.
            history: (B, D) g_t per scene, or None when the adapter was built without history fusion.
            with_stats: also return `AdapterStats`.
        """
        b, n, h, _ = z.shape
        dtype = self.down.weight.dtype
        z_in = z.to(dtype)
        mods = self.time_mlp(time_features.to(dtype)).view(b * n, 1, self.n_mod, self.dim).unbind(dim=2)
        a_tmp, b_tmp, a_self, b_self, g_tmp, g_self = mods[:6]
        g_ffn = mods[-1]
        u = self.down(self.in_norm(z_in)).view(b * n, h, self.dim)  # u0 (BN, H, d)
        conv = self.temporal_conv(_adaln(u, a_tmp, b_tmp).transpose(1, 2)).transpose(1, 2)
        u = u + torch.tanh(g_tmp) * conv  # u1
        x = _adaln(u, a_self, b_self)
        u = u + torch.tanh(g_self) * self.self_attn(x, self.self_attn.keys_values(x))  # u2
        # cross-attention: all N·H queries of a scene against that scene's memory (no per-sample copies)
        cross = self.cross_attn(self.cross_norm(u).view(b, n * h, self.dim), memory, cond_bias.to(dtype))
        cross = cross.view(b * n, h, self.dim)
        u = u + cross  # u3
        if self.use_history:
            if history is None:
                raise ValueError("this DiffAdapter fuses history: pass history (B, D)")
            g = self.hist_proj(history.to(dtype))[:, None, None].expand(b, n, h, self.dim).reshape(b * n, h, -1)
            fused = self.hist_mlp(torch.cat([self.hist_norm(u), g], dim=-1))
            u = u + torch.tanh(mods[6]) * fused  # u4
        u = u + torch.tanh(g_ffn) * self.ffn(self.ffn_norm(u))  # u5
        delta = self.up(u).view(b, n, h, -1)  # W_up u5
        out = (z_in + delta).to(z.dtype)
        if not with_stats:
            return out
        stats = AdapterStats(update_rms=_rms(delta), input_rms=_rms(z_in),
                             cross_rms=_rms(cross.view(b, n, h, self.dim)))
        return out, stats
