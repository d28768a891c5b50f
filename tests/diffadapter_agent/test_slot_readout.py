"""The slot readout (`DiffAdapterConfig.slot_readout`): the frozen VLM's answers at its scene slots reach g_t.

Pinned here: `QwenVLBackbone.slot_answers` is the stock forward's LM-head distribution over the answer bins at each
slot; the readout changes g_t and nothing else of the condition; the memoised (unbatch -> stack) and the RFT
(rebind) paths give the same g_t as `encode_condition`; an agent trains, saves and reloads with it; bad setups
fail with a message naming the problem.
"""
import dataclasses
from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch

from agent_checks import assert_trains_memoises_and_round_trips
from diffadapter_agent.model.backbone import QwenVLBackbone, build_features
from diffadapter_agent.model.backbone.slots import (BIN_TOKENS, NO_LEAD_BIN, SLOT_TOKENS, SLOTS, STATED_DIM, bin_value,
                                                    stated_values)
from diffadapter_agent.model.backbone.tiny import build_tiny_backbone, random_planning_samples
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.vla import DiffAdapterVLA
from diffadapter_agent.pretrain.model import MiniVLMConfig, build_mini_vlm

SLOTTED = MiniVLMConfig(hidden_size=32, intermediate_size=64, num_layers=3, head_dim=16, mrope_section=(4, 2, 2),
                        vision_depth=2, vision_hidden=32, vision_intermediate=64, deepstack_indexes=(0,),
                        max_pixels=16384, questions="slots")
SLOT_SHAPE = (len(SLOT_TOKENS), len(BIN_TOKENS))


@pytest.fixture(scope="module")
def backbone():
    vlm, processor = build_mini_vlm(SLOTTED, seed=0)
    return QwenVLBackbone(vlm, processor)


def make_model(backbone, **overrides):
    config = dict(num_late_layers=2, adapter_dim=32, adapter_heads=4, timestep_embed_dim=32, slot_readout=True)
    model = DiffAdapterVLA(backbone, DiffAdapterConfig(**{**config, **overrides}))
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # off the (partly zero) init, so every branch is live
        for p in model.trainable_parameters():
            p.add_(0.15 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return model


def test_slot_answers_are_the_lm_heads_bin_distribution_at_each_slot(backbone):
    feats = build_features(random_planning_samples(2, seed=3), backbone.processor, backbone)
    tokenizer = backbone.processor.tokenizer
    slot_ids = tokenizer.convert_tokens_to_ids(list(SLOT_TOKENS))
    bin_ids = tokenizer.convert_tokens_to_ids(list(BIN_TOKENS))
    with torch.no_grad():
        logits = backbone.vlm(input_ids=feats.input_ids, attention_mask=feats.attention_mask,
                              position_ids=feats.position_ids, mm_token_type_ids=feats.mm_token_type_ids,
                              pixel_values=feats.pixel_values, image_grid_thw=feats.image_grid_thw).logits
    model = make_model(backbone)
    answers = model.encode_condition(feats).slot_answers
    assert answers.shape == (2,) + SLOT_SHAPE and answers.dtype == torch.float32
    for b in range(2):
        at = [int(torch.nonzero(feats.input_ids[b] == i)[0]) for i in slot_ids]
        assert at == sorted(at)  # the slot line, in order
        expected = torch.softmax(logits[b, at][:, bin_ids].float(), dim=-1)
        torch.testing.assert_close(answers[b], expected, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(answers.sum(-1), torch.ones(2, SLOT_SHAPE[0]))
    without = dataclasses.replace(feats, input_ids=feats.input_ids.masked_fill(feats.input_ids == slot_ids[3], 0))
    with pytest.raises(ValueError, match="scene-slot token once"):
        backbone.slot_answers(torch.zeros(2, feats.input_ids.shape[1], backbone.hidden_size), without.input_ids)


def test_stated_values_are_the_expected_bin_centres_and_the_no_lead_probability():
    bins = torch.tensor([[3, 9, 18, 0, 7, 9, 9, 12, 1, 5, 4, 11], [9] * 10 + [NO_LEAD_BIN] * 2])
    sure = torch.nn.functional.one_hot(bins, len(BIN_TOKENS)).double()  # (2, S, V)
    values = stated_values(sure)
    assert values.shape == (2, STATED_DIM) and STATED_DIM == len(SLOTS) + 2
    for s, (_, _, kind, limit) in enumerate(SLOTS):
        assert values[0, s].item() == pytest.approx(bin_value(kind, limit, int(bins[0, s])) / limit)
    assert values[0, -2:].tolist() == [0.0, 0.0] and values[1, -2:].tolist() == [1.0, 1.0]
    # half on two bins: the mean of their centres; half on no lead: the lead value of the other half, P = 0.5
    split = sure[:1].clone()
    split[0, 10] = 0.0
    split[0, 10, [2, NO_LEAD_BIN]] = 0.5
    split[0, 0] = 0.0
    split[0, 0, [4, 6]] = 0.5
    halves = stated_values(split)[0]
    assert halves[0].item() == pytest.approx((bin_value("y", 2.0, 4) + bin_value("y", 2.0, 6)) / 4.0)
    assert halves[10].item() == pytest.approx(bin_value("gap", 60.0, 2) / 60.0) and halves[-2].item() == 0.5
    with pytest.raises(ValueError, match="slot answers must have shape"):
        stated_values(sure[:, :5])


def test_slot_readout_reaches_g_t_only_and_every_path_agrees(backbone):
    from diffadapter_agent.training.rft.model_policy import ModelPolicy

    model = make_model(backbone)
    plain = make_model(backbone, slot_readout=False)
    assert plain.history_encoder.f_stat is None and not any("f_stat" in k for k in plain.trainable_state_dict())
    extra = model.num_trainable_parameters() - plain.num_trainable_parameters()
    assert extra == sum(p.numel() for p in model.history_encoder.f_stat.parameters())
    assert extra == (STATED_DIM + 1) * 56 + (56 + 1) * 32  # 1.75 x 32 = 56 inner units
    feats = build_features(random_planning_samples(3, seed=5), backbone.processor, backbone)
    cache = model.encode_condition(feats)
    reference = plain.encode_condition(feats)
    assert reference.slot_answers is None
    assert all(torch.equal(a, b) for a, b in zip(cache.keys, reference.keys))  # the VLM part is untouched
    # g_t reads the answers: other answers, another g_t
    flipped = cache.slot_answers.flip(-1)
    assert not torch.allclose(model.encode_history(feats, flipped), cache.history)
    with pytest.raises(ValueError, match="stated slot values of shape"):
        model.encode_history(feats, None)
    # memoised condition and the RFT rebind: the same g_t and the same eps
    stacked = model.stack_condition(cache.unbatch(), feats)
    assert torch.equal(stacked.slot_answers, cache.slot_answers)
    torch.testing.assert_close(stacked.history, cache.history)
    rebound = ModelPolicy(model).rebind(cache, feats)
    torch.testing.assert_close(rebound.history, cache.history)
    gen = torch.Generator().manual_seed(1)
    x, s = torch.randn(6, 8, 3, generator=gen), torch.randint(0, 100, (6,), generator=gen)
    torch.testing.assert_close(model.predict_eps(stacked, x, s), model.predict_eps(cache, x, s))
    # with the ego-status extension both go into one f_stat: its first layer reads the 8 + 14 numbers together
    both = make_model(backbone, ego_status_input=True)
    assert both.history_encoder.f_stat[0].in_features == 8 + STATED_DIM
    g = both.encode_condition(feats).history
    assert not torch.allclose(both.encode_history(feats, flipped), g)
    faster = dataclasses.replace(feats, ego_status=feats.ego_status + torch.tensor([3.0, 0, 0, 0, 0, 0, 0, 0]))
    assert not torch.allclose(both.encode_history(faster, cache.slot_answers), g)
    mixed = [cache.unbatch()[0], reference.unbatch()[1]]
    with pytest.raises(ValueError, match="some parts carry slot answers"):
        type(cache).stack(mixed)


def test_slot_readout_needs_slots_and_the_history_encoder():
    vlm, processor = build_tiny_backbone()
    with pytest.raises(ValueError, match="scene slots"):
        DiffAdapterVLA(QwenVLBackbone(vlm, processor), DiffAdapterConfig.tiny(slot_readout=True))
    with pytest.raises(ValueError, match="use_history_encoder"):
        DiffAdapterConfig.tiny(slot_readout=True, use_history_encoder=False)
    assert DiffAdapterConfig().slot_readout is False


def test_the_demo_reads_the_slots_of_a_backbone_that_has_them(backbone, tmp_path):
    from diffadapter_agent.demo import DemoConfig, agent_settings

    backbone.vlm.save_pretrained(tmp_path / "vlm")
    backbone.processor.save_pretrained(tmp_path / "vlm")
    assert agent_settings(DemoConfig(backbone="mini"))["model"]["slot_readout"] is True  # the shipped mini-VLM
    assert agent_settings(DemoConfig(backbone=str(tmp_path / "vlm")))["model"]["slot_readout"] is True
    assert agent_settings(DemoConfig(backbone="tiny"))["model"]["slot_readout"] is False
    off = DemoConfig(backbone="mini", slot_readout=False)
    assert agent_settings(off)["model"]["slot_readout"] is False


def _input(speed, seed):
    image = (np.random.default_rng(seed).random((90, 160, 3)) * 255).astype(np.uint8)
    statuses = [NS(ego_pose=np.array([-speed * 0.5 * (3 - i), 0.0, 0.0], np.float32),
                   ego_velocity=np.array([speed, 0.0], np.float32), ego_acceleration=np.zeros(2, np.float32),
                   driving_command=np.array([0, 1, 0, 0])) for i in range(4)]
    return NS(ego_statuses=statuses, cameras=[NS(cam_f0=NS(image=image))] * 4, lidars=[])


def test_agent_trains_saves_and_reloads_with_the_slot_readout(backbone, tmp_path):
    from diffadapter_agent.agent import DiffAdapterAgent
    from diffadapter_agent.model.diffusion import fit_pose_normalizer

    backbone.vlm.save_pretrained(tmp_path / "vlm")
    backbone.processor.save_pretrained(tmp_path / "vlm")
    settings = dict(num_late_layers=2, adapter_dim=32, adapter_heads=4, timestep_embed_dim=32, slot_readout=True)
    agent = DiffAdapterAgent(backbone=str(tmp_path / "vlm"), backbone_dtype="float32", seed=1, model=settings)
    agent.initialize()
    targets = torch.zeros(8, 8, 3)
    targets[:, :, 0] = torch.linspace(0.5, 4, 8) * torch.linspace(0, 10, 8)[:, None]
    agent.set_normalizer(fit_pose_normalizer(targets + 0.1 * torch.randn(8, 8, 3)))
    batch = agent.collate([agent.build_features(_input(s, i)) for i, s in enumerate((2.0, 6.0))])
    loaded = assert_trains_memoises_and_round_trips(agent, batch, agent.model.history_encoder.f_stat,
                                                    _input(4.0, 7), tmp_path)
    assert loaded.model.config.slot_readout is True
