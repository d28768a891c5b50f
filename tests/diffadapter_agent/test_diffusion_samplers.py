"""Samplers with toy eps functions: closed-form checks, determinism, stochastic-chain log-probabilities."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from diffadapter_agent.model.diffusion import (
    NoiseSchedule,
    SamplerConfig,
    StochasticSamplerConfig,
    chain_log_prob,
    sample,
    sample_chain,
    step_stds,
)

SCHED = NoiseSchedule()


def oracle_eps_fn(x0: torch.Tensor):
    """The exact noise of a known clean trajectory: eps = (x - sqrt(a) x0) / sqrt(1 - a)."""

    def eps_fn(x, s):
        a = SCHED.alpha_bar_at(s, x)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    return eps_fn


def hand_x0(net, x, t, a):
    """The clipped clean estimate of the appendix, written out by hand: clip((x - sqrt(1-a) eps) / sqrt(a))."""
    with torch.no_grad():
        eps = net(x, torch.full((x.shape[0],), t))
    return ((x - math.sqrt(1 - a) * eps) / math.sqrt(a)).clamp(-1, 1)


class LinearEps(torch.nn.Module):
    """A small differentiable stand-in for the network: eps = tanh(W x + b_t)."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(3, 3, dtype=torch.float64)
        self.time = torch.nn.Embedding(100, 3, dtype=torch.float64)

    def forward(self, x, s):
        return torch.tanh(self.lin(x) + self.time(s)[:, None, :])


@pytest.mark.parametrize("method", ["x0_projection", "ddim"])
@pytest.mark.parametrize("spacing", ["leading", "trailing"])
def test_oracle_eps_recovers_x0_exactly(method, spacing):
    x0 = torch.rand(4, 8, 3, dtype=torch.float64) * 1.8 - 0.9  # inside the clip box
    x_T = torch.randn(4, 8, 3, dtype=torch.float64)
    out = sample(oracle_eps_fn(x0), SCHED, x_T, SamplerConfig(method=method, spacing=spacing))
    torch.testing.assert_close(out.trajectory, x0, rtol=0, atol=1e-12)


def test_x0_projection_follows_the_appendix_update():
    # With a constant eps the update is closed form: x0_hat = clip((x - sqrt(1-a) e) / sqrt(a)), x' = sqrt(a') x0_hat.
    e = 0.3
    x = torch.full((1, 8, 3), 0.5, dtype=torch.float64)
    out = sample(lambda x_s, s: torch.full_like(x_s, e), SCHED, x, SamplerConfig(num_steps=5), True)
    assert out.timesteps == (80, 60, 40, 20, 0)
    ref = 0.5
    for k, t in enumerate(out.timesteps):
        a = SCHED.alpha_bar(t)
        x0_hat = min(max((ref - math.sqrt(1 - a) * e) / math.sqrt(a), -1.0), 1.0)
        assert float(out.x0_predictions[0, k, 0, 0]) == pytest.approx(x0_hat)
        a_next = SCHED.alpha_bar(out.timesteps[k + 1]) if k + 1 < 5 else 1.0
        ref = math.sqrt(a_next) * x0_hat
        assert float(out.states[0, k + 1, 0, 0]) == pytest.approx(ref)
    assert float(out.trajectory[0, 0, 0]) == pytest.approx(ref)


def test_eps_fn_sees_the_scheduled_int_timesteps():
    seen = []

    def eps_fn(x, s):
        assert s.dtype == torch.int64 and s.shape == (x.shape[0],)
        seen.append(int(s[0]))
        return torch.zeros_like(x)

    sample(eps_fn, SCHED, torch.randn(2, 8, 3), SamplerConfig(num_steps=4))
    assert seen == [75, 50, 25, 0]


def test_deterministic_samplers_repeat_and_differ():
    net = LinearEps()
    x_T = torch.randn(3, 8, 3, dtype=torch.float64)
    with torch.no_grad():
        a = sample(net, SCHED, x_T, SamplerConfig(method="ddim")).trajectory
        b = sample(net, SCHED, x_T, SamplerConfig(method="ddim")).trajectory
        c = sample(net, SCHED, x_T, SamplerConfig(method="x0_projection")).trajectory
    assert torch.equal(a, b)
    assert float((a - c).abs().max()) > 1e-6
    assert float(a.abs().max()) <= 1.0


def test_clip_bounds_every_estimate():
    out = sample(lambda x, s: -5 * torch.ones_like(x), SCHED, torch.zeros(1, 8, 3), SamplerConfig(), True)
    assert float(out.x0_predictions.max()) == 1.0
    free = sample(lambda x, s: -5 * torch.ones_like(x), SCHED, torch.zeros(1, 8, 3), SamplerConfig(clip_x0=None))
    assert float(free.trajectory.max()) > 1.0


def test_stochastic_eta0_large_floor_free_equals_ddim_mean():
    # eta = 0: the chain means follow DDIM; the noise adds std * z on top.
    net = LinearEps()
    x_T = torch.randn(2, 8, 3, dtype=torch.float64)
    cfg = StochasticSamplerConfig(eta=0.0, min_std=1e-12, final_clip=None)
    chain = sample_chain(net, SCHED, x_T, cfg, torch.Generator().manual_seed(0))
    with torch.no_grad():
        ddim = sample(net, SCHED, x_T, SamplerConfig(method="ddim")).trajectory
    torch.testing.assert_close(chain.trajectory, ddim, atol=1e-9, rtol=0)


@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_x0_projection_chains_are_the_deterministic_sampler_plus_noise(eta):
    # method="x0_projection": mu_k = sqrt(a') x0_hat(x_k), the paper's update; zero draws give the paper's sampler.
    net = LinearEps()
    x_T = torch.randn(3, 8, 3, dtype=torch.float64)
    cfg = StochasticSamplerConfig(method="x0_projection", eta=eta, final_clip=None)
    zeros = torch.zeros(5, 3, 8, 3, dtype=torch.float64)
    with torch.no_grad():
        paper = sample(net, SCHED, x_T, SamplerConfig(), return_intermediates=True)
    chain = sample_chain(net, SCHED, x_T, cfg, noise=zeros)
    torch.testing.assert_close(chain.states, paper.states, rtol=0, atol=1e-12)
    torch.testing.assert_close(chain.trajectory, paper.trajectory, rtol=0, atol=1e-12)
    # With noise: each mean is the projection of its own state, and the log-prob recomputes exactly.
    noisy = sample_chain(net, SCHED, x_T, cfg, torch.Generator().manual_seed(4))
    ts = list(noisy.timesteps) + [-1]
    for k in range(5):
        a, an = SCHED.alpha_bar(ts[k]), SCHED.alpha_bar(ts[k + 1])
        mu = math.sqrt(an) * hand_x0(net, noisy.states[:, k], ts[k], a)
        np.testing.assert_allclose(noisy.means[:, k].numpy(), mu.numpy(), rtol=1e-10, atol=1e-12)
    lp = chain_log_prob(net, SCHED, noisy.states, cfg, batch_steps=True)
    torch.testing.assert_close(lp, noisy.log_probs, rtol=1e-12, atol=1e-10)
    ddim = sample_chain(net, SCHED, x_T, StochasticSamplerConfig(eta=eta, final_clip=None), noise=zeros)
    assert float((ddim.trajectory - paper.trajectory).abs().max()) > 1e-3  # the two chain kinds differ


def test_step_stds_match_the_recogdrive_table():
    stds = step_stds(SCHED, StochasticSamplerConfig())
    np.testing.assert_allclose(stds.numpy(), [0.738, 0.514, 0.295, 0.04, 0.04], atol=2e-3)
    lp_stds = step_stds(SCHED, StochasticSamplerConfig(), std_floor=0.1)
    np.testing.assert_allclose(lp_stds.numpy()[3:], [0.1, 0.1])


def test_chain_log_prob_equals_independent_gaussian_densities():
    net = LinearEps()
    cfg = StochasticSamplerConfig()
    x_T = torch.randn(3, 8, 3, dtype=torch.float64)
    chain = sample_chain(net, SCHED, x_T, cfg, torch.Generator().manual_seed(1))
    assert chain.states.shape == (3, 6, 8, 3) and chain.means.shape == (3, 5, 8, 3)
    assert chain.log_probs.shape == (3, 5) and torch.equal(chain.states[:, 0], x_T)
    # Independent recomputation: the DDIM(eta=1) mean written out by hand, densities from scipy.
    ts = list(chain.timesteps) + [-1]
    for k in range(5):
        a, an = SCHED.alpha_bar(ts[k]), SCHED.alpha_bar(ts[k + 1])
        x = chain.states[:, k]
        x0 = hand_x0(net, x, ts[k], a)
        eps_c = (x - math.sqrt(a) * x0) / math.sqrt(1 - a)
        sigma = math.sqrt((1 - an) / (1 - a) * (1 - a / an))
        mu = math.sqrt(an) * x0 + math.sqrt(max(1 - an - sigma**2, 0.0)) * eps_c
        std = max(sigma, cfg.min_std)
        expected = stats.norm.logpdf(chain.states[:, k + 1].numpy(), mu.numpy(), std).reshape(3, -1).sum(1)
        np.testing.assert_allclose(chain.log_probs[:, k].numpy(), expected, rtol=1e-10)
        np.testing.assert_allclose(chain.means[:, k].numpy(), mu.numpy(), rtol=1e-10)
        assert float(chain.stds[k]) == pytest.approx(std)


@pytest.mark.parametrize("batch_steps,row_order", [(False, "step_major"), (True, "step_major"), (True, "chain_major")])
def test_recomputed_log_prob_equals_sampling_time(batch_steps, row_order):
    net = LinearEps()
    cfg = StochasticSamplerConfig(noise_clip=None)
    chain = sample_chain(net, SCHED, torch.randn(4, 8, 3, dtype=torch.float64), cfg, torch.Generator().manual_seed(2))
    lp = chain_log_prob(net, SCHED, chain.states, cfg, batch_steps=batch_steps, row_order=row_order)
    torch.testing.assert_close(lp, chain.log_probs, rtol=1e-12, atol=1e-10)
    # Differentiable w.r.t. the network, and the gradient changes the log-prob when the network changes.
    lp.sum().backward()
    assert net.lin.weight.grad is not None and float(net.lin.weight.grad.abs().sum()) > 0
    with torch.no_grad():
        net.lin.weight.add_(0.05)
    with torch.no_grad():
        changed = chain_log_prob(net, SCHED, chain.states, cfg)
    assert float((changed - chain.log_probs).abs().max()) > 1e-3


def test_batched_row_orders_feed_the_documented_rows():
    chain = sample_chain(LinearEps(), SCHED, torch.randn(2, 8, 3, dtype=torch.float64), StochasticSamplerConfig(),
                         torch.Generator().manual_seed(5))
    seen = {}

    def spy(order):
        def eps_fn(x, s):
            seen[order] = (x.clone(), s.clone())
            return torch.zeros_like(x)
        return eps_fn

    for order in ("step_major", "chain_major"):
        chain_log_prob(spy(order), SCHED, chain.states, batch_steps=True, row_order=order)
    x_step, s_step = seen["step_major"]
    x_chain, s_chain = seen["chain_major"]
    assert torch.equal(x_step[1 * 2 + 1], chain.states[1, 1]) and int(s_step[1 * 2 + 1]) == 60  # step 1, chain 1
    assert torch.equal(x_chain[1 * 5 + 3], chain.states[1, 3]) and int(s_chain[1 * 5 + 3]) == 20  # chain 1, step 3
    with pytest.raises(ValueError, match="row_order"):
        chain_log_prob(spy("x"), SCHED, chain.states, batch_steps=True, row_order="random")


def test_surrogate_log_prob_options():
    net = LinearEps()
    cfg = StochasticSamplerConfig()
    chain = sample_chain(net, SCHED, torch.randn(2, 8, 3, dtype=torch.float64), cfg, torch.Generator().manual_seed(4))
    with torch.no_grad():
        lp = chain_log_prob(net, SCHED, chain.states, cfg, std_floor=0.1, reduce="mean", clamp=(-5.0, 2.0))
    assert lp.shape == (2, 5) and float(lp.max()) <= 2.0 and float(lp.min()) >= -5.0
    assert float((lp * 24 - chain.log_probs).abs().max()) > 1e-3  # a different density (wider last steps)


def test_explicit_noise_and_final_clip():
    net = LinearEps()
    x_T = torch.randn(2, 8, 3, dtype=torch.float64)
    z = torch.randn(5, 2, 8, 3, dtype=torch.float64) * 10
    cfg = StochasticSamplerConfig(noise_clip=5.0)
    c1 = sample_chain(net, SCHED, x_T, cfg, noise=z)
    c2 = sample_chain(net, SCHED, x_T, cfg, noise=z)
    assert torch.equal(c1.states, c2.states)
    assert float(c1.trajectory.abs().max()) <= 1.0 < float(c1.states[:, -1].abs().max())
    residual = (c1.states[:, 1:] - c1.means) / c1.stds.view(1, 5, 1, 1)
    assert float(residual.abs().max()) <= 5.0 + 1e-9
    with pytest.raises(ValueError, match="noise must have shape"):
        sample_chain(net, SCHED, x_T, cfg, noise=z[:3])


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="x_T"):
        sample(lambda x, s: x, SCHED, torch.zeros(8, 3))
    with pytest.raises(ValueError, match="eps_fn returned"):
        sample(lambda x, s: x[:, :4], SCHED, torch.zeros(1, 8, 3))
    with pytest.raises(ValueError, match="method"):
        SamplerConfig(method="euler")
    with pytest.raises(ValueError, match="min_std"):
        StochasticSamplerConfig(min_std=0.0)
    with pytest.raises(ValueError, match="chain method"):
        StochasticSamplerConfig(method="euler")
    with pytest.raises(ValueError, match="states must have shape"):
        chain_log_prob(lambda x, s: x, SCHED, torch.zeros(1, 3, 8, 3))
