"""Trajectory tokens through one frozen Qwen3-VL decoder layer, against that layer's cached condition K/V.

This is the fast path's only backbone primitive. It uses the layer's own modules (`input_layernorm`,
`self_attn.{q,k,v}_proj`, `q_norm`, `k_norm`, `o_proj`, `post_attention_layernorm`, `mlp`) and writes the
attention out in a few lines, rather than calling the HF layer with a prefix cache, for two reasons:

* **no copies of the condition for N samples per scene.** The M trajectory queries of all N samples of a scene
  are folded into one query block of length N·g·M (g = query heads per KV head), so a single batched matmul reads
  the scene's cached keys (B, kv_heads, Lc, hd) for every sample; a prefix cache would `cat` the condition
  keys per sample and materialise N copies per layer and step;
* **no dependence on HF kwarg churn** (`cache=` vs `past_key_values=`, sdpa's key cropping when the mask is None).

Softmax over [condition keys, trajectory keys] is one softmax over the concatenated logits, so the result is
the joint attention restricted to the trajectory rows, which is exact because condition rows never attend to
trajectory keys (asymmetric mask): the cached condition K/V are exactly what the joint sequence would compute.

Glossary: B scenes, N samples per scene, M trajectory tokens, Lc condition tokens, D hidden, H query heads,
G = H / kv_heads, hd head dim.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import nn


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


def trajectory_rope(rotary_emb: nn.Module, like: torch.Tensor, next_position: torch.Tensor, num_traj: int
                    ) -> Tuple[torch.Tensor, torch.Tensor]:
    """cos/sin (B, M, hd) for text-like trajectory positions p0 + arange(M), equal on all three M-RoPE axes."""
    positions = next_position[:, None] + torch.arange(num_traj, device=next_position.device)  # (B, M)
    cos, sin = rotary_emb(like, positions[None].expand(3, -1, -1))
    return cos, sin


def _softmax_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if dtype in (torch.bfloat16, torch.float16) else dtype


def cached_layer_forward(layer: nn.Module, z: torch.Tensor, rope: Tuple[torch.Tensor, torch.Tensor],
                         cond_keys: torch.Tensor, cond_values: torch.Tensor, cond_bias: torch.Tensor) -> torch.Tensor:
    """One frozen decoder layer on trajectory tokens only.

    Args:
        layer: a stock `Qwen3VLTextDecoderLayer` (frozen).
        z: (B, N, M, D) trajectory hidden states entering the layer.
        rope: (cos, sin), each (B, M, hd), the trajectory positions' rotary tables (shared by the N samples).
        cond_keys, cond_values: (B, kv_heads, Lc, hd) this layer's cached condition K/V (post-RoPE).
        cond_bias: (B, 1, 1, Lc) additive mask over condition keys (0 valid, finfo.min invalid).

    Returns:
        (B, N, M, D) the layer output for the trajectory tokens.
    """
    attn = layer.self_attn
    b, n, m, _ = z.shape
    hd = attn.head_dim
    kvh = cond_keys.shape[1]
    x = layer.input_layernorm(z)
    q = attn.q_proj(x).view(b, n, m, -1, hd)  # (B, N, M, H, hd)
    k = attn.k_proj(x).view(b, n, m, kvh, hd)
    v = attn.v_proj(x).view(b, n, m, kvh, hd)
    if getattr(attn, "q_norm", None) is not None:
        q, k = attn.q_norm(q), attn.k_norm(k)
    q, k, v = q.transpose(2, 3), k.transpose(2, 3), v.transpose(2, 3)  # (B, N, heads, M, hd)
    cos, sin = (t[:, None, None] for t in rope)  # (B, 1, 1, M, hd)
    q = q * cos + rotate_half(q) * sin
    k = k * cos + rotate_half(k) * sin
    g = q.shape[2] // kvh
    q = q.reshape(b, n, kvh, g, m, hd)

    # condition keys: fold (N, G, M) into one query axis; the cached K/V are read, never copied
    q_scene = q.permute(0, 2, 1, 3, 4, 5).reshape(b, kvh, n * g * m, hd)  # (B, kvh, NGM, hd)
    logits_c = torch.matmul(q_scene, cond_keys.transpose(-1, -2)) * attn.scaling + cond_bias  # (B, kvh, NGM, Lc)
    # trajectory keys: per sample, bidirectional among the M tokens
    logits_z = torch.matmul(q, k[:, :, :, None].transpose(-1, -2)) * attn.scaling  # (B, N, kvh, G, M, M)
    logits_z = logits_z.permute(0, 2, 1, 3, 4, 5).reshape(b, kvh, n * g * m, m)  # (B, kvh, NGM, M)
    logits = torch.cat([logits_c, logits_z], dim=-1)
    probs = torch.softmax(logits, dim=-1, dtype=_softmax_dtype(logits.dtype)).to(q.dtype)
    lc = cond_keys.shape[2]
    out_c = torch.matmul(probs[..., :lc], cond_values)  # (B, kvh, NGM, hd)
    out_c = out_c.reshape(b, kvh, n, g, m, hd).permute(0, 2, 1, 3, 4, 5)  # (B, N, kvh, G, M, hd)
    p_z = probs[..., lc:].reshape(b, kvh, n, g, m, m).permute(0, 2, 1, 3, 4, 5)  # (B, N, kvh, G, M, M)
    out_z = torch.matmul(p_z, v[:, :, :, None])  # (B, N, kvh, G, M, hd)
    out = (out_c + out_z).reshape(b, n, kvh * g, m, hd).transpose(2, 3).reshape(b, n, m, kvh * g * hd)
    z = z + attn.o_proj(out)
    return z + layer.mlp(layer.post_attention_layernorm(z))
