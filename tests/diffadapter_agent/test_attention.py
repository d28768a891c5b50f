"""Attention masks: literal boolean matrices for the condition mask and the joint mask (both modes)."""
import pytest
import torch

from diffadapter_agent.model.attention import additive_mask, condition_mask, joint_mask, trajectory_mask

T, F = True, False


def test_condition_mask_is_causal_over_valid_keys_and_pad_rows_see_themselves():
    valid = torch.tensor([[F, T, T]])  # left padding
    expected = torch.tensor([[T, F, F],   # pad row: itself only
                             [F, T, F],
                             [F, T, T]])
    assert torch.equal(condition_mask(valid)[0, 0], expected)


def test_joint_mask_asymmetric_literal():
    valid = torch.tensor([[T, T, F]])  # right padding, Lc = 3, M = 2
    expected = torch.tensor([
        [T, F, F, F, F],
        [T, T, F, F, F],
        [F, F, T, F, F],  # pad row
        [T, T, F, T, T],  # trajectory rows: valid condition + all trajectory
        [T, T, F, T, T]])
    assert torch.equal(joint_mask(valid, 2)[0, 0], expected)
    assert torch.equal(trajectory_mask(valid, 2)[0, 0], expected[3:])


def test_joint_mask_bidirectional_opens_only_the_condition_to_trajectory_block():
    valid = torch.tensor([[T, T, F]])
    asym, bidir = joint_mask(valid, 2)[0, 0], joint_mask(valid, 2, "bidirectional")[0, 0]
    changed = asym != bidir
    assert changed[:2, 3:].all()  # valid condition rows now read the trajectory
    assert changed.sum() == 4  # and nothing else changes (the pad row stays closed)


def test_additive_mask_values_and_dtype():
    out = additive_mask(torch.tensor([T, F]), torch.float64)
    assert out.dtype == torch.float64
    assert out[0] == 0 and out[1] == torch.finfo(torch.float64).min


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="mode"):
        joint_mask(torch.ones(1, 2, dtype=torch.bool), 2, "causal")
    with pytest.raises(ValueError, match=r"\(B, Lc\)"):
        condition_mask(torch.ones(2, dtype=torch.bool))
