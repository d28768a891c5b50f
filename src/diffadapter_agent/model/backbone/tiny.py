"""The tiny offline backbone: a real `Qwen3VLForConditionalGeneration`, just small, plus its processor.

Nothing here touches a hub. The architecture is the 8B model's (GQA with q/k-norm, interleaved M-RoPE,
a ViT with 2x2 patch merging and a DeepStack tap), at toy widths:

* text: 4 layers, hidden 64, 4 query heads / 2 KV heads of 16, FFN 128, mrope_section [4, 2, 2];
* vision: 2 blocks, hidden 32, patch 16, merge 2, temporal patch 2, DeepStack tap after ViT block 0
  (added after text layer 0), 8x8 learned position grid;
* tokenizer: a byte-level BPE trained on a fixed set of driving sentences (vocab ~512) with the Qwen special
  tokens; image processor with 4,096-65,536 pixels per image (a 1920x1080 frame becomes 192x320 = 60 tokens).

Weights are reproducible: every tensor is drawn from one seeded `torch.Generator` in parameter-name order
(std 0.08 for matrices, 1 + N(0, 0.05) for norm gains), independent of the global RNG. `main()` saves the
model and processor with `save_pretrained`, so `load_backbone(DIR)` / `from_pretrained(DIR)` work offline::

    diffadapter-tiny-backbone --out /tmp/tiny-qwen3vl
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence, Tuple

import numpy as np
import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, Qwen3VLConfig,
                          Qwen3VLForConditionalGeneration)
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

from diffadapter_agent.model.backbone.processor import ImageOnlyQwen3VLProcessor
from diffadapter_agent.model.backbone.prompt import EgoStatusSample, PlanningSample

SPECIAL_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                  "<|image_pad|>", "<|video_pad|>")
TINY_VOCAB = 512
TINY_SEED = 0
TINY_MIN_PIXELS = 4096  # [px] 64 x 64
TINY_MAX_PIXELS = 65536  # [px] 256 x 256

# A minimal Qwen chat template (explicit '\n', no whitespace trimming, which would eat the newlines).
CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ '<|im_start|>' + message['role'] + '\n' }}"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}{{ '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}"
    "{{ '<|im_end|>\n' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)

_CORPUS = (
    "You are a driving assistant that plans safe and accurate trajectories.",
    "Front camera view. Navigation command: turn left. Navigation command: go straight.",
    "Navigation command: turn right. Navigation command: unknown.",
    "Ego history in the current ego frame, oldest first, x and y in metres, heading in radians.",
    "t-1.5 s: x -6.12, y 0.04, heading 0.01; t-1.0 s; t-0.5 s; t+0.0 s: x 0.00, y 0.00, heading 0.00.",
    "Current velocity 8.25, -0.10 m/s; acceleration 0.31, 0.02 m/s^2.",
    "Plan the ego trajectory for the next 4 seconds.",
    "The vehicle approaches an intersection with pedestrians, a cyclist and a parked car on the right lane.",
    "Keep the lane, yield to oncoming traffic, stop at the red light, follow the route to the roundabout.",
    "0 1 2 3 4 5 6 7 8 9 -0. 0. 1. 2. 3. 4. 5. 6. 7. 8. 9. 10 11 12 13 14 15 16 17 18 19 20 25 30 40 50",
)


def build_tiny_tokenizer(vocab_size: int = TINY_VOCAB) -> PreTrainedTokenizerFast:
    """Byte-level BPE (all 256 bytes, so any text encodes) with the Qwen special tokens at ids 0..6."""
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(list(_CORPUS) * 4, trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    fast.chat_template = CHAT_TEMPLATE
    return fast


def build_tiny_processor(tokenizer: Optional[PreTrainedTokenizerFast] = None, *, patch_size: int = 16
                         ) -> ImageOnlyQwen3VLProcessor:
    tokenizer = tokenizer if tokenizer is not None else build_tiny_tokenizer()
    image_processor = Qwen2VLImageProcessorPil(
        patch_size=patch_size, temporal_patch_size=2, merge_size=2,
        size={"shortest_edge": TINY_MIN_PIXELS, "longest_edge": TINY_MAX_PIXELS},
        image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5])
    return ImageOnlyQwen3VLProcessor(image_processor, tokenizer, chat_template=CHAT_TEMPLATE)


def _special_ids(tokenizer: PreTrainedTokenizerFast) -> dict:
    return {name: tokenizer.convert_tokens_to_ids(tok) for name, tok in (
        ("image_token_id", "<|image_pad|>"), ("video_token_id", "<|video_pad|>"),
        ("vision_start_token_id", "<|vision_start|>"), ("vision_end_token_id", "<|vision_end|>"))}


def tiny_qwen3vl_config(tokenizer: PreTrainedTokenizerFast, *, num_layers: int = 4,
                        attn_implementation: str = "sdpa") -> Qwen3VLConfig:
    ids = _special_ids(tokenizer)
    text = dict(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=num_layers,
                num_attention_heads=4, num_key_value_heads=2, head_dim=16, max_position_embeddings=4096,
                rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [4, 2, 2],
                                 "mrope_interleaved": True},
                pad_token_id=tokenizer.pad_token_id, rms_norm_eps=1e-6)
    vision = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=16, spatial_merge_size=2,
                  temporal_patch_size=2, out_hidden_size=64, num_position_embeddings=64,
                  deepstack_visual_indexes=[0])
    return Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=False,
                         attn_implementation=attn_implementation, **ids)


@torch.no_grad()
def reseed_weights(model: torch.nn.Module, seed: int = TINY_SEED, std: float = 0.08) -> None:
    """Overwrite every parameter from one seeded generator, in name order (reproducible, RNG-independent)."""
    gen = torch.Generator().manual_seed(seed)
    for name, param in sorted(model.named_parameters(), key=lambda item: item[0]):
        noise = torch.randn(param.shape, generator=gen, dtype=torch.float32)
        if "norm" in name and param.dim() == 1:
            value = 1.0 + 0.05 * noise
        elif param.dim() == 1:
            value = 0.02 * noise
        else:
            value = std * noise
        param.copy_(value.to(param.dtype))


def build_tiny_backbone(seed: int = TINY_SEED, *, num_layers: int = 4, dtype: torch.dtype = torch.float32,
                        attn_implementation: str = "sdpa"
                        ) -> Tuple[Qwen3VLForConditionalGeneration, ImageOnlyQwen3VLProcessor]:
    """The tiny VLM (eval mode, `dtype`) and its processor; the same `seed` gives the same weights."""
    processor = build_tiny_processor()
    config = tiny_qwen3vl_config(processor.tokenizer, num_layers=num_layers, attn_implementation=attn_implementation)
    model = Qwen3VLForConditionalGeneration(config)
    reseed_weights(model, seed)
    return model.to(dtype).eval(), processor


def build_tiny_qwen25_backbone(seed: int = TINY_SEED, *, num_layers: int = 4, dtype: torch.dtype = torch.float32
                               ) -> Tuple[Qwen2_5_VLForConditionalGeneration, ImageOnlyQwen3VLProcessor]:
    """A tiny Qwen2.5-VL (q/k/v biases, no q/k-norm, chunked M-RoPE [2, 3, 3], patch 14, windowed ViT, no
    DeepStack) with the same tokenizer, for checking that the wrapper is not Qwen3-specific."""
    processor = build_tiny_processor(patch_size=14)
    tok = processor.tokenizer
    text = dict(vocab_size=len(tok), hidden_size=64, intermediate_size=128, num_hidden_layers=num_layers,
                num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=4096,
                rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]},
                pad_token_id=tok.pad_token_id, bos_token_id=None, eos_token_id=tok.eos_token_id)
    vision = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=14, spatial_merge_size=2,
                  temporal_patch_size=2, out_hidden_size=64, window_size=56, fullatt_block_indexes=[1])
    config = Qwen2_5_VLConfig(text_config=text, vision_config=vision, attn_implementation="sdpa",
                              tie_word_embeddings=False, bos_token_id=None, eos_token_id=tok.eos_token_id,
                              **_special_ids(tok))
    model = Qwen2_5_VLForConditionalGeneration(config)
    reseed_weights(model, seed)
    return model.to(dtype).eval(), processor


def save_tiny_backbone(out_dir, seed: int = TINY_SEED, *, num_layers: int = 4) -> Path:
    """Write the tiny model (safetensors) and processor files to `out_dir`; returns the directory."""
    out = Path(out_dir)
    model, processor = build_tiny_backbone(seed, num_layers=num_layers)
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out


def random_planning_samples(num: int, seed: int = 0, sizes: Sequence[Tuple[int, int]] = ((64, 96), (96, 128)),
                            ) -> list:
    """`num` reproducible synthetic `PlanningSample`s (random image, command, 4 ego statuses) for tests and demos.

    Image sizes cycle through `sizes` (H, W) [px]; poses are a noisy straight drive ending at the origin.
    """
    rng = np.random.default_rng(seed)
    samples = []
    for i in range(num):
        h, w = sizes[i % len(sizes)]
        speed = rng.uniform(0.0, 12.0)
        statuses = []
        for k in range(4):
            back = (3 - k) * 0.5 * speed  # [m] distance travelled since history frame k
            pose = np.array([-back, rng.normal(0, 0.1) * (3 - k), rng.normal(0, 0.02) * (3 - k)])
            statuses.append(EgoStatusSample(pose, np.array([speed, rng.normal(0, 0.1)]), rng.normal(0, 0.5, 2)))
        command = np.zeros(4)
        command[rng.integers(0, 4)] = 1.0
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        samples.append(PlanningSample(image=image, command=command, statuses=tuple(statuses)))
    return samples


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Write the tiny offline Qwen3-VL backbone to a directory.

    Example:
        diffadapter-tiny-backbone --out /tmp/tiny-qwen3vl --seed 0
    """
    parser = argparse.ArgumentParser(prog="diffadapter-tiny-backbone", description=main.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="output directory (created if missing)")
    parser.add_argument("--seed", type=int, default=TINY_SEED, help="weight seed (default %(default)s)")
    parser.add_argument("--num-layers", type=int, default=4, help="text decoder layers (default %(default)s)")
    args = parser.parse_args(argv)
    if args.num_layers < 2:
        print("diffadapter-tiny-backbone: error: --num-layers must be >= 2 (one DeepStack layer + one late layer)",
              file=sys.stderr)
        return 2
    try:
        out = save_tiny_backbone(args.out, args.seed, num_layers=args.num_layers)
    except OSError as exc:
        print(f"diffadapter-tiny-backbone: error: cannot write {args.out!r}: {exc}", file=sys.stderr)
        return 1
    print(f"wrote tiny Qwen3-VL backbone to {out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
