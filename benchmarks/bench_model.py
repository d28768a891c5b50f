"""Benchmark: 5-step sampling latency with three condition-caching strategies, and the training-step cost.

Every figure is a ratio to a baseline measured in the same run, on the same machine (no absolute targets):

* **one condition forward** (`model.encode_condition`: the stock VLM forward over the condition, keeping the late
  layers' K/V and hidden states) is the unit of the latency table. Per sample, 5 deterministic x0-projection steps:

  (i)   **no cache**: every step re-runs the backbone over condition + trajectory (early layers over the condition,
        then the late K layers over [condition, trajectory] under the asymmetric mask);
  (ii)  **paper's cache**: the early layers' output C^{L-K} is computed once; every step re-runs the late K
        layers over [condition, trajectory] (the joint path, `predict_eps_joint`);
  (iii) **per-layer cache** (fast path): one condition forward keeps every late layer's K/V; every step runs only
        the 8 trajectory tokens through the late layers (`predict_eps`).

  Goal: (iii) <= 1.10x one condition forward; the three give the same trajectories (fp32, <= 1e-5, same noise).
* **training step** (DDPM loss, forward + backward, no optimizer step) at one condition length: the fast path
  (condition forward under no_grad, trajectory path with grad) vs joint backprop (early layers under no_grad,
  the late layers with grad over [condition, trajectory]). Goal: >= 3x at 1024 condition tokens, for the part
  that carries gradients; the whole step (condition part included) is reported too.

Backbones: the tiny offline Qwen3-VL (`backbone.tiny`) and a "mid" Qwen3-VL with the 8B model's widths (hidden
4096, 32 heads, 8 KV heads, head_dim 128, FFN 12288) but few text layers, random weights and a small vocabulary.
The condition is text-only, random token ids of the given length (timing does not depend on the content). The
trainable modules are perturbed away from their near-identity initialisation so that the adapters act.

Usage (CPU here; the same script on a GPU with --device cuda):

    python benchmarks/bench_model.py --quick                       # ~1-2 min on 2 cores
    python benchmarks/bench_model.py --out-md /tmp/bench.md        # full: tiny + mid, Lc 256/1024/2048
    python benchmarks/bench_model.py --device cuda --mid-layers 8 --mid-late 4 --reps 5
    python benchmarks/bench_model.py --device cuda --dtype float32 --check-equality 1e-5   # fails loudly

`benchmarks/gpu_check.sh` runs both on a GPU together with the training and evaluation CLIs.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import torch
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

from diffadapter_agent.model.backbone.prompt import ConditionFeatures
from diffadapter_agent.model.backbone.tiny import build_tiny_backbone
from diffadapter_agent.model.backbone.wrapper import QwenVLBackbone
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.diffusion import NoiseSchedule, SamplerConfig, denoising_loss, sample
from diffadapter_agent.model.vla import DiffAdapterVLA

MID_VOCAB = 2048  # token rows of the mid backbone (text-only condition; the vocabulary size does not matter)


# ------------------------------------------------------------------------------------------------ building
def mid_backbone_config(num_layers: int) -> Qwen3VLConfig:
    """8B text widths, ``num_layers`` layers, a one-block vision tower (unused: the condition is text-only)."""
    text = dict(vocab_size=MID_VOCAB, hidden_size=4096, intermediate_size=12288, num_hidden_layers=num_layers,
                num_attention_heads=32, num_key_value_heads=8, head_dim=128, max_position_embeddings=8192,
                rms_norm_eps=1e-6, rope_parameters={"rope_type": "default", "rope_theta": 5_000_000.0,
                                                    "mrope_interleaved": True, "mrope_section": [24, 20, 20]})
    vision = dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=16, spatial_merge_size=2,
                  temporal_patch_size=2, out_hidden_size=4096, num_position_embeddings=64,
                  deepstack_visual_indexes=[0])
    return Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=False,
                         attn_implementation="sdpa", image_token_id=MID_VOCAB - 1, video_token_id=MID_VOCAB - 2,
                         vision_start_token_id=MID_VOCAB - 3, vision_end_token_id=MID_VOCAB - 4)


def build_model(size: str, mid_layers: int, mid_late: int, dtype: str, device: str, seed: int) -> DiffAdapterVLA:
    torch.manual_seed(seed)
    if size == "tiny":
        vlm, processor = build_tiny_backbone(seed)
        config = DiffAdapterConfig.tiny(dtype=dtype)
    else:
        vlm, processor = Qwen3VLForConditionalGeneration(mid_backbone_config(mid_layers)), None
        config = DiffAdapterConfig(num_late_layers=mid_late, dtype=dtype)
    model = DiffAdapterVLA(QwenVLBackbone(vlm.eval(), processor), config).to(device)
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():  # move the adapters off their identity initialisation (zero up-projection)
        for p in model.trainable_parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=gen).to(p))
    return model.eval()


def text_features(vocab: int, length: int, history_length: int, seed: int) -> ConditionFeatures:
    """One text-only condition of ``length`` tokens (random ids), explicit 1D positions on all M-RoPE axes."""
    gen = torch.Generator().manual_seed(seed)
    ids = torch.randint(8, vocab - 8, (1, length), generator=gen)
    pos = torch.arange(length)[None, None].expand(3, 1, length).contiguous()
    hist = torch.stack([torch.linspace(-6.0, 0.0, history_length), torch.zeros(history_length),
                        torch.zeros(history_length)], dim=-1)[None].double()
    return ConditionFeatures(input_ids=ids, attention_mask=torch.ones_like(ids), mm_token_type_ids=torch.zeros_like(ids),
                             pixel_values=None, image_grid_thw=None, position_ids=pos, history_poses=hist,
                             history_valid=torch.ones(1, history_length, dtype=torch.bool))


class _StopAtSplit(Exception):
    pass


@torch.no_grad()
def early_hidden(model: DiffAdapterVLA, feats: ConditionFeatures) -> torch.Tensor:
    """C^{L-K}: the stock VLM forward stopped at the first late layer (its input, after any DeepStack add)."""
    captured: list[torch.Tensor] = []

    def stop(_module, args, kwargs):
        captured.append(args[0] if args else kwargs["hidden_states"])
        raise _StopAtSplit

    handle = model.backbone.layers[model.split].register_forward_pre_hook(stop, with_kwargs=True)
    try:
        model.backbone.vlm.model(input_ids=feats.input_ids, attention_mask=feats.attention_mask,
                                 position_ids=feats.position_ids, mm_token_type_ids=feats.mm_token_type_ids,
                                 use_cache=False)
    except _StopAtSplit:
        pass
    finally:
        handle.remove()
    return captured[0]


# ------------------------------------------------------------------------------------------------- timing
def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


WALL_CLOCK = False  # set by --wall-clock


def _clock(device: str) -> Callable[[], float]:
    """Process CPU time on the CPU (robust to being descheduled on a shared machine), wall time on a GPU."""
    return time.perf_counter if (WALL_CLOCK or device != "cpu") else time.process_time


def timed(fn: Callable[[], object], device: str, reps: int, warmup: int = 0) -> tuple[float, object]:
    """Min time [s] over ``reps`` runs (after ``warmup`` untimed runs) and the last result (inf if reps = 0)."""
    clock = _clock(device)
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(reps):
        _sync(device)
        t0 = clock()
        out = fn()
        _sync(device)
        times.append(clock() - t0)
    return (min(times) if times else float("inf")), out


@dataclass
class LatencyRow:
    size: str
    length: int
    num_layers: int
    num_late: int
    condition_s: float
    early_s: float
    no_cache_s: float
    paper_cache_s: float
    per_layer_s: float
    step_joint_s: float
    step_fast_s: float
    diff_no_cache: float
    diff_paper_cache: float
    no_cache_composite: bool

    def ratios(self) -> tuple[float, float, float]:
        c = self.condition_s
        return self.no_cache_s / c, self.paper_cache_s / c, self.per_layer_s / c

    def projected_8b_ratio(self, steps: int, layers: int = 36, late: int = 12) -> float:
        """(iii) extrapolated to L = 36, K = 12: per-layer condition and per-late-layer step costs scaled."""
        per_layer_condition = self.condition_s / self.num_layers
        per_late_step = self.step_fast_s / self.num_late
        return 1.0 + steps * late * per_late_step / (layers * per_layer_condition)


def latency(model: DiffAdapterVLA, size: str, length: int, steps: int, reps: int, device: str, seed: int,
            full_no_cache: bool) -> LatencyRow:
    schedule = NoiseSchedule()
    cfg = SamplerConfig(num_steps=steps)
    feats = text_features(model.backbone.text_model.embed_tokens.num_embeddings, length,
                          model.config.history_length, seed).to(device)
    dtype = model.config.trainable_torch_dtype
    x_T = torch.randn(1, model.config.num_future_poses, model.config.pose_dim,
                      generator=torch.Generator().manual_seed(seed), dtype=torch.float32).to(device, dtype)
    warm = 1 if full_no_cache else 0  # the cheap (tiny) configuration gets untimed warm-up runs
    with torch.no_grad():
        base = model.encode_condition(feats)  # positions, validity, g_t for (i)/(ii) (not timed)

        def run_no_cache():
            def eps_fn(x, s):
                return model.predict_eps_joint(replace(base, split_hidden=early_hidden(model, feats)), x, s)
            return sample(eps_fn, schedule, x_T, cfg).trajectory

        def run_paper_cache():
            cache = replace(base, split_hidden=early_hidden(model, feats))
            return sample(lambda x, s: model.predict_eps_joint(cache, x, s), schedule, x_T, cfg).trajectory

        def run_per_layer():
            cache = model.prepare_adapter_memory(model.encode_condition(feats))
            return sample(lambda x, s: model.predict_eps(cache, x, s), schedule, x_T, cfg).trajectory

        # The unit and the figure the goal is about are timed in alternation, so that both minima come from the
        # same stretch of (shared-machine) time; at least 3 pairs.
        timed(lambda: model.encode_condition(feats), device, 0, warmup=1)
        pairs = [(timed(lambda: model.encode_condition(feats), device, 1), timed(run_per_layer, device, 1))
                 for _ in range(max(reps, 3))]
        t_cond = min(c for (c, _), _ in pairs)
        t_fast, traj_fast = min((f for _, f in pairs), key=lambda item: item[0])
        t_early, h_early = timed(lambda: early_hidden(model, feats), device, reps, warmup=warm)
        if not torch.equal(h_early, base.split_hidden):
            raise RuntimeError("the early pass does not reproduce the condition stream's C^{L-K} bitwise")
        t_paper, traj_paper = timed(run_paper_cache, device, reps)
        if full_no_cache:
            t_none, traj_none = timed(run_no_cache, device, reps)
        else:  # (i) = (ii) plus (steps - 1) more early passes, which reproduce C^{L-K} bitwise (checked above)
            t_none, traj_none = t_paper + (steps - 1) * t_early, traj_paper
        cache = model.prepare_adapter_memory(base)
        s = torch.full((1,), 40, device=device)
        t_step_fast, _ = timed(lambda: model.predict_eps(cache, x_T, s), device, reps + 2, warmup=1)
    return LatencyRow(size, length, model.backbone.num_layers, model.config.num_late_layers, t_cond, t_early,
                      t_none, t_paper, t_fast, (t_paper - t_early) / steps, t_step_fast,
                      float((traj_fast - traj_none).abs().max()), float((traj_fast - traj_paper).abs().max()),
                      not full_no_cache)


@dataclass
class TrainRow:
    size: str
    length: int
    fast_total_s: float
    joint_total_s: float
    fast_grad_s: float
    joint_grad_s: float
    grad_diff: float


def training_step(model: DiffAdapterVLA, size: str, length: int, reps: int, device: str, seed: int) -> TrainRow:
    schedule = NoiseSchedule()
    feats = text_features(model.backbone.text_model.embed_tokens.num_embeddings, length,
                          model.config.history_length, seed).to(device)
    dtype = model.config.trainable_torch_dtype
    x0 = (torch.rand(1, model.config.num_future_poses, model.config.pose_dim,
                     generator=torch.Generator().manual_seed(seed)) * 2 - 1).to(device, dtype)
    x_t, t, eps = schedule.training_pair(x0, torch.Generator().manual_seed(seed))
    params = model.trainable_parameters()
    model.train()
    with torch.no_grad():
        base = model.encode_condition(feats)
        split_hidden = early_hidden(model, feats)

    def history():
        if model.history_encoder is None:
            return None
        return model.history_encoder(feats.history_poses, feats.history_valid, feats.history_rho)

    def backward(loss):
        loss.backward()
        grads = [p.grad.detach().clone() for p in params]
        model.zero_grad(set_to_none=True)
        return grads

    def fast_total():
        return backward(denoising_loss(model.predict_eps(model.encode_condition(feats), x_t, t), eps))

    def joint_total():
        cache = replace(base, split_hidden=early_hidden(model, feats), history=history())
        return backward(denoising_loss(model.predict_eps_joint(cache, x_t, t), eps))

    def fast_grad():
        return backward(denoising_loss(model.predict_eps(replace(base, history=history()), x_t, t), eps))

    def joint_grad():
        cache = replace(base, split_hidden=split_hidden, history=history())
        return backward(denoising_loss(model.predict_eps_joint(cache, x_t, t), eps))

    t_fast_grad, g_fast = timed(fast_grad, device, reps + 1, warmup=1)
    t_joint_grad, g_joint = timed(joint_grad, device, reps)
    t_fast_total, _ = timed(fast_total, device, reps)
    t_joint_total, _ = timed(joint_total, device, reps)
    model.eval()
    diff = max(float((a - b).abs().max()) for a, b in zip(g_fast, g_joint))
    return TrainRow(size, length, t_fast_total, t_joint_total, t_fast_grad, t_joint_grad, diff)


# ------------------------------------------------------------------------------------------------- output
def markdown(latency_rows: list[LatencyRow], train_rows: list[TrainRow], meta: dict) -> str:
    lines = [f"Device: {meta['device']} ({meta['device_name']}), dtype {meta['dtype']}, torch {meta['torch']}, "
             f"{meta['threads']} thread(s), {meta['clock']}; {meta['steps']} x0-projection steps, batch 1, min of {meta['reps']} run(s)."]
    if latency_rows:
        lines += ["", "Sampling latency per sample, as a ratio to one condition forward (absolute seconds in brackets):",
                  "", "| backbone | Lc | condition fwd | (i) no cache | (ii) paper's cache | (iii) per-layer cache | "
                  "one step: joint / fast | max abs diff (iii) vs (i) / (ii) | (iii) projected to L=36, K=12 |",
                  "|---|---|---|---|---|---|---|---|---|"]
    for r in latency_rows:
        a, b, c = r.ratios()
        star = "*" if r.no_cache_composite else ""
        lines.append(f"| {r.size} | {r.length} | 1.00 ({r.condition_s:.3f} s) | {a:.2f}x{star} ({r.no_cache_s:.3f} s) | "
                     f"{b:.2f}x ({r.paper_cache_s:.3f} s) | **{c:.3f}x** ({r.per_layer_s:.3f} s) | "
                     f"{r.step_joint_s / r.step_fast_s:.1f}x ({r.step_fast_s * 1e3:.1f} ms fast) | "
                     f"{r.diff_no_cache:.1e} / {r.diff_paper_cache:.1e} | {r.projected_8b_ratio(meta['steps']):.3f}x |")
    if any(r.no_cache_composite for r in latency_rows):
        lines += ["", "\\* (i) composed as (ii) + (steps − 1) early passes (each timed; the early pass reproduces "
                  "C^{L-K} bitwise, so the trajectory equals (ii)'s); `--full-no-cache` runs it end to end."]
    if train_rows:
        lines += ["", "Training step (DDPM loss, forward + backward), joint backprop time / fast-path time:", "",
                  "| backbone | Lc | gradient part: fast | gradient part: joint | **joint / fast** | "
                  "whole step: fast | whole step: joint | joint / fast | max abs grad diff |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in train_rows:
            lines.append(f"| {r.size} | {r.length} | {r.fast_grad_s:.3f} s | {r.joint_grad_s:.3f} s | "
                         f"**{r.joint_grad_s / r.fast_grad_s:.1f}x** | {r.fast_total_s:.3f} s | "
                         f"{r.joint_total_s:.3f} s | {r.joint_total_s / r.fast_total_s:.2f}x | {r.grad_diff:.1e} |")
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="cpu or cuda (default %(default)s)")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float64"])
    p.add_argument("--sizes", nargs="+", default=["tiny", "mid"], choices=["tiny", "mid"])
    p.add_argument("--lengths", nargs="+", type=int, default=[256, 1024, 2048], help="condition lengths Lc")
    p.add_argument("--mid-layers", type=int, default=3, help="text layers of the mid backbone (default %(default)s)")
    p.add_argument("--mid-late", type=int, default=2, help="K for the mid backbone (default %(default)s)")
    p.add_argument("--steps", type=int, default=5, help="denoising steps (default %(default)s)")
    p.add_argument("--reps", type=int, default=None, help="timed runs per figure (default: 5 tiny, 1 mid)")
    p.add_argument("--train-length", type=int, default=1024, help="Lc of the training-step comparison")
    p.add_argument("--no-train", action="store_true", help="skip the training-step comparison")
    p.add_argument("--no-latency", action="store_true", help="skip the sampling-latency table")
    p.add_argument("--full-no-cache", action="store_true",
                   help="run (i) end to end for the mid backbone too (default: tiny only; mid composes it)")
    p.add_argument("--quick", action="store_true", help="Lc 256 and 1024 only, one run per figure")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: 1 on cpu, torch's default on cuda). On a shared, oversubscribed "
                        "machine two OpenMP threads wait on each other at every barrier and the timings become erratic")
    p.add_argument("--wall-clock", action="store_true",
                   help="time CPU runs by wall clock instead of process CPU time (the default on cpu, since the "
                        "wall clock on a shared machine mostly measures the other jobs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-md", type=Path, help="also write the markdown tables here")
    p.add_argument("--out-json", type=Path, help="also write the raw figures here")
    p.add_argument("--check-equality", type=float, metavar="TOL",
                   help="exit 1 when (iii)'s trajectory differs from (i) or (ii) by more than TOL (the fp32 goal: "
                        "1e-5)")
    args = p.parse_args(argv)
    if args.quick:
        args.lengths = [n for n in args.lengths if n <= 1024] or [256]
        args.reps = 1 if args.reps is None else args.reps
    if args.reps is not None and args.reps < 1:
        p.error(f"--reps must be >= 1, got {args.reps}")
    if args.mid_late >= args.mid_layers:
        p.error(f"--mid-late ({args.mid_late}) must be smaller than --mid-layers ({args.mid_layers})")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error("--device cuda requested but torch.cuda.is_available() is False")
    return args


def main(argv: list[str] | None = None) -> int:
    global WALL_CLOCK
    args = parse_args(argv)
    WALL_CLOCK = args.wall_clock
    if args.threads is not None or args.device == "cpu":
        torch.set_num_threads(args.threads or 1)
    lat_rows: list[LatencyRow] = []
    train_rows: list[TrainRow] = []
    for size in args.sizes:
        reps = args.reps if args.reps is not None else (5 if size == "tiny" else 1)
        model = build_model(size, args.mid_layers, args.mid_late, args.dtype, args.device, args.seed)
        label = size if size == "tiny" else f"mid ({args.mid_layers} layers, K={args.mid_late})"
        if size == "tiny":
            label = f"tiny ({model.backbone.num_layers} layers, K={model.config.num_late_layers})"
        for length in ([] if args.no_latency else args.lengths):
            row = latency(model, label, length, args.steps, reps, args.device, args.seed,
                          full_no_cache=size == "tiny" or args.full_no_cache)
            lat_rows.append(row)
            a, b, c = row.ratios()
            print(f"[latency] {label} Lc={length}: cond {row.condition_s:.3f}s  (i) {a:.2f}x  (ii) {b:.2f}x  "
                  f"(iii) {c:.3f}x  diff {row.diff_no_cache:.1e}/{row.diff_paper_cache:.1e}", flush=True)
        if not args.no_train:
            tr = training_step(model, label, args.train_length, reps, args.device, args.seed)
            train_rows.append(tr)
            print(f"[train] {label} Lc={args.train_length}: grad part joint/fast "
                  f"{tr.joint_grad_s / tr.fast_grad_s:.1f}x, whole step {tr.joint_total_s / tr.fast_total_s:.2f}x, "
                  f"grad diff {tr.grad_diff:.1e}", flush=True)
        del model
    meta = dict(device=args.device, dtype=args.dtype, clock="wall" if (args.wall_clock or args.device != "cpu")
                else "process CPU time", torch=torch.__version__, threads=torch.get_num_threads(),
                steps=args.steps, reps=args.reps if args.reps is not None else "5 (tiny) / 1 (mid)",
                device_name=(torch.cuda.get_device_name() if args.device.startswith("cuda")
                             else platform.processor() or platform.machine()))
    md = markdown(lat_rows, train_rows, meta)
    print()
    print(md)
    if args.out_md:
        args.out_md.write_text(md + "\n")
    if args.out_json:
        args.out_json.write_text(json.dumps(dict(meta=meta, latency=[vars(r) for r in lat_rows],
                                                 training=[vars(r) for r in train_rows]), indent=2))
    worst = max((r.ratios()[2] for r in lat_rows), default=0.0)
    print(f"\nworst (iii) ratio {worst:.3f}x (goal <= 1.10x); "
          f"median {statistics.median([r.ratios()[2] for r in lat_rows]):.3f}x" if lat_rows else "")
    if args.check_equality is not None:
        bad = [f"{r.size} Lc={r.length}: {max(r.diff_no_cache, r.diff_paper_cache):.1e}" for r in lat_rows
               if not max(r.diff_no_cache, r.diff_paper_cache) <= args.check_equality]
        if bad:
            print(f"bench_model: error: (iii) differs from (i)/(ii) by more than {args.check_equality:g}: "
                  + "; ".join(bad), file=sys.stderr)
            return 1
        print(f"equality: (iii) = (i) = (ii) within {args.check_equality:g} in all {len(lat_rows)} rows")
    return 0


if __name__ == "__main__":
    sys.exit(main())
