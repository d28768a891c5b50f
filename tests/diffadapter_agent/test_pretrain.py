"""The mini-VLM pretraining: QA text from ground truth, answer-token labels, resumable training, and the saved
directory loading through the real backbone path (`load_backbone`, as for Cosmos-Reason2-8B)."""
from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest
import torch

from diffadapter_agent.model.backbone import slots
from diffadapter_agent.pretrain import qa
from diffadapter_agent.pretrain.data import (IGNORE, answer_masks, encode_batch, majority_answers, scene_records,
                                             write_records)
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


def test_numeric_answers_of_hand_written_facts():
    route = ((5.0, 0.02, 0.004), (10.0, -0.04, -0.0001), (19.9, 0.61, 0.06), (29.6, 1.94, 0.134), (39.0, 4.06, 0.205))
    f = _facts(lead_gap=18.44, lead_closing=True, lead_closing_speed=2.06, route_ahead=route)
    assert qa.numeric_answers(f) == {
        "route": "y +0.0, +0.0, +0.6, +1.9, +4.1 m; heading +0.00, +0.00, +0.06, +0.13, +0.20 rad.",  # -0.0 prints +0.0
        "lead_numbers": "18.4 m, closing at +2.1 m/s.",
    }
    away = qa.numeric_answers(_facts(lead_gap=30.0, lead_closing_speed=-1.26, route_ahead=route))
    assert away["lead_numbers"] == "30.0 m, closing at -1.3 m/s."
    assert qa.numeric_answers(_facts(route_ahead=route))["lead_numbers"] == "None."
    # the numeric set asks the binned questions, then the two numeric ones, then the meta-action
    pairs = qa.frame_qa(f, questions="numeric")
    assert [q for q, _ in pairs] == list(qa.QUESTION_TYPES[:-1]) + ["route", "lead_numbers", "action"]
    assert dict(pairs)["lead"] == "Yes, 10 to 20 m ahead, closing in." and dict(pairs)["route"].startswith("y +0.0")
    assert qa.frame_qa(f) == qa.frame_qa(f, questions="binned") and len(qa.frame_qa(f)) == len(qa.QUESTIONS)
    with pytest.raises(ValueError, match="no route_ahead"):
        qa.frame_qa(_facts(), questions="numeric")
    with pytest.raises(ValueError, match="unknown question set"):
        qa.frame_qa(f, questions="free")
    # the shipped tokenizer's corpus is the binned one; the numeric corpus adds its questions and answer shapes
    assert qa.corpus() == qa.corpus("binned")
    numeric = qa.corpus("numeric")
    assert numeric[:len(qa.corpus())] == qa.corpus() and qa.QUESTION_TEXT["route"] in numeric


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
    numeric = scene_records(str(small_synth_world), "navtrain", questions="numeric")
    assert [r["token"] for r in numeric] == [r["token"] for r in records]
    for binned, num in zip(records, numeric):  # the same closed answers, and five route offsets and headings
        answers = dict(num["qa"])
        assert {q: answers[q] for q in qa.QUESTION_TYPES} == dict(binned["qa"])
        assert len(re.findall(r"[+-]\d+\.\d+", answers["route"])) == 10
        assert (answers["lead_numbers"] == "None.") == (dict(binned["qa"])["lead"] == "No.")
    from diffadapter_agent.model.backbone.prompt import SLOT_LINE

    slotted = scene_records(str(small_synth_world), "navtrain", questions="slots")
    for binned, rec in zip(records, slotted):  # the same answers after the planner's prompt, with its scene slots
        assert rec["token"] == binned["token"] and dict(rec["qa"]) == dict(binned["qa"])
        assert rec["prompt"].endswith(SLOT_LINE + "<|im_end|>\n<|im_start|>assistant\n")
        assert len(rec["slots"]) == len(qa.SLOTS) and all(0 <= k < slots.SLOT_BINS for k in rec["slots"])
        assert (rec["slots"][10] == qa.NO_LEAD_BIN) == (dict(binned["qa"])["lead"] == "No.")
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
    # an --out whose world was written under other --world-* flags is refused, not relabelled
    (tmp_path / "w" / "world").mkdir(parents=True)
    (tmp_path / "w" / "world" / "world.json").write_text(json.dumps(
        {"config": {"seed": 1001, "n_scenes": 8000, "signals": "clearance"}}))
    assert main(["--out", str(tmp_path / "w"), "--eval-only"]) == 1
    err = capsys.readouterr().err
    assert "written with seed 1001" in err and err.count("\n") == 1
    # an --out whose QA records are of another question set is refused, not mixed
    out = tmp_path / "d"
    out.mkdir()
    write_records(out / "qa-navtrain.jsonl", [{"token": "t", "log_name": "l", "image": "x.png",
                                               "qa": qa.frame_qa(_facts())}])
    assert main(["--out", str(out), "--world", str(tmp_path), "--questions", "numeric"]) == 1
    err = capsys.readouterr().err
    assert "another question set" in err and err.count("\n") == 1


class _Oracle:
    """Stands in for the VLM: its next-token argmax is the true next token (or always `constant`)."""

    def __init__(self, vocab: int, constant=None):
        self.vocab, self.constant = vocab, constant

    def eval(self):
        return self

    def __call__(self, input_ids, **_):
        nxt = torch.roll(input_ids, -1, dims=1) if self.constant is None else torch.full_like(input_ids, self.constant)
        return type("Out", (), {"logits": torch.nn.functional.one_hot(nxt, self.vocab).float()})()


def test_numbers_are_read_back_and_compared_with_the_training_mean(tmp_path):
    from PIL import Image

    image = tmp_path / "cam.png"
    Image.fromarray(np.zeros((90, 160, 3), np.uint8)).save(image)
    route = lambda y: tuple((d, y * d / 40, 0.01 * d) for d in (5.0, 10.0, 20.0, 30.0, 40.0))  # noqa: E731
    facts = [_facts(route_ahead=route(2.0), lead_gap=12.0, lead_closing=True, lead_closing_speed=3.0),
             _facts(route_ahead=route(-2.0), lead_gap=30.0, lead_closing_speed=-1.0),
             _facts(route_ahead=route(0.0))]
    records = [{"token": f"t{i}", "log_name": "l", "image": str(image), "qa": qa.frame_qa(f, questions="numeric")}
               for i, f in enumerate(facts)]
    processor = build_processor(replace(SMALL, questions="numeric"))
    vocab = len(processor.tokenizer)
    table = answer_accuracy(_Oracle(vocab), processor, records)
    assert list(table) == list(qa.QUESTION_SETS["numeric"]) and all(r["accuracy"] == 1.0 for r in table.values())
    lead, road = table["lead_numbers"], table["route"]
    assert lead["with_numbers"] == 2 and lead["readable"] == 1.0 and lead["mae"] == {"gap [m]": 0.0,
                                                                                     "closing speed [m/s]": 0.0}
    # the training mean of the gaps is 21 m, of the closing speeds 1 m/s: both answers are 9 m / 2 m/s away
    assert lead["mean_mae"] == pytest.approx({"gap [m]": 9.0, "closing speed [m/s]": 2.0})
    # lane centre offsets y * d / 40 of y = +2, -2, 0 around their mean 0, rounded to 0.1 m as the answers are
    offsets = np.round([[y * d / 40 for d in (5, 10, 20, 30, 40)] for y in (2.0, -2.0, 0.0)], 1)
    assert road["mean_mae"]["lane centre y [m]"] == pytest.approx(np.abs(offsets - offsets.mean(0)).mean())
    assert road["mae"]["lane centre heading [rad]"] == 0.0 and road["readable"] == 1.0
    # a model that only ever ends its turn gives no number back: unreadable, and no error is made up for it
    end = processor.tokenizer.convert_tokens_to_ids("<|im_end|>")
    silent = answer_accuracy(_Oracle(vocab, constant=end), processor, records)
    assert silent["route"]["readable"] == 0.0 and np.isnan(silent["route"]["mae"]["lane centre y [m]"])
    assert silent["lead_numbers"]["with_numbers"] == 2 and silent["route"]["accuracy"] == 0.0
    assert qa.parse_numbers("route", "y +0.1 m.") is None and qa.parse_numbers("lead_numbers", "None.") == []


def test_scene_slot_bins_of_hand_written_facts():
    route = ((5.0, 0.0, 0.0), (10.0, -0.5, -0.1), (20.0, 9.0, 0.7), (30.0, -14.0, -0.9), (40.0, 100.0, 0.0))
    f = _facts(lead_gap=30.0, lead_closing=True, lead_closing_speed=None, route_ahead=route)
    bins = qa.slot_bins(f)
    # signed slots: 19 bins over [-r, r] with edges r * t|t|, t = -1, -17/19, ..., 1: the centre bin 9 holds 0
    edges_10 = 4.0 * np.array([t * abs(t) for t in np.linspace(-1, 1, 20)])  # y at 10 m, r = 4 m
    assert bins[0] == 9 and bins[5] == 9 and bins[9] == 9  # y at 5 m, heading at 5 m and 40 m: 0
    assert edges_10[bins[1]] <= -0.5 < edges_10[bins[1] + 1]
    assert bins[2] == 18 and bins[4] == 18  # 9 m beyond y's 8 m range at 20 m, 100 m beyond 20 m at 40 m: end bin
    assert bins[3] == 0 and bins[8] == 0  # -14 m and -0.9 rad: exactly the lower range ends
    assert bins[7] == 18 and slots.bin_value("heading", 0.6, 18) == pytest.approx(0.6 * ((17 / 19) ** 2 + 1) / 2)
    assert bins[10] == 9 and slots.bin_value("gap", 60.0, 9) == pytest.approx(30.0)  # 30 m of 60 in 19 even bins
    assert bins[11] == 9  # a lead with no closing speed on record: 0 m/s
    none = qa.slot_bins(_facts(route_ahead=route))
    assert none[10:] == [qa.NO_LEAD_BIN] * 2 and slots.bin_value("gap", 60.0, qa.NO_LEAD_BIN) is None
    with pytest.raises(ValueError, match="no route_ahead"):
        qa.slot_bins(_facts())
    # the slots set answers the planner's request with the meta-action, then asks the binned questions
    assert [q for q, _ in qa.frame_qa(f, questions="slots")] == ["action"] + list(qa.QUESTION_TYPES[:-1])
    assert qa.corpus("slots") == qa.corpus("binned")


def test_scene_slots_are_in_the_prompt_and_labelled_with_their_bins(tmp_path):
    from PIL import Image

    from diffadapter_agent.model.backbone.prompt import (SLOT_LINE, EgoStatusSample, PlanningSample,
                                                         has_scene_slots, prompt_text)
    from diffadapter_agent.model.backbone.slots import BIN_TOKENS, SLOT_TOKENS

    processor = build_processor(replace(SMALL, questions="slots"))
    tok = processor.tokenizer
    assert has_scene_slots(tok) and not has_scene_slots(build_processor(SMALL).tokenizer)
    from diffadapter_agent.agent.processor import FeatureProcessor  # the agent's prompt follows the tokenizer
    from diffadapter_agent.pretrain.cli import format_accuracy

    with_slots = FeatureProcessor(processor, None, max_prompt_tokens=512, history_length=4)
    without = FeatureProcessor(build_processor(SMALL), None, max_prompt_tokens=512, history_length=4)
    assert with_slots.scene_slots and not without.scene_slots
    assert with_slots.info()["prompt"] != without.info()["prompt"]
    status = EgoStatusSample(np.zeros(3), np.array([6.0, 0.0]), np.zeros(2))
    sample = PlanningSample(np.zeros((90, 160, 3), np.uint8), np.array([0, 1, 0, 0]), (status,) * 4)
    text = prompt_text(sample, slots=True)
    assert text == prompt_text(sample).replace("seconds.<|im_end|>", "seconds.\n" + SLOT_LINE + "<|im_end|>")
    image = tmp_path / "cam.png"
    Image.fromarray(np.zeros((90, 160, 3), np.uint8)).save(image)
    route = tuple((d, 0.05 * d, 0.01 * d) for d in (5.0, 10.0, 20.0, 30.0, 40.0))
    facts = [_facts(route_ahead=route, lead_gap=12.0, lead_closing_speed=3.0), _facts(route_ahead=route)]
    records = [{"token": f"t{i}", "log_name": "l", "image": str(image), "prompt": text,
                "qa": [list(p) for p in qa.frame_qa(f, questions="slots")], "slots": qa.slot_bins(f)}
               for i, f in enumerate(facts)]
    enc = encode_batch(records, processor)
    bin_ids = tok.convert_tokens_to_ids(list(BIN_TOKENS))
    for b, rec in enumerate(records):
        ids, labels, which = enc["input_ids"][b], enc["labels"][b], enc["answer_index"][b]
        slot_at = [int(torch.nonzero(ids == tok.convert_tokens_to_ids(t))[0]) for t in SLOT_TOKENS]
        assert [int(labels[p + 1]) for p in slot_at] == [bin_ids[k] for k in rec["slots"]]
        assert (which[[p + 1 for p in slot_at]] == -1).all()
        # the first answer follows the planner's own prompt; the other answers follow their questions
        assert tok.decode(labels[which == 0]) == dict(rec["qa"])["action"] + "<|im_end|>"
        assert int((labels != IGNORE).sum()) == len(SLOT_TOKENS) + sum(
            len(tok(a + "<|im_end|>", add_special_tokens=False)["input_ids"]) for _, a in rec["qa"])
    # a model that always names bin 9 (0 m / 0 rad, a 28-31 m gap, 0 m/s): exact where the truth is bin 9
    table = answer_accuracy(_Oracle(len(tok), constant=bin_ids[9]), processor, records)
    y5, gap = table["slot:lane centre y at 5 m"], table["slot:lead gap"]
    assert y5["n"] == 2 and y5["accuracy"] == np.mean([r["slots"][0] == 9 for r in records])
    true_gap = slots.bin_value("gap", 60.0, qa.slot_bins(facts[0])[10])
    assert gap["with_values"] == 1 and gap["mae"] == pytest.approx(abs(slots.bin_value("gap", 60.0, 9) - true_gap))
    assert gap["majority"] == 0.5 and table["action"]["n"] == 2
    # the command's printout: every question, then one row per slot (no numbers-read-back table)
    printed = format_accuracy(table)
    assert "numbers read back" not in printed
    assert all(any(line.startswith(name + " [") for line in printed.splitlines()) for name, *_ in qa.SLOTS)


def test_continued_pretraining_starts_from_the_given_weights_and_refuses_a_mismatch(tmp_path):
    from PIL import Image
    from transformers import Qwen3VLForConditionalGeneration

    from diffadapter_agent.model.backbone.prompt import EgoStatusSample, PlanningSample, prompt_text
    from diffadapter_agent.model.checkpoint import directory_checksum
    from diffadapter_agent.pretrain.trainer import batch_indices

    model_cfg = replace(SMALL, questions="slots")
    image = tmp_path / "cam.png"
    Image.fromarray(np.full((90, 160, 3), 90, np.uint8)).save(image)
    status = EgoStatusSample(np.zeros(3), np.array([6.0, 0.0]), np.zeros(2))
    prompt = prompt_text(PlanningSample(np.zeros((90, 160, 3), np.uint8), np.array([0, 1, 0, 0]), (status,) * 4),
                         slots=True)
    facts = [_facts(route_ahead=tuple((d, k * 0.05 * d, 0.01 * k * d) for d in (5.0, 10.0, 20.0, 30.0, 40.0)),
                    lead_gap=None if k % 2 else 12.0 + k) for k in range(4)]
    records = [{"token": f"t{k}", "log_name": "l", "image": str(image), "prompt": prompt,
                "qa": [list(p) for p in qa.frame_qa(f, questions="slots")], "slots": qa.slot_bins(f)}
               for k, f in enumerate(facts)]
    cfg = PretrainConfig(steps=2, batch_size=2, save_every=1, warmup_steps=1)
    first = pretrain(records, tmp_path / "first", cfg, model_cfg, progress=False)

    def losses(run):
        return [json.loads(line)["loss"] for line in (run / "losses.jsonl").read_text().splitlines()]

    stage2 = replace(cfg, seed=5)
    pretrain(records, tmp_path / "second", stage2, model_cfg, progress=False, init_from=first)
    pretrain(records, tmp_path / "fresh", stage2, model_cfg, progress=False)
    # step 0 of the continued run is the first model's loss on that step's batch, not a fresh init's
    start = Qwen3VLForConditionalGeneration.from_pretrained(str(first), dtype="float32").train()
    batch = [records[i] for i in batch_indices(5, 0, len(records), 2)]
    enc = encode_batch(batch, build_processor(model_cfg))
    enc.pop("answer_index")
    with torch.no_grad():
        expected = float(start(**enc).loss)
    assert losses(tmp_path / "second")[0] == pytest.approx(expected, abs=2e-6)
    assert abs(losses(tmp_path / "fresh")[0] - expected) > 0.01
    settings = json.loads((tmp_path / "second" / "pretrain_config.json").read_text())
    assert settings["init_from"] == {"path": str(first), "sha256": directory_checksum(first)}
    assert "init_from" not in json.loads((tmp_path / "fresh" / "pretrain_config.json").read_text())
    # a resumed run keeps its starting point; weights of another architecture or tokenizer are refused
    with pytest.raises(ValueError, match="holds a run started from .*first.*not from a fresh init"):
        pretrain(records, tmp_path / "second", replace(stage2, steps=3), model_cfg, progress=False)
    with pytest.raises(ValueError, match="do not fit this model config"):
        pretrain(records, tmp_path / "wide", cfg, replace(model_cfg, intermediate_size=96), progress=False,
                 init_from=first)
    with pytest.raises(ValueError, match="tokenizer is not the one"):
        pretrain(records, tmp_path / "binned", cfg, SMALL, progress=False, init_from=first)
    with pytest.raises(ValueError, match="not a model directory"):
        pretrain(records, tmp_path / "none", cfg, model_cfg, progress=False, init_from=tmp_path / "nowhere")
