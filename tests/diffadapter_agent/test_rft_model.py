"""The RFT policy adapter on the real DiffAdapterVLA (tiny backbone): one condition cache serves many rows, and
the frozen reference reuses the policy's VLM cache. (A whole run on the tiny world: test_rft_cli.py.)"""

from __future__ import annotations

import pytest
import torch

from diffadapter_agent.model.backbone import QwenVLBackbone, build_features
from diffadapter_agent.model.backbone.tiny import build_tiny_backbone, random_planning_samples
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.vla import DiffAdapterVLA
from diffadapter_agent.training.rft.model_policy import ModelPolicy
from diffadapter_agent.training.rft.policy import FrozenReference


@pytest.fixture(scope="module")
def model_and_features():
    vlm, processor = build_tiny_backbone()
    backbone = QwenVLBackbone(vlm, processor)
    torch.manual_seed(0)
    model = DiffAdapterVLA(backbone, DiffAdapterConfig.tiny())
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # off the near-identity init so that every trainable branch carries gradient
        for p in model.trainable_parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))
    samples = random_planning_samples(1, seed=3)
    return model, build_features(samples, processor, backbone)


def test_rebind_reuses_the_vlm_cache_and_matches_a_fresh_encode(model_and_features):
    model, feats = model_and_features
    policy = ModelPolicy(model)
    ref = FrozenReference(policy)
    cache = policy.encode(feats)
    rebound = ref.encode_from(cache, feats)
    fresh = ref.encode(feats)
    assert all(a is b for a, b in zip(rebound.keys, cache.keys))  # the VLM part is shared, not recomputed
    torch.testing.assert_close(rebound.history, fresh.history, rtol=0, atol=0)
    x = torch.randn(4, 8, 3)
    s = torch.tensor([80, 60, 20, 0])
    torch.testing.assert_close(ref.predict_eps(rebound, x, s), ref.predict_eps(fresh, x, s), rtol=1e-6, atol=1e-7)
    # one cache serves many rows: G chains against one scene equal each chain alone
    many = policy.predict_eps(cache, x, s)
    one = torch.cat([policy.predict_eps(cache, x[i:i + 1], s[i:i + 1]) for i in range(4)])
    torch.testing.assert_close(many, one, rtol=1e-5, atol=1e-6)


def test_rebind_feeds_the_history_encoder_what_encode_condition_feeds_it():
    """With the ego-status extension of the history encoder, the rebound g_t must still equal a fresh encode."""
    import dataclasses

    vlm, processor = build_tiny_backbone()
    backbone = QwenVLBackbone(vlm, processor)
    torch.manual_seed(0)
    model = DiffAdapterVLA(backbone, dataclasses.replace(DiffAdapterConfig.tiny(), ego_status_input=True))
    feats = build_features(random_planning_samples(1, seed=4), processor, backbone)
    assert getattr(feats, "ego_status", None) is not None, "the features must carry the ego status"
    policy = ModelPolicy(model)
    cache = policy.encode(feats)
    rebound = FrozenReference(policy).encode_from(cache, feats)
    torch.testing.assert_close(rebound.history, cache.history, rtol=0, atol=0)
