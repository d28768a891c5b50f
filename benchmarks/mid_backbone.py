"""Write a "mid" Qwen3-VL backbone directory: the 8B model's text widths, few layers, random weights.

For GPU checks of the training and evaluation CLIs (`benchmarks/gpu_check.sh`), which take a backbone directory
(`--backbone DIR`, `load_backbone(DIR)`). Built like `diffadapter_agent.model.backbone.tiny` (a real
`Qwen3VLForConditionalGeneration` from a config, saved with `save_pretrained` together with the tiny offline
tokenizer and image processor), but with

* text: hidden 4096, 32 query heads / 8 KV heads of 128, FFN 12288 (Qwen3-VL-8B / Cosmos-Reason2-8B), interleaved
  M-RoPE [24, 20, 20], `--layers` layers (default 6: 1.2 B parameters, 2.4 GB in bf16);
* vision: 2 blocks of width 64 with a DeepStack tap after block 0 (added after text layer 0), merged into 4096;
* tokenizer and image processor: the tiny ones (vocabulary ~512, 4,096-65,536 pixels per image).

`--hidden 256` gives a CPU-sized model of the same shape rules (2 query heads / 1 KV head of 128) for dry runs.
Weights: transformers' own initialisation (normal, std 0.02) under `torch.manual_seed(--seed)`::

    python benchmarks/mid_backbone.py --out /tmp/mid-qwen3vl --layers 6 --dtype bfloat16
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

from diffadapter_agent.model.backbone.tiny import _special_ids, build_tiny_processor
from diffadapter_agent.model.config import resolve_dtype

HEAD_DIM = 128  # the 8B model's head width; M-RoPE sections [24, 20, 20] cover its 64 rotary pairs


def mid_config(tokenizer, num_layers: int, hidden: int) -> Qwen3VLConfig:
    """Qwen3-VL config with `hidden`-wide text layers (heads of 128, 4 query heads per KV head, FFN 3x)."""
    if hidden % HEAD_DIM:
        raise ValueError(f"--hidden ({hidden}) must be a multiple of {HEAD_DIM}")
    heads = hidden // HEAD_DIM
    text = dict(vocab_size=len(tokenizer), hidden_size=hidden, intermediate_size=3 * hidden,
                num_hidden_layers=num_layers, num_attention_heads=heads, num_key_value_heads=max(1, heads // 4),
                head_dim=HEAD_DIM, max_position_embeddings=8192, rms_norm_eps=1e-6,
                rope_parameters={"rope_type": "default", "rope_theta": 5_000_000.0, "mrope_section": [24, 20, 20],
                                 "mrope_interleaved": True},
                pad_token_id=tokenizer.pad_token_id)
    vision = dict(depth=2, hidden_size=64, intermediate_size=128, num_heads=2, patch_size=16, spatial_merge_size=2,
                  temporal_patch_size=2, out_hidden_size=hidden, num_position_embeddings=64,
                  deepstack_visual_indexes=[0])
    return Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=False,
                         attn_implementation="sdpa", **_special_ids(tokenizer))


def write_mid_backbone(out: Path, num_layers: int = 6, hidden: int = 4096, dtype: str = "bfloat16",
                       seed: int = 0) -> Path:
    processor = build_tiny_processor()
    config = mid_config(processor.tokenizer, num_layers, hidden)
    torch.manual_seed(seed)
    model = Qwen3VLForConditionalGeneration(config).to(resolve_dtype(dtype)).eval()
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="directory to write (created if missing)")
    p.add_argument("--layers", type=int, default=6, help="text layers (default %(default)s; >= 2)")
    p.add_argument("--hidden", type=int, default=4096, help="text hidden width (default %(default)s, the 8B model's)")
    p.add_argument("--dtype", default="bfloat16", help="stored dtype (default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.layers < 2:
        p.error("--layers must be >= 2 (one DeepStack layer + one late layer)")
    started = time.perf_counter()
    try:
        out = write_mid_backbone(args.out, args.layers, args.hidden, args.dtype, args.seed)
    except (OSError, ValueError) as err:
        print(f"mid_backbone: error: {err}", file=sys.stderr)
        return 1
    n = sum(f.stat().st_size for f in out.glob("*.safetensors"))
    print(f"wrote a {args.layers}-layer, {args.hidden}-wide Qwen3-VL ({n / 1e9:.2f} GB of {args.dtype} weights) "
          f"to {out} in {time.perf_counter() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
