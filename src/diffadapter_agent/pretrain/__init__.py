"""Pretraining the mini driving-VLM on the synthetic world's ground truth (docs/mini-vlm.md).

* `qa`: `SceneFacts` (navsim_bridge.facts) -> DriveLM-style question/answer turns, and the chat text;
* `model`: the mini Qwen3-VL's config, tokenizer and processor (6 text layers, reads 640x360 frames);
* `trainer`: the causal-LM pretraining loop (loss on answer tokens; seeded, step budget, atomic checkpoints);
* `evaluate`: teacher-forced answer accuracy per question type next to the majority answer;
* `cli`: ``diffadapter-pretrain-vlm``.
"""
from __future__ import annotations

from pathlib import Path

SHIPPED_DIR = Path(__file__).resolve().parent / "mini_vlm"


def shipped_model_dir() -> Path:
    """The pretrained mini driving-VLM shipped with the package (a Hugging Face model directory)."""
    if not (SHIPPED_DIR / "config.json").is_file():
        raise ValueError(f"the shipped mini-VLM is missing from {SHIPPED_DIR}; produce it with "
                         "`diffadapter-pretrain-vlm` (docs/mini-vlm.md) or pass --backbone tiny")
    return SHIPPED_DIR
