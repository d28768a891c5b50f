"""DiffAdapterVLA on the tiny backbone in float64: the per-layer condition cache is exact.

Pinned here: the joint path's condition outputs equal the stock HF forward; fast == joint (<= 1e-9) with N
samples per scene sharing the cache; a padded batch equals each sample alone; trainable-parameter gradients
fast == joint; the backbone receives no gradient.
"""
import dataclasses

import pytest
import torch

from diffadapter_agent.model.backbone import QwenVLBackbone, build_features
from diffadapter_agent.model.backbone.tiny import build_tiny_backbone, random_planning_samples
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.vla import DiffAdapterVLA

N = 3  # samples per scene


@pytest.fixture(scope="module")
def backbone():
    vlm, processor = build_tiny_backbone(dtype=torch.float64)
    return QwenVLBackbone(vlm, processor)


def make_model(backbone, seed=0, **overrides):
    model = DiffAdapterVLA(backbone, DiffAdapterConfig.tiny(dtype="float64", **overrides))
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # move every trainable tensor off its (partly zero) init, so every branch is live
        for p in model.trainable_parameters():
            p.add_(0.15 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    return model


@pytest.fixture(scope="module")
def model(backbone):
    return make_model(backbone)


def features(backbone, side="left", num=2, seed=5):
    return build_features(random_planning_samples(num, seed=seed), backbone.processor, backbone, padding_side=side)


def noisy(rows, seed=1):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(rows, 8, 3, generator=gen, dtype=torch.float64)
    s = torch.randint(0, 100, (rows,), generator=gen)
    return x, s


@pytest.mark.parametrize("side", ["left", "right"])
def test_joint_condition_outputs_equal_the_stock_forward(backbone, model, side):
    feats = features(backbone, side)
    cache = model.encode_condition(feats)
    x, s = noisy(2 * N)
    joint = model.joint_forward(cache, x, s)
    with torch.no_grad():
        stock = backbone.vlm.model(input_ids=feats.input_ids, attention_mask=feats.attention_mask,
                                   position_ids=feats.position_ids, mm_token_type_ids=feats.mm_token_type_ids,
                                   pixel_values=feats.pixel_values, image_grid_thw=feats.image_grid_thw,
                                   output_hidden_states=True)
    valid = feats.attention_mask.bool()
    split = model.split
    rows = torch.arange(2).repeat_interleave(N)
    for j, cond in enumerate(joint.condition_hidden):
        layer = split + j
        reference = stock.hidden_states[layer + 1] if layer + 1 < backbone.num_layers else None
        if reference is None:  # the last entry of hidden_states is post-norm
            cond, reference = backbone.final_norm(cond), stock.last_hidden_state
        err = (cond - reference[rows])[valid[rows]].abs().max().item()
        assert err <= 1e-12, (j, err)


@pytest.mark.parametrize("side", ["left", "right"])
def test_fast_path_equals_joint_path(backbone, model, side):
    cache = model.encode_condition(features(backbone, side))
    x, s = noisy(2 * N)
    fast, diag_fast = model.predict_eps(cache, x, s, return_diagnostics=True)
    joint, diag_joint = model.predict_eps_joint(cache, x, s, return_diagnostics=True)
    assert fast.shape == (2 * N, 8, 3)
    assert (fast - joint).abs().max().item() <= 1e-9
    assert torch.allclose(diag_fast.cross_rms, diag_joint.cross_rms, atol=1e-9, rtol=0)
    assert torch.allclose(diag_fast.update_log_ratio, diag_joint.update_log_ratio, atol=1e-9, rtol=0)
    assert diag_fast.cross_rms.shape == (2 * N, 2)
    # the cached condition tensors are shared by the N samples, never replicated
    assert cache.keys[0].shape[0] == 2 and cache.hidden[0].shape[0] == 2
    # a scalar step equals the same step given per sample
    assert torch.equal(model.predict_eps(cache, x, 17), model.predict_eps(cache, x, torch.full((2 * N,), 17)))
    # precomputed adapter memory gives the same eps
    with torch.no_grad():
        prepared = model.prepare_adapter_memory(cache)
        assert torch.allclose(model.predict_eps(prepared, x, s), fast, atol=1e-12, rtol=0)


def test_padded_batch_equals_each_sample_alone(backbone, model):
    samples = random_planning_samples(2, seed=9)
    for side in ("left", "right"):
        batch = build_features(samples, backbone.processor, backbone, padding_side=side)
        assert not batch.attention_mask.bool().all()  # there is padding to get right
        x, s = noisy(2 * N)
        eps = model.predict_eps(model.encode_condition(batch), x, s)
        for i, sample in enumerate(samples):
            alone = model.encode_condition(build_features([sample], backbone.processor, backbone))
            rows = slice(i * N, (i + 1) * N)
            assert (model.predict_eps(alone, x[rows], s[rows]) - eps[rows]).abs().max().item() <= 1e-9


def _grads(model, cache, x, s, target, path):
    model.zero_grad(set_to_none=True)
    eps = getattr(model, path)(cache, x, s)
    loss = (eps - target).pow(2).mean()
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_gradients_fast_equal_joint_and_backbone_gets_none(backbone, model):
    model.train()
    x, s = noisy(2 * N, seed=4)
    target = torch.randn_like(x)
    feats = features(backbone)
    loss_f, grads_f = _grads(model, model.encode_condition(feats), x, s, target, "predict_eps")
    loss_j, grads_j = _grads(model, model.encode_condition(feats), x, s, target, "predict_eps_joint")
    model.zero_grad(set_to_none=True)
    model.eval()
    assert abs(loss_f - loss_j) <= 1e-12
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert set(grads_f) == set(grads_j) == trainable
    assert not any(n.startswith("backbone.") for n in trainable)
    for name in trainable:
        assert (grads_f[name] - grads_j[name]).abs().max().item() <= 1e-9, name
    assert grads_f["history_encoder.proj.weight"].abs().sum() > 0  # g_t keeps its graph
    assert all(p.grad is None and not p.requires_grad for p in backbone.parameters())


def test_condition_cache_carries_no_graph_but_history_does(backbone, model):
    cache = model.encode_condition(features(backbone))
    assert not any(t.requires_grad for t in cache.keys + cache.values + cache.hidden)
    assert not cache.split_hidden.requires_grad and cache.history.requires_grad


def test_fresh_model_adapters_are_identity(backbone):
    fresh = DiffAdapterVLA(backbone, DiffAdapterConfig.tiny(dtype="float64"))
    cache = fresh.encode_condition(features(backbone))
    x, s = noisy(2)
    eps, diag = fresh.predict_eps(cache, x, s, return_diagnostics=True)
    assert torch.isfinite(eps).all()
    assert torch.isinf(diag.update_log_ratio).all() and (diag.update_log_ratio < 0).all()
    no_adapter = DiffAdapterVLA(backbone, DiffAdapterConfig.tiny(dtype="float64", use_adapters=False,
                                                                 use_history_encoder=False))
    no_adapter.load_trainable_state_dict({k: v for k, v in fresh.trainable_state_dict().items()
                                          if k.startswith(("embedding.", "readout."))})
    assert torch.allclose(no_adapter.predict_eps(no_adapter.encode_condition(features(backbone)), x, s), eps,
                          atol=1e-12, rtol=0)


ABLATIONS = {
    "K=1": dict(num_late_layers=1),
    "K=3": dict(num_late_layers=3),
    "no_adapter": dict(use_adapters=False, use_history_encoder=False),
    "no_history": dict(use_history_encoder=False),
    "outside_late": dict(interface="outside_late"),
    "final_only": dict(interface="final_only"),
    "ego_status": dict(ego_status_input=True),
}


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablation_switches_run_and_cache_stays_exact(backbone, name):
    model = make_model(backbone, **ABLATIONS[name])
    cache = model.encode_condition(features(backbone))
    x, s = noisy(2 * N)
    fast = model.predict_eps(cache, x, s)
    assert fast.shape == (2 * N, 8, 3) and torch.isfinite(fast).all()
    assert (fast - model.predict_eps_joint(cache, x, s)).abs().max().item() <= 1e-9
    assert len(cache.keys) == model.config.num_late_layers


def test_interfaces_differ_in_where_the_condition_comes_from(backbone):
    outputs = {}
    for interface in ("inside", "outside_late", "final_only"):
        model = make_model(backbone, interface=interface)
        cache = model.encode_condition(features(backbone))
        outputs[interface] = model.predict_eps(cache, *noisy(2))
    assert not torch.allclose(outputs["inside"], outputs["outside_late"])
    assert not torch.allclose(outputs["outside_late"], outputs["final_only"])


def test_bidirectional_ablation_uses_the_joint_path(backbone):
    model = make_model(backbone, attention="bidirectional")
    asym = make_model(backbone)  # same seed -> same trainable weights
    feats = features(backbone)
    cache = model.encode_condition(feats)
    x, s = noisy(2 * N)
    eps = model.predict_eps(cache, x, s)
    assert torch.equal(eps, model.predict_eps_joint(cache, x, s))
    assert not torch.allclose(eps, asym.predict_eps(asym.encode_condition(feats), x, s))
    # the condition stream now depends on the trajectory: it departs from the cached (stock) states
    cond = model.joint_forward(cache, x, s).condition_hidden[-1]
    valid = cache.valid[torch.arange(2).repeat_interleave(N)]
    assert (cond[valid] - cache.hidden[-1][torch.arange(2).repeat_interleave(N)][valid]).abs().max() > 1e-6


def test_float32_fast_path_matches_joint(backbone):
    vlm, processor = build_tiny_backbone(dtype=torch.float32)
    model32 = DiffAdapterVLA(QwenVLBackbone(vlm, processor), DiffAdapterConfig.tiny(dtype="float32"))
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model32.trainable_parameters():
            p.add_(0.15 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
    cache = model32.encode_condition(features(model32.backbone))
    x, s = noisy(2 * N)
    x = x.float()
    assert (model32.predict_eps(cache, x, s) - model32.predict_eps_joint(cache, x, s)).abs().max() <= 1e-5


def test_trainable_state_round_trip_and_strictness(backbone, model):
    state = model.trainable_state_dict()
    assert state and not any(k.startswith("backbone.") for k in state)
    assert sum(v.numel() for v in state.values()) == model.num_trainable_parameters()
    other = make_model(backbone, seed=7)
    other.load_trainable_state_dict(state)
    cache = model.encode_condition(features(backbone))
    x, s = noisy(2)
    assert torch.equal(other.predict_eps(cache, x, s), model.predict_eps(cache, x, s))
    with pytest.raises(ValueError, match="missing"):
        other.load_trainable_state_dict({k: v for k, v in state.items() if k != "readout.out.bias"})
    bad = dict(state)
    bad["readout.out.bias"] = torch.zeros(5, dtype=torch.float64)
    with pytest.raises(ValueError, match="readout.out.bias"):
        other.load_trainable_state_dict(bad)


def test_bad_inputs_and_configs_raise(backbone, model):
    cache = model.encode_condition(features(backbone))
    with pytest.raises(ValueError, match="multiple"):
        model.predict_eps(cache, torch.zeros(3, 8, 3, dtype=torch.float64), 1)
    with pytest.raises(ValueError, match=r"\(B·N, 8, 3\)"):
        model.predict_eps(cache, torch.zeros(2, 7, 3, dtype=torch.float64), 1)
    with pytest.raises(ValueError, match="timesteps"):
        model.predict_eps(cache, torch.zeros(2, 8, 3, dtype=torch.float64), torch.zeros(3))
    with pytest.raises(ValueError, match="use_history_encoder=False"):
        DiffAdapterConfig(use_adapters=False)
    with pytest.raises(ValueError, match="bidirectional"):
        DiffAdapterConfig(attention="bidirectional", interface="final_only")
    with pytest.raises(ValueError, match="adapter_dim"):
        DiffAdapterConfig(adapter_dim=30, adapter_heads=8)
    with pytest.raises(ValueError, match="num_late_layers"):
        DiffAdapterVLA(backbone, DiffAdapterConfig.tiny(num_late_layers=4, dtype="float64"))
    assert DiffAdapterConfig.from_dict(DiffAdapterConfig().to_dict()) == DiffAdapterConfig()
    with pytest.raises(ValueError, match="unknown"):
        DiffAdapterConfig.from_dict({"K": 3})


def test_ego_status_option_is_off_by_default_and_reaches_the_history_feature(backbone):
    assert DiffAdapterConfig().ego_status_input is False and DiffAdapterConfig.tiny().ego_status_input is False
    plain = DiffAdapterVLA(backbone, DiffAdapterConfig.tiny(dtype="float64"))
    extended = DiffAdapterVLA(backbone, DiffAdapterConfig.tiny(dtype="float64", ego_status_input=True))
    assert plain.history_encoder.f_stat is None
    assert not any(k.startswith("history_encoder.f_stat") for k in plain.trainable_state_dict())
    extra = extended.num_trainable_parameters() - plain.num_trainable_parameters()
    assert extra == sum(p.numel() for p in extended.history_encoder.f_stat.parameters()) > 0
    model = make_model(backbone, ego_status_input=True)
    feats = features(backbone)
    assert feats.ego_status.shape == (2, 8)
    g = model.encode_condition(feats).history
    faster = dataclasses.replace(feats, ego_status=feats.ego_status + torch.tensor([3.0, 0, 0, 0, 0, 0, 0, 0]))
    assert g.shape == (2, backbone.hidden_size)
    assert not torch.allclose(model.encode_condition(faster).history, g)
    with pytest.raises(ValueError, match="ego status"):
        model.encode_condition(dataclasses.replace(feats, ego_status=None))
    with pytest.raises(ValueError, match="use_history_encoder"):
        DiffAdapterConfig.tiny(ego_status_input=True, use_history_encoder=False)


def test_condition_cache_unbatch_then_stack_gives_the_batch_back(backbone, model):
    """`ConditionCache.unbatch` -> `stack` (the memoised-condition path) equals `encode_condition` of the batch."""
    samples = random_planning_samples(3, seed=9)
    batch = build_features(samples, backbone.processor, backbone, padding_side="left")
    assert not batch.attention_mask.bool().all()  # prompts of different lengths: the parts get re-padded
    cache = model.encode_condition(batch)
    parts = cache.unbatch()
    lengths = batch.attention_mask.sum(dim=1).tolist()
    assert [p.batch_size for p in parts] == [1, 1, 1] and [p.condition_length for p in parts] == lengths
    assert all(p.history is None and p.valid.all() and p.keys[0].device.type == "cpu" for p in parts)
    # a part is the batch's valid columns of its scene, bit for bit
    last = parts[0].condition_length
    assert torch.equal(parts[0].keys[1][0], cache.keys[1][0, :, -last:])
    assert torch.equal(parts[0].position_ids[:, 0], cache.position_ids[:, 0, -last:])
    stacked = model.stack_condition(parts, batch)
    assert torch.equal(stacked.valid, cache.valid) and torch.equal(stacked.next_position, cache.next_position)
    assert torch.equal(stacked.position_ids, cache.position_ids.masked_fill(~cache.valid[None], 0))
    assert torch.equal(stacked.history, cache.history) and stacked.history.requires_grad
    x, s = noisy(3 * N)
    eps = model.predict_eps(cache, x, s)
    assert (model.predict_eps(stacked, x, s) - eps).abs().max().item() <= 1e-9
    # the parts of another batch order: scene-major rows follow the order of the parts
    reordered = model.stack_condition(parts[::-1], build_features(samples[::-1], backbone.processor, backbone))
    flip = lambda v: v.reshape(3, N, *v.shape[1:]).flip(0).reshape(v.shape)  # noqa: E731
    assert (model.predict_eps(reordered, flip(x), flip(s)) - flip(eps)).abs().max().item() <= 1e-9
    with pytest.raises(ValueError, match="at least one"):
        type(cache).stack([])
