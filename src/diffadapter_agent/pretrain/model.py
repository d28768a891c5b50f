"""The mini driving-VLM: a real `Qwen3VLForConditionalGeneration` at small widths, its tokenizer and processor.

Architecture (`MiniVLMConfig`, defaults): text 6 layers, hidden 96, 4 query / 2 KV heads of 24, FFN 256,
interleaved M-RoPE [6, 3, 3]; vision 3 blocks, hidden 64, patch 16, 2x2 merge, DeepStack tap after ViT block 1
(added after text layer 0), a 24x24 learned position grid. The processor bounds an image to
`max_pixels`: a 640x360 CAM_F0 frame becomes 352x192 pixels, 22x12 patches, 66 image tokens (a car 20 m ahead
is ~27 px wide there; a lit signal lamp ~2 px).

The byte-level BPE tokenizer is trained on the QA corpus (`qa.corpus`) plus the planner's prompt sentences, so
both are a few tokens per word; for the "slots" question set the 12 scene-slot and 20 bin tokens are appended as
special tokens. The tokenizer and the model are pure functions of the config (and the seed).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Tuple

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import PreTrainedTokenizerFast, Qwen3VLConfig, Qwen3VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

from diffadapter_agent.model.backbone.processor import ImageOnlyQwen3VLProcessor
from diffadapter_agent.model.backbone.slots import BIN_TOKENS, SLOT_TOKENS
from diffadapter_agent.model.backbone.tiny import _CORPUS, CHAT_TEMPLATE, SPECIAL_TOKENS, _special_ids

from .qa import PLANNER_SETS, QUESTION_SETS, corpus


@dataclass(frozen=True)
class MiniVLMConfig:
    vocab_size: int = 768  # BPE target size (special tokens included)
    hidden_size: int = 96
    intermediate_size: int = 256
    num_layers: int = 6  # text decoder layers (K can be swept over 1..5)
    num_heads: int = 4
    num_kv_heads: int = 2
    head_dim: int = 24
    mrope_section: Tuple[int, int, int] = (6, 3, 3)  # sums to head_dim / 2
    vision_depth: int = 3
    vision_hidden: int = 64
    vision_heads: int = 4
    vision_intermediate: int = 192
    deepstack_indexes: Tuple[int, ...] = (1,)
    position_grid: int = 576  # learned ViT position embeddings (24 x 24, bilinearly resampled)
    min_pixels: int = 4096  # [px]
    max_pixels: int = 76800  # [px] 640x360 -> 352x192 (66 image tokens)
    questions: str = "binned"  # the QA set (`qa.QUESTION_SETS`) whose text the tokenizer is trained on

    def __post_init__(self) -> None:
        if 2 * sum(self.mrope_section) != self.head_dim:
            raise ValueError(f"mrope_section {self.mrope_section} must sum to head_dim / 2 ({self.head_dim // 2})")
        if self.num_layers < 2:
            raise ValueError("num_layers must be >= 2")
        if self.questions not in QUESTION_SETS:
            raise ValueError(f"questions must be one of {sorted(QUESTION_SETS)}, got {self.questions!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def build_tokenizer(cfg: MiniVLMConfig) -> PreTrainedTokenizerFast:
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=cfg.vocab_size, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(list(corpus(cfg.questions)) * 4 + list(_CORPUS) * 4, trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    fast.chat_template = CHAT_TEMPLATE
    if cfg.questions in PLANNER_SETS:  # the scene slots and their answers, after the learnt vocabulary
        fast.add_special_tokens({"additional_special_tokens": list(SLOT_TOKENS + BIN_TOKENS)})
    return fast


def build_processor(cfg: MiniVLMConfig) -> ImageOnlyQwen3VLProcessor:
    image_processor = Qwen2VLImageProcessorPil(
        patch_size=16, temporal_patch_size=2, merge_size=2,
        size={"shortest_edge": cfg.min_pixels, "longest_edge": cfg.max_pixels},
        image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5])
    return ImageOnlyQwen3VLProcessor(image_processor, build_tokenizer(cfg), chat_template=CHAT_TEMPLATE)


def qwen3vl_config(cfg: MiniVLMConfig, tokenizer: PreTrainedTokenizerFast) -> Qwen3VLConfig:
    text = dict(vocab_size=len(tokenizer), hidden_size=cfg.hidden_size, intermediate_size=cfg.intermediate_size,
                num_hidden_layers=cfg.num_layers, num_attention_heads=cfg.num_heads,
                num_key_value_heads=cfg.num_kv_heads, head_dim=cfg.head_dim, max_position_embeddings=4096,
                rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                 "mrope_section": list(cfg.mrope_section), "mrope_interleaved": True},
                pad_token_id=tokenizer.pad_token_id, rms_norm_eps=1e-6)
    vision = dict(depth=cfg.vision_depth, hidden_size=cfg.vision_hidden, intermediate_size=cfg.vision_intermediate,
                  num_heads=cfg.vision_heads, patch_size=16, spatial_merge_size=2, temporal_patch_size=2,
                  out_hidden_size=cfg.hidden_size, num_position_embeddings=cfg.position_grid,
                  deepstack_visual_indexes=list(cfg.deepstack_indexes))
    return Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=False,
                         attn_implementation="sdpa", **_special_ids(tokenizer))


def build_mini_vlm(cfg: MiniVLMConfig, seed: int) -> Tuple[Qwen3VLForConditionalGeneration, ImageOnlyQwen3VLProcessor]:
    """A freshly initialised mini VLM (Hugging Face's init drawn under `seed`) and its processor."""
    processor = build_processor(cfg)
    config = qwen3vl_config(cfg, processor.tokenizer)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen3VLForConditionalGeneration(config)
    return model, processor
