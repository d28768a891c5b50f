"""Benchmark: the DiffAdapter's cross-attention as the model computes it, against the same function with the
condition projections folded into the queries (a prototype, not in the model).

`DiffAdapter.condition_memory` projects every condition token: W_c LN(C~), then the keys and values of the
cross-attention. During SFT each step does that for B x Lc rows per adapter, forward and backward. Most of a
demo SFT step is this projection (docs/mini-vlm.md, "What is not done").

With n = the condition normalised without LN's affine, and g, b LN's scale and shift, for one head h:

    key_j   = Wk_h (W_c (g * n_j + b) + b_c) + bk_h
    q . key_j = (q Wk_h W_c diag(g)) . n_j + (a term that does not depend on j, so the softmax drops it)
    sum_j p_j value_j = Wv_h W_c diag(g) (sum_j p_j n_j) + Wv_h (W_c b + b_c) + bv_h

So attention can run over n itself, with (Q, D) queries instead of (Lc, d) keys and values. It is the same
function with different rounding. The benchmark checks that the two outputs agree and times forward + backward
of both on one torch thread, interleaved, and reports the ratio of the medians, measured in the same run. Shapes default to the demo's
agent on the shipped mini-VLM: B = 32 scenes, Lc = 313 condition tokens (290 valid), D = 96, bottleneck d = 128,
4 heads, Q = 8 trajectory tokens.

    python benchmarks/bench_folded_cross_attention.py            # ~10 s
"""
from __future__ import annotations

import argparse
import math
import time

import torch
from torch.nn import functional as F

from diffadapter_agent.model.modules.adapter import DiffAdapter


def folded_cross_attention(adapter: DiffAdapter, query: torch.Tensor, condition: torch.Tensor,
                           bias: torch.Tensor) -> torch.Tensor:
    """`adapter.cross_attn(query, adapter.condition_memory(condition), bias)` with the projections folded into
    the queries. query (B, Q, d), condition (B, Lc, D), bias (B, 1, 1, Lc) -> (B, Q, d)."""
    attn, heads = adapter.cross_attn, adapter.cross_attn.heads
    b, q_len, d = query.shape
    e = d // heads
    normed = F.layer_norm(condition, condition.shape[-1:], eps=adapter.cond_norm.eps)  # (B, Lc, D), no affine
    wc = adapter.cond_proj.weight * adapter.cond_norm.weight  # (d, D): W_c diag(g)
    to_keys = attn.k.weight.view(heads, e, d) @ wc  # (heads, e, D)
    to_values = attn.v.weight.view(heads, e, d) @ wc  # (heads, e, D)
    shift = adapter.cond_proj.weight @ adapter.cond_norm.bias + adapter.cond_proj.bias  # (d,): W_c b + b_c
    value_shift = (attn.v.weight @ shift + attn.v.bias).view(heads, 1, e)
    queries = attn.split(attn.q(query)) @ to_keys  # (B, heads, Q, D)
    keys = normed[:, None].expand(b, heads, *normed.shape[1:])
    context = F.scaled_dot_product_attention(queries, keys, keys, attn_mask=bias, scale=1 / math.sqrt(e))
    out = context @ to_values.transpose(1, 2) + value_shift  # (B, heads, Q, e)
    return attn.out(out.transpose(1, 2).reshape(b, q_len, d))


def _median_times(fns, reps: int) -> list:
    """Median seconds of forward + backward of each function, the reps interleaved (a busy machine slows both)."""
    for fn in fns:
        for _ in range(3):
            fn().sum().backward()
    times = [[] for _ in fns]
    for _ in range(reps):
        for fn, out in zip(fns, times):
            start = time.perf_counter()
            fn().sum().backward()
            out.append(time.perf_counter() - start)
    return [sorted(t)[len(t) // 2] for t in times]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--cond-len", type=int, default=313, help="condition tokens, padded (default: %(default)s)")
    p.add_argument("--valid", type=int, default=290, help="valid condition tokens (default: %(default)s)")
    p.add_argument("--hidden", type=int, default=96)
    p.add_argument("--dim", type=int, default=128)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--queries", type=int, default=8, help="trajectory tokens per scene (default: %(default)s)")
    p.add_argument("--reps", type=int, default=20)
    args = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    adapter = DiffAdapter(args.hidden, dim=args.dim, heads=args.heads, time_dim=32)
    for param in adapter.parameters():  # away from the zero/identity start, so that every term acts
        torch.nn.init.normal_(param, std=0.05)
    condition = torch.randn(args.batch, args.cond_len, args.hidden)
    valid = torch.arange(args.cond_len)[None].expand(args.batch, -1) < args.valid
    bias = torch.where(valid, 0.0, torch.finfo(torch.float32).min)[:, None, None, :]
    query = torch.randn(args.batch, args.queries, args.dim)

    def projected() -> torch.Tensor:
        return adapter.cross_attn(query, adapter.condition_memory(condition), bias)

    def folded() -> torch.Tensor:
        return folded_cross_attention(adapter, query, condition, bias)

    reference = projected()
    diff = (reference - folded()).abs().max().item()
    scale = reference.abs().max().item()
    print(f"outputs agree to {diff:.1e} (largest output {scale:.2f})")
    assert diff <= 1e-5 * max(scale, 1.0), "the folded attention is not the same function"
    t_projected, t_folded = _median_times((projected, folded), args.reps)
    print(f"B = {args.batch}, Lc = {args.cond_len}, D = {args.hidden}, d = {args.dim}, {args.heads} heads, "
          f"Q = {args.queries}; forward + backward of one adapter's cross-attention, one thread:")
    print(f"  projected (the model): {1000 * t_projected:.1f} ms")
    print(f"  folded:                {1000 * t_folded:.1f} ms  (speed-up {t_projected / t_folded:.2f}x)")


if __name__ == "__main__":
    main()
