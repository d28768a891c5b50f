"""Trainable modules in isolation: step embedding, trajectory embedding, history encoder, DiffAdapter, readout."""
import math

import pytest
import torch

from diffadapter_agent.model.attention import additive_mask
from diffadapter_agent.model.modules.history import STATUS_DIM
from diffadapter_agent.model.modules import (DiffAdapter, HistoryEncoder, TrajectoryEmbedding, TrajectoryReadout,
                                       history_descriptor, timestep_embedding)



@pytest.fixture(autouse=True)
def float64_default():
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(before)


def perturb_(module, seed=0, scale=0.2):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen, dtype=p.dtype))


def test_timestep_embedding_values():
    emb = timestep_embedding(torch.tensor([0, 7]), 8)
    assert emb.shape == (2, 8)
    assert torch.equal(emb[0], torch.tensor([1.0, 1, 1, 1, 0, 0, 0, 0]))
    assert emb[1, 0].item() == pytest.approx(math.cos(7.0))
    with pytest.raises(ValueError, match="even"):
        timestep_embedding(torch.tensor([1]), 7)


def test_trajectory_embedding_shape_and_position_dependence():
    emb = TrajectoryEmbedding(pose_dim=3, num_poses=8, hidden_size=16, time_dim=8)
    x = torch.zeros(2, 8, 3)
    out = emb(x, timestep_embedding(torch.tensor([3, 3]), 8))
    assert out.shape == (2, 8, 16)
    assert not torch.allclose(out[0, 0], out[0, 1])  # future-position embedding distinguishes tokens
    with pytest.raises(ValueError, match=r"\(B, 8, 3\)"):
        emb(torch.zeros(2, 7, 3), timestep_embedding(torch.tensor([3, 3]), 8))


def test_history_descriptor_layout():
    poses = torch.tensor([[[1.0, 2.0, 0.1], [9.0, 9.0, 9.0], [2.0, 4.0, 0.2], [3.0, 5.0, 0.3]]])
    valid = torch.tensor([[True, False, True, True]])
    r = history_descriptor(poses, valid)
    assert r.shape == (1, 4, 7)
    assert torch.equal(r[0, 1, :3], torch.zeros(3))  # invalid pose zeroed
    assert torch.equal(r[0, :3, 3:5], torch.zeros(3, 2))  # first step and steps touching the invalid one
    assert torch.allclose(r[0, 3, 3:5], torch.tensor([1.0, 1.0]))  # planar displacement
    assert torch.equal(r[0, :, 5], torch.tensor([1.0, 0, 1, 1]))  # m_i
    assert torch.allclose(r[0, :, 6], torch.full((4,), 0.75))  # rho = fraction valid
    r2 = history_descriptor(poses, valid, rho=torch.tensor([0.5]))
    assert torch.allclose(r2[0, :, 6], torch.full((4,), 0.5))


def test_history_encoder_ignores_invalid_positions():
    enc = HistoryEncoder(hidden_size=16)
    perturb_(enc)
    poses = torch.randn(2, 4, 3)
    valid = torch.tensor([[False, True, True, True], [True, True, True, True]])
    g = enc(poses, valid)
    poses2 = poses.clone()
    poses2[0, 0] = 100.0
    g2 = enc(poses2, valid)
    assert g.shape == (2, 16)
    assert torch.allclose(g[0], g2[0], atol=1e-12)
    assert torch.isfinite(enc(poses, torch.zeros(2, 4, dtype=torch.bool))).all()


def test_history_encoder_status_extension_adds_a_scaled_status_embedding():
    poses, valid = torch.randn(2, 4, 3), torch.ones(2, 4, dtype=torch.bool)
    status = torch.tensor([[8.0, 0.1, 0.3, 0.0, 0, 1, 0, 0], [2.0, 0.0, -1.0, 0.0, 1, 0, 0, 0]])
    plain = HistoryEncoder(hidden_size=16)
    extended = HistoryEncoder(hidden_size=16, use_status=True)
    perturb_(extended)
    assert plain.f_stat is None
    assert (sum(p.numel() for p in extended.parameters()) - sum(p.numel() for p in plain.parameters())
            == STATUS_DIM * 16 + 16 + 16 * 16 + 16)
    g = extended(poses, valid, status=status)
    assert g.shape == (2, 16) and torch.isfinite(g).all()
    assert not torch.allclose(g, extended(poses, valid, status=status * 2))
    with torch.no_grad():  # a zero f_stat output layer gives back the paper's encoder exactly
        extended.f_stat[-1].weight.zero_()
        extended.f_stat[-1].bias.zero_()
    plain.load_state_dict({k: v for k, v in extended.state_dict().items() if not k.startswith("f_stat")})
    assert torch.allclose(extended(poses, valid, status=status), plain(poses, valid), atol=1e-6)
    with pytest.raises(ValueError, match="ego status"):
        extended(poses, valid)
    with pytest.raises(ValueError, match="ego status"):
        extended(poses, valid, status=status[:, :4])


def _adapter_inputs(b=2, n=3, lc=5, hidden=16, time_dim=8, seed=0):
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(b, n, 8, hidden, generator=gen)
    cond = torch.randn(b, lc, hidden, generator=gen)
    valid = torch.ones(b, lc, dtype=torch.bool)
    valid[0, :2] = False
    t = timestep_embedding(torch.arange(b * n) * 7, time_dim).view(b, n, time_dim)
    g = torch.randn(b, hidden, generator=gen)
    return z, cond, valid, t, g


def test_new_adapter_is_exactly_identity():
    adapter = DiffAdapter(16, dim=8, heads=2, time_dim=8)
    z, cond, valid, t, g = _adapter_inputs()
    bias = additive_mask(valid[:, None, None], z.dtype)
    out, stats = adapter(z, adapter.condition_memory(cond), bias, t, g, with_stats=True)
    assert torch.equal(out, z)
    assert torch.equal(stats.update_rms, torch.zeros(2, 3))
    assert (stats.cross_rms > 0).all()  # the cross-attention branch is live, only W_up blocks it


def test_adapter_excludes_invalid_condition_keys_and_shares_memory_across_samples():
    adapter = DiffAdapter(16, dim=8, heads=2, time_dim=8)
    perturb_(adapter)
    z, cond, valid, t, g = _adapter_inputs()
    bias = additive_mask(valid[:, None, None], z.dtype)
    out = adapter(z, adapter.condition_memory(cond), bias, t, g)
    assert not torch.allclose(out, z)
    cond2 = cond.clone()
    cond2[0, :2] = 50.0  # invalid keys of scene 0
    assert torch.allclose(adapter(z, adapter.condition_memory(cond2), bias, t, g), out, atol=1e-12)
    # one scene memory for N samples == each sample with its own copy of the memory
    rows = torch.arange(2).repeat_interleave(3)
    per_sample = adapter(z.reshape(6, 1, 8, 16), adapter.condition_memory(cond[rows]), bias[rows],
                         t.reshape(6, 1, 8), g[rows])
    assert torch.allclose(per_sample.reshape(2, 3, 8, 16), out, atol=1e-12)


def test_adapter_without_history_and_history_required():
    plain = DiffAdapter(16, dim=8, heads=2, time_dim=8, use_history=False)
    with_hist = DiffAdapter(16, dim=8, heads=2, time_dim=8, use_history=True)
    assert sum(p.numel() for p in plain.parameters()) < sum(p.numel() for p in with_hist.parameters())
    z, cond, valid, t, g = _adapter_inputs()
    bias = additive_mask(valid[:, None, None], z.dtype)
    assert plain(z, plain.condition_memory(cond), bias, t, None).shape == z.shape
    with pytest.raises(ValueError, match="history"):
        with_hist(z, with_hist.condition_memory(cond), bias, t, None)


def test_readout_applies_the_given_final_norm():
    torch.manual_seed(0)
    readout = TrajectoryReadout(16, 3)
    norm = torch.nn.LayerNorm(16, elementwise_affine=False)
    z = torch.randn(4, 8, 16, generator=torch.Generator().manual_seed(1))
    # the norm removes the scale: equal up to LayerNorm's eps (relative ~ eps / var = 1e-5)
    assert torch.allclose(readout(z, norm), readout(10 * z, norm), rtol=0, atol=1e-4)
    assert not torch.allclose(readout(z, norm), readout(z, torch.nn.Identity()), atol=1e-3)
    assert readout(z, norm).shape == (4, 8, 3)


def test_adapter_stats_measure_the_update_and_the_input():
    adapter = DiffAdapter(16, dim=8, heads=2, time_dim=8)
    perturb_(adapter, seed=3)
    z, cond, valid, t, g = _adapter_inputs()
    bias = additive_mask(valid[:, None, None], z.dtype)
    out, stats = adapter(z, adapter.condition_memory(cond), bias, t, g, with_stats=True)
    rms = lambda x: x.pow(2).mean(dim=(-2, -1)).sqrt()  # noqa: E731
    assert torch.allclose(stats.update_rms, rms(out - z), atol=1e-12)
    assert torch.allclose(stats.input_rms, rms(z), atol=1e-12)
    assert stats.cross_rms.shape == (2, 3) and (stats.cross_rms > 0).all()


def test_the_folded_cross_attention_benchmark_computes_the_adapters_function():
    """benchmarks/bench_folded_cross_attention.py times a rewrite of the adapter's cross-attention; it must stay the
    same function as the model's (padding masked, LN affine and every bias acting), or its timing means nothing."""
    import importlib.util
    from pathlib import Path

    from diffadapter_agent.model.modules.adapter import DiffAdapter

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_folded_cross_attention.py"
    spec = importlib.util.spec_from_file_location("bench_folded_cross_attention", script)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    torch.manual_seed(0)
    adapter = DiffAdapter(24, dim=16, heads=4, time_dim=8)
    for param in adapter.parameters():
        torch.nn.init.normal_(param, std=0.3)
    condition, query = torch.randn(3, 11, 24), torch.randn(3, 5, 16)
    valid = torch.arange(11)[None] < torch.tensor([[11], [7], [2]])
    bias = torch.where(valid, 0.0, torch.finfo(torch.float32).min)[:, None, None, :]
    expected = adapter.cross_attn(query, adapter.condition_memory(condition), bias)
    torch.testing.assert_close(bench.folded_cross_attention(adapter, query, condition, bias), expected,
                               rtol=1e-5, atol=1e-6)
