"""The mini-VLM pretraining: QA text from ground truth, answer-token labels, resumable training, and the saved
directory loading through the real backbone path (`load_backbone`, as for Cosmos-Reason2-8B)."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from diffadapter_agent.pretrain import qa
from diffadapter_agent.pretrain.data import IGNORE, answer_masks, encode_batch, majority_answers, scene_records
from diffadapter_agent.pretrain.model import MiniVLMConfig, build_processor
from diffadapter_agent.pretrain.trainer import PretrainConfig, answer_accuracy, pretrain
from navsim_bridge.facts import SceneFacts
from world_fixtures import small_synth_world  # noqa: F401 (the shared fixture)

SMALL = MiniVLMConfig(hidden_size=32, intermediate_size=64, num_layers=3, head_dim=16, mrope_section=(4, 2, 2),
                      vision_depth=2, vision_hidden=32, vision_intermediate=64, deepstack_indexes=(0,),
                      max_pixels=16384)


def _facts(**changes) -> SceneFacts:
    base = dict(token="t", speed=8.0, lead_gap=None, lead_closing=False, road_near=0.0, road_far=0.0,
                junction_gap=None, junction_turn=0.0, signalised=False, light_red=False, num_lanes=3, ego_lane=2,
                pedestrians=0, cyclists=0, stopped_gap=None, stopped_kind="", longitudinal="keep speed",
                lateral="follow lane")
    base.update(changes)
    return SceneFacts(**base)


def test_answers_of_hand_written_facts():
    a = qa.answers(_facts(lead_gap=13.7, lead_closing=True, road_near=0.0, road_far=1.0, junction_gap=30.0,
                          junction_turn=1.5, signalised=True, light_red=True, pedestrians=1, cyclists=4,
                          stopped_gap=18.7, stopped_kind="vehicle", longitudinal="stop"))
    assert a == {
        "lead": "Yes, 10 to 20 m ahead, closing in.",
        "road_near": "Straight.",
        "road_far": "Sharply left.",  # 1.0 rad over 30 m: radius 30 m
        "junction": "Yes, a signalised junction 20 to 40 m ahead; your route turns left.",
        "light": "Red.",
        "lanes": "3 lanes; you are in lane 2 from the left.",
        "pedestrians": "Yes, one.",
        "cyclists": "Yes, three or more.",
        "stopped": "Yes, a stopped vehicle 10 to 20 m ahead.",
        "action": "Stop and follow the lane.",
    }
    b = qa.answers(_facts(road_near=-0.1, road_far=0.05, junction_gap=0.0, junction_turn=-0.2, num_lanes=0,
                          ego_lane=0, lead_gap=45.0, stopped_gap=5.0, stopped_kind="obstacle",
                          longitudinal="slow down", lateral="change lane right"))
    assert b["road_near"] == "Gently right."  # 0.1 rad over 20 m: radius 200 m
    assert b["road_far"] == "Straight."  # radius 600 m
    assert b["junction"] == "Yes, a junction you are in it; your route goes straight."
    assert b["light"] == "There is none."  # not signalised
    assert b["lanes"] == "You are inside a junction."
    assert b["lead"] == "Yes, 40 to 60 m ahead, not closing in."
    assert b["stopped"] == "Yes, an obstacle under 10 m ahead."
    assert b["action"] == "Slow down and change to the right lane."
    for qtype, answer in list(a.items()) + list(b.items()):
        assert answer in qa.answer_sets()[qtype]


def test_labels_cover_exactly_the_answers():
    processor = build_processor(SMALL)
    tok = processor.tokenizer
    pairs = qa.frame_qa(_facts(lead_gap=25.0))
    text, spans = qa.conversation(pairs)
    assert [text[a:b] for a, b, _ in spans] == [ans + "<|im_end|>" for _, ans in pairs]
    enc = processor(text=[text], images=[np.zeros((90, 160, 3), np.uint8)], return_tensors="pt")
    labels, which = answer_masks(enc["input_ids"], tok, [len(pairs)])
    for k, (_, ans) in enumerate(pairs):
        ids = labels[0][which[0] == k]
        assert tok.decode(ids) == ans + "<|im_end|>"
    assert (labels[which < 0] == IGNORE).all()
    with pytest.raises(ValueError, match="expected"):
        answer_masks(enc["input_ids"], tok, [len(pairs) + 1])


@pytest.mark.slow
def test_records_match_facts_and_resumed_training_matches_uninterrupted(small_synth_world, tmp_path):
    records = scene_records(str(small_synth_world), "navtrain")
    assert records and all(len(r["qa"]) == len(qa.QUESTIONS) for r in records)
    assert all(ans in qa.answer_sets()[q] for r in records for q, ans in r["qa"])
    cfg = PretrainConfig(steps=3, batch_size=2, save_every=2, warmup_steps=1)
    full = pretrain(records, tmp_path / "full", cfg, SMALL, progress=False)
    part = pretrain(records, tmp_path / "part", replace(cfg, steps=2), SMALL, progress=False)
    assert part.exists()
    resumed = pretrain(records, tmp_path / "part", cfg, SMALL, progress=False)  # resumes from step 2

    def losses(run):
        return [json.loads(line)["loss"] for line in (run.parent / "losses.jsonl").read_text().splitlines()]

    assert len(losses(full)) == 3 and losses(resumed) == losses(full)
    from safetensors.torch import load_file

    a, b = load_file(str(full / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    # the saved directory loads through the backbone path that loads Cosmos-Reason2-8B, strictly
    from diffadapter_agent.model.backbone import load_backbone
    from transformers import Qwen3VLForConditionalGeneration

    backbone = load_backbone(str(full), dtype="float32", local_files_only=True)
    assert backbone.num_layers == SMALL.num_layers and not any(p.requires_grad for p in backbone.parameters())
    direct = Qwen3VLForConditionalGeneration.from_pretrained(str(full), dtype="float32").eval()
    enc = encode_batch(records[:2], backbone.processor)
    enc.pop("labels"), enc.pop("answer_index")
    with torch.no_grad():
        assert torch.equal(backbone.vlm(**enc).logits, direct(**enc).logits)
    table = answer_accuracy(direct, backbone.processor, records[:4], train_records=records)
    assert set(table) == set(qa.QUESTION_TYPES)
    majority = majority_answers(records)
    for q, row in table.items():
        assert row["n"] == 4 and 0.0 <= row["accuracy"] <= 1.0
        assert row["majority"] == pytest.approx(np.mean([dict(r["qa"])[q] == majority[q] for r in records[:4]]))


def test_command_rejects_bad_input_with_one_line(tmp_path, capsys):
    from diffadapter_agent.pretrain.cli import main

    assert main(["--out", str(tmp_path / "a"), "--world-seed", "0"]) == 1
    assert "demo world's seed" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "b"), "--steps", "0"]) == 1
    assert "steps must be >= 1" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "c"), "--world", str(tmp_path / "nowhere")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("diffadapter-pretrain-vlm: error:") and err.count("\n") == 1
