"""Prompt text, AgentInput duck typing, batching with left/right padding, explicit M-RoPE positions."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from diffadapter_agent.model.backbone import QwenVLBackbone, build_features, prompt_text, sample_from_agent_input
from diffadapter_agent.model.backbone.prompt import PlanningSample, command_text, history_arrays
from diffadapter_agent.model.backbone.tiny import build_tiny_backbone, random_planning_samples
from diffadapter_agent.model.vla import next_free_position


@pytest.fixture(scope="module")
def backbone():
    vlm, processor = build_tiny_backbone()
    return QwenVLBackbone(vlm, processor)


def _agent_input(command_index=2):
    command = np.zeros(4)
    command[command_index] = 1
    statuses = [SimpleNamespace(ego_pose=np.array([-1.5 * (3 - k), 0.0, 0.0]), ego_velocity=np.array([3.0, 0.0]),
                                ego_acceleration=np.array([0.1, 0.0]), driving_command=command) for k in range(4)]
    image = np.full((48, 64, 3), 7, dtype=np.uint8)
    cameras = [SimpleNamespace(cam_f0=SimpleNamespace(image=image)) for _ in range(4)]
    return SimpleNamespace(ego_statuses=statuses, cameras=cameras)


def test_sample_from_agent_input_and_prompt_text():
    sample = sample_from_agent_input(_agent_input(2))
    text = prompt_text(sample)
    assert "Navigation command: turn right." in text
    assert "t-1.5 s: (-4.50, 0.00, 0.00)" in text and "t+0.0 s: (0.00, 0.00, 0.00)" in text
    assert "Current velocity (3.00, 0.00) m/s" in text
    assert text.count("<|image_pad|>") == 1 and text.endswith("<|im_start|>assistant\n")
    assert command_text(np.zeros(4)) == "unknown"


def test_global_frame_statuses_are_moved_into_the_current_ego_frame():
    agent = _agent_input()
    local = np.stack([st.ego_pose for st in agent.ego_statuses])
    yaw, origin = 0.7, np.array([100.0, -50.0])
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    for st, pose in zip(agent.ego_statuses, local):
        st.ego_pose = np.array([*(rot @ pose[:2] + origin), pose[2] + yaw])
        st.in_global_frame = True
    poses = np.stack([st.pose for st in sample_from_agent_input(agent).statuses])
    assert np.allclose(poses, local, atol=1e-9)


def test_bad_agent_inputs_raise():
    broken = _agent_input()
    broken.cameras[-1].cam_f0.image = None
    with pytest.raises(ValueError, match="cam_f0.image is None"):
        sample_from_agent_input(broken)
    broken = _agent_input()
    broken.ego_statuses[0].ego_velocity = np.zeros(3)
    with pytest.raises(ValueError, match="ego_velocity"):
        sample_from_agent_input(broken)
    with pytest.raises(ValueError, match="uint8"):
        PlanningSample(image=np.zeros((4, 4, 3)), command=np.zeros(4), statuses=())


def test_history_arrays_front_pad_and_invalid():
    sample = random_planning_samples(1)[0]
    short = PlanningSample(sample.image, sample.command, sample.statuses[-2:])
    poses, valid = history_arrays([short], 4)
    assert valid.tolist() == [[False, False, True, True]]
    assert np.array_equal(poses[0, 2:], np.stack([s.pose for s in short.statuses]))


@pytest.mark.parametrize("side", ["left", "right"])
def test_build_features_padding_and_positions(backbone, side):
    samples = random_planning_samples(2, seed=1)
    feats = build_features(samples, backbone.processor, backbone, padding_side=side)
    b, length = feats.input_ids.shape
    assert feats.position_ids.shape == (3, b, length)
    valid = feats.attention_mask.bool()
    n_valid = valid.sum(1)
    assert n_valid.min() < length  # the two prompts differ in length, so one is padded
    short = int(n_valid.argmin())
    pad_at = 0 if side == "left" else length - 1
    assert not valid[short, pad_at]
    assert feats.input_ids[short, pad_at] == backbone.processor.tokenizer.pad_token_id
    # each sample's positions equal those of the sample tokenised alone
    for i, sample in enumerate(samples):
        alone = build_features([sample], backbone.processor, backbone)
        assert torch.equal(feats.position_ids[:, i][:, valid[i]], alone.position_ids[:, 0])
    # p0 = n_valid + rope_delta (what HF decoding would give the next text token)
    _, delta = backbone.vlm.model.get_rope_index(feats.input_ids, feats.mm_token_type_ids, feats.image_grid_thw,
                                                 attention_mask=feats.attention_mask)
    assert torch.equal(next_free_position(feats.position_ids, valid), n_valid + delta[:, 0])
    assert feats.history_poses.shape == (2, 4, 3) and feats.history_valid.all()
    with pytest.raises(ValueError, match="padding_side"):
        build_features(samples, backbone.processor, backbone, padding_side="middle")
