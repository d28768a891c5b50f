"""Pretraining the mini driving-VLM on the synthetic world's ground truth (docs/mini-vlm.md).

* `qa`: `SceneFacts` (navsim_bridge.facts) -> DriveLM-style question/answer turns, and the chat text;
* `model`: the mini Qwen3-VL's config, tokenizer and processor (6 text layers, reads 640x360 frames);
* `trainer`: the causal-LM pretraining loop (loss on answer tokens; seeded, step budget, atomic checkpoints);
* `evaluate`: teacher-forced answer accuracy per question type next to the majority answer;
* `cli`: ``diffadapter-pretrain-vlm``.
"""
