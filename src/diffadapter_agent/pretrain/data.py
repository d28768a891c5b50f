"""QA records of a world's scenes, and their encoding for the causal-LM loss.

A record is one scene's current frame: ``{"token", "log_name", "image", "qa": [[type, answer], ...]}``, where
``image`` is the CAM_F0 JPEG's path. Records of a planner question set (`qa.PLANNER_SETS`) also hold ``prompt``,
the planner's prompt of the scene with the scene-slot line (built from its AgentInput exactly as the agent builds
it), and ``slots``, the bin index of every scene slot (`qa.SLOTS`). `write_records` writes records as JSON lines
(atomically); the ground truth comes from `navsim_bridge.facts.scene_facts`, so any OpenScene-format dataset
root with maps works.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, Iterable, List, Sequence, Tuple

import numpy as np
import torch

from pdms.atomic_files import atomic_path

from navsim_bridge.cache.mapview import load_road_map
from navsim_bridge.facts import scene_facts
from navsim_bridge.paths import resolve_paths
from navsim_bridge.scenes import SceneLoader, load_split

from diffadapter_agent.model.backbone.prompt import prompt_text, sample_from_agent_input
from diffadapter_agent.model.backbone.slots import BIN_TOKENS, SLOT_TOKENS

from .qa import PLANNER_SETS, conversation, frame_qa, slot_bins

IGNORE = -100  # label of tokens without loss


def scene_records(data_root: str, split: str, questions: str = "binned") -> List[dict]:
    """Records of every scene of `split` below `data_root` (logs, maps and CAM_F0 file names), with the QA of the
    question set `questions` (`qa.QUESTION_SETS`)."""
    paths = resolve_paths(data_root=data_root)
    split_info = load_split(split, paths.data_root, paths.devkit_root)
    planner = questions in PLANNER_SETS
    loader = SceneLoader.for_split_name(split, paths, sensors=planner)
    sensor_dir = paths.sensor_dir(split_info.data_split)
    maps_root = str(paths.require_maps_root())
    out = []
    for token in loader.tokens:
        window = loader.get_scene(token)
        facts = scene_facts(window, load_road_map(maps_root, window.map_name))
        image = sensor_dir / window.current_frame["cams"]["CAM_F0"]["data_path"]
        rec = {"token": token, "log_name": window.log_name, "image": str(image),
               "qa": [list(pair) for pair in frame_qa(facts, questions=questions)]}
        if planner:
            rec["prompt"] = prompt_text(sample_from_agent_input(loader.get_agent_input(token)), slots=True)
            rec["slots"] = slot_bins(facts)
        out.append(rec)
    return out


def write_records(path: Path, records: Iterable[dict]) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        for rec in records:
            fh.write(json.dumps(rec) + "\n")
    return path


def read_records(path: Path) -> List[dict]:
    try:
        lines = Path(path).read_text().splitlines()
        records = [json.loads(line) for line in lines if line.strip()]
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read QA records {path}: {exc}") from exc
    for rec in records:
        if not isinstance(rec, dict) or not {"image", "qa"} <= set(rec):
            raise ValueError(f"{path}: a record lacks 'image' or 'qa'")
    return records


def load_image(path: str) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"))
    except OSError as exc:
        raise ValueError(f"cannot read camera image {path}: {exc}") from exc


def answer_masks(input_ids: torch.Tensor, tokenizer, num_answers: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor]:
    """(labels (B, L), answer index (B, L)): labels are the token ids of every assistant answer (its text and
    closing ``<|im_end|>``) and IGNORE elsewhere; answer index is the answer's position in its record's QA list
    (-1 elsewhere)."""
    start_id = tokenizer.convert_tokens_to_ids("<|im_start|>")
    end_id = tokenizer.convert_tokens_to_ids("<|im_end|>")
    header = tokenizer("assistant\n", add_special_tokens=False)["input_ids"]
    labels = torch.full_like(input_ids, IGNORE)
    which = torch.full_like(input_ids, -1)
    for b, row in enumerate(input_ids.tolist()):
        k = 0
        for i, tok in enumerate(row):
            if tok != start_id or row[i + 1:i + 1 + len(header)] != header:
                continue
            j = i + 1 + len(header)
            end = row.index(end_id, j)
            labels[b, j:end + 1] = input_ids[b, j:end + 1]
            which[b, j:end + 1] = k
            k += 1
        if k != num_answers[b]:
            raise ValueError(f"found {k} answers in sample {b}, expected {num_answers[b]}")
    return labels, which


def slot_positions(input_ids: torch.Tensor, tokenizer) -> torch.Tensor:
    """(B, S) position of every scene-slot token (`SLOT_TOKENS` order) in each row of `input_ids` (B, L)."""
    ids = tokenizer.convert_tokens_to_ids(list(SLOT_TOKENS))
    found = torch.stack([input_ids == i for i in ids], dim=1)  # (B, S, L)
    if not bool((found.sum(-1) == 1).all()):
        raise ValueError("every prompt must hold each scene-slot token exactly once")
    return found.to(torch.int64).argmax(-1)


def encode_batch(records: Sequence[dict], processor) -> Dict[str, torch.Tensor]:
    """Processor outputs of a batch (right-padded) plus ``labels`` and ``answer_index``.

    Records with ``slots``: the label after each slot token is its bin token, so that the logits at the slot
    predict it (the causal-LM loss, with labels that are not the next input there); `answer_index` stays -1."""
    texts = [conversation([tuple(p) for p in rec["qa"]], rec.get("prompt"))[0] for rec in records]
    images = [load_image(rec["image"]) for rec in records]
    enc = dict(processor(text=texts, images=images, return_tensors="pt", padding=True, padding_side="right"))
    labels, which = answer_masks(enc["input_ids"], processor.tokenizer, [len(rec["qa"]) for rec in records])
    with_slots = [b for b, rec in enumerate(records) if "slots" in rec]
    if with_slots:
        bins = torch.tensor(processor.tokenizer.convert_tokens_to_ids(list(BIN_TOKENS)))
        where = slot_positions(enc["input_ids"][with_slots], processor.tokenizer)
        for row, b in enumerate(with_slots):
            labels[b, where[row] + 1] = bins[torch.tensor(records[b]["slots"])]
    enc["labels"], enc["answer_index"] = labels, which
    return enc


def majority_answers(records: Sequence[dict]) -> Dict[str, str]:
    """The most frequent answer per question type (ties: alphabetical first)."""
    counts: Dict[str, Dict[str, int]] = {}
    for rec in records:
        for qtype, answer in rec["qa"]:
            seen = counts.setdefault(qtype, {})
            seen[answer] = seen.get(answer, 0) + 1
    return {q: sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))[0][0] for q, c in counts.items() if c}
