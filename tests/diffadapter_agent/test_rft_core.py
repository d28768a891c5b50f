"""DiffGRPO core on a toy policy: chain log-probs, advantages, zero-variance groups, gradient paths, reference.

The toy policy (rft_fixtures.py) is a tiny MLP epsilon-network over a per-scene condition vector; a frozen linear
"backbone" and a trainable "history encoder" build the condition cache, so the cache has a frozen and a trainable
part like the real model's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn
from scipy.stats import norm

from diffadapter_agent.model.diffusion.samplers import StochasticSamplerConfig, chain_log_prob, sample_chain
from diffadapter_agent.model.diffusion.schedule import NoiseSchedule
from diffadapter_agent.training.rft.grpo import (GRPOConfig, group_advantages, pg_denominator_groups,
                                        policy_gradient_loss, step_weights)
from diffadapter_agent.training.rft.losses import (AnchorConfig, LogProbConfig, eps_mse_regularizer, k3_kl_regularizer,
                                          teacher_chain_bc_loss)
from diffadapter_agent.training.rft.policy import FrozenReference, eps_fn, trainable_named_parameters
from rft_fixtures import C, T, ToyPolicy

D_COND = 6


def toy_policy(seed: int = 0) -> ToyPolicy:
    """The shared toy policy in float64, with sin/cos time features, over a condition of length D_COND."""
    return ToyPolicy(seed, cond_dim=D_COND, dtype=torch.float64, time_features="sincos")


def _independent_mean(policy, cache, x, t, a, a_next, eta=1.0, clip=1.0):
    """Transition mean from the DiffGRPO spec (§7), in numpy float64, independent of the samplers module."""
    s = torch.full((x.shape[0],), t, dtype=torch.int64)
    with torch.no_grad():
        eps = policy.predict_eps(cache, torch.as_tensor(x), s).numpy()
    x0 = np.clip((x - math.sqrt(1 - a) * eps) / math.sqrt(a), -clip, clip)
    eps = (x - math.sqrt(a) * x0) / math.sqrt(1 - a)
    sig = eta * math.sqrt((1 - a_next) / (1 - a) * (1 - a / a_next))
    return math.sqrt(a_next) * x0 + math.sqrt(max(1 - a_next - sig**2, 0.0)) * eps, sig


@pytest.fixture(scope="module")
def setup():
    policy = toy_policy()
    schedule = NoiseSchedule()
    cfg = StochasticSamplerConfig()
    cond = torch.randn(D_COND, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    gen = torch.Generator().manual_seed(2)
    cache = policy.encode(cond)
    chain = sample_chain(eps_fn(policy.predict_eps, cache), schedule, torch.randn(5, T, C, generator=gen,
                         dtype=torch.float64), cfg, generator=gen)
    return policy, schedule, cfg, cond, chain


def _independent_log_prob(policy, schedule, cfg, cond, states, floor, clamp, reduce):
    ts = [80, 60, 40, 20, 0]
    nxt = ts[1:] + [-1]
    cache = policy.encode(cond).detach()
    out = []
    for k, (t, tn) in enumerate(zip(ts, nxt)):
        a, an = schedule.alpha_bar(t), schedule.alpha_bar(tn)
        x = states[:, k].numpy()
        mean, sig = _independent_mean(policy, cache, x, t, a, an)
        std = max(sig, floor)
        lp = norm.logpdf(states[:, k + 1].numpy(), loc=mean, scale=std).reshape(x.shape[0], -1)
        if clamp is not None:
            lp = np.clip(lp, *clamp)
        out.append(lp.sum(1) if reduce == "sum" else lp.mean(1))
    return np.stack(out, axis=1)  # (n, k)


def test_stored_chain_log_prob_is_sum_of_gaussian_transitions(setup):
    policy, schedule, cfg, cond, chain = setup
    cache = policy.encode(cond)
    exact = chain_log_prob(eps_fn(policy.predict_eps, cache), schedule, chain.states, cfg,
                           std_floor=None, reduce="sum", clamp=None, batch_steps=True)
    ref = _independent_log_prob(policy, schedule, cfg, cond, chain.states, cfg.min_std, None, "sum")
    np.testing.assert_allclose(exact.detach().numpy(), ref, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(chain.log_probs.numpy(), ref, rtol=1e-10, atol=1e-9)  # what sampling recorded


def test_default_surrogate_is_clamped_mean_with_floor_0_1(setup):
    policy, schedule, cfg, cond, chain = setup
    lp_cfg = LogProbConfig()
    assert (lp_cfg.std_floor, lp_cfg.reduction, lp_cfg.clamp) == (0.1, "mean", (-5.0, 2.0))
    cache = policy.encode(cond)
    got = chain_log_prob(eps_fn(policy.predict_eps, cache), schedule, chain.states, cfg,
                         std_floor=lp_cfg.std_floor, reduce=lp_cfg.reduction, clamp=lp_cfg.clamp, batch_steps=True)
    ref = _independent_log_prob(policy, schedule, cfg, cond, chain.states, 0.1, (-5.0, 2.0), "mean")
    np.testing.assert_allclose(got.detach().numpy(), ref, rtol=1e-10, atol=1e-10)


def test_group_advantages_normalised_per_group():
    rewards = torch.tensor([[0.0, 0.5, 1.0, 0.5], [0.2, 0.2, 0.9, 0.1], [0.7, 0.7, 0.7, 0.7]], dtype=torch.float64)
    adv = group_advantages(rewards, GRPOConfig(group_size=4))
    a = adv.advantages
    np.testing.assert_allclose(a[:2].mean(1).numpy(), 0.0, atol=1e-12)
    np.testing.assert_allclose(a[:2].std(1, unbiased=True).numpy(), 1.0, atol=1e-6)
    r0 = rewards[0].numpy()
    np.testing.assert_allclose(a[0].numpy(), (r0 - r0.mean()) / (r0.std(ddof=1) + 1e-8), rtol=1e-12)
    assert adv.informative.tolist() == [True, True, False]
    assert torch.equal(a[2], torch.zeros(4, dtype=torch.float64))  # exactly zero, not rounding residue
    assert adv.zero_variance_fraction == pytest.approx(1 / 3)
    assert pg_denominator_groups(adv, GRPOConfig()) == 2
    assert pg_denominator_groups(adv, GRPOConfig(zero_variance="keep")) == 3


def test_group_advantages_reject_bad_input():
    with pytest.raises(ValueError, match="shape"):
        group_advantages(torch.zeros(8))
    with pytest.raises(ValueError, match="NaN"):
        group_advantages(torch.tensor([[0.0, float("nan")]]))


def test_step_weights_discount_the_noisy_steps():
    w = step_weights(5, 0.6, dtype=torch.float64)
    np.testing.assert_allclose(w.numpy(), [0.6**4, 0.6**3, 0.6**2, 0.6, 1.0])


def _logp_with_grad(policy, schedule, cfg, cond, states):
    cache = policy.encode(cond)
    return chain_log_prob(eps_fn(policy.predict_eps, cache), schedule, states, cfg, std_floor=0.1,
                          reduce="mean", clamp=(-5.0, 2.0), batch_steps=True)


def _grads(policy):
    return {n: (p.grad.clone() if p.grad is not None else None)
            for n, p in trainable_named_parameters(policy.module).items()}


def test_zero_variance_groups_give_exactly_zero_policy_gradient(setup):
    policy, schedule, cfg, cond, chain = setup
    w = step_weights(5, 0.6, dtype=torch.float64)
    states = torch.stack([chain.states[:4], chain.states[1:5]])  # two groups of 4 chains: (2, 4, 6, 8, 3)
    rewards = torch.tensor([[0.3, 0.3, 0.3, 0.3], [0.1, 0.9, 0.4, 0.6]], dtype=torch.float64)
    adv = group_advantages(rewards, GRPOConfig(group_size=4))

    # the zero-variance group alone: exactly zero gradient
    policy.module.zero_grad(set_to_none=True)
    lp0 = _logp_with_grad(policy, schedule, cfg, cond, states[0])[None]
    policy_gradient_loss(lp0, adv.group(0), w).backward()
    for name, g in _grads(policy).items():
        assert g is None or torch.count_nonzero(g) == 0, name

    # both groups: equal to the informative group alone ("exclude": the mean runs over informative groups)
    policy.module.zero_grad(set_to_none=True)
    lp = torch.stack([_logp_with_grad(policy, schedule, cfg, cond, states[i]) for i in range(2)])
    policy_gradient_loss(lp, adv, w).backward()
    both = _grads(policy)
    policy.module.zero_grad(set_to_none=True)
    lp1 = _logp_with_grad(policy, schedule, cfg, cond, states[1])[None]
    policy_gradient_loss(lp1, adv.group(1), w).backward()
    alone = _grads(policy)
    for name in both:
        torch.testing.assert_close(both[name], alone[name], rtol=1e-12, atol=1e-14)
    # "keep" dilutes by the number of groups (ReCogDrive)
    policy.module.zero_grad(set_to_none=True)
    lp = torch.stack([_logp_with_grad(policy, schedule, cfg, cond, states[i]) for i in range(2)])
    policy_gradient_loss(lp, adv, w, GRPOConfig(zero_variance="keep")).backward()
    for name, g in _grads(policy).items():
        torch.testing.assert_close(g, alone[name] / 2, rtol=1e-12, atol=1e-14)
    policy.module.zero_grad(set_to_none=True)


def test_gradient_flows_only_through_the_transition_means(setup):
    """d L_PG / d theta == sum_k A w_k (x_{k+1} - mu)/s^2 . d mu / d theta / 24 (no clamp active)."""
    policy, schedule, cfg, cond, chain = setup
    states = chain.states[:4].clone().requires_grad_(True)  # would collect a gradient if one leaked
    rewards = torch.tensor([[0.1, 0.9, 0.4, 0.6]], dtype=torch.float64, requires_grad=True)
    adv = group_advantages(rewards, GRPOConfig(group_size=4))
    assert not adv.advantages.requires_grad
    w = step_weights(5, 0.6, dtype=torch.float64)
    policy.module.zero_grad(set_to_none=True)
    cache = policy.encode(cond)
    lp = chain_log_prob(eps_fn(policy.predict_eps, cache), schedule, states, cfg, std_floor=0.1,
                        reduce="mean", clamp=None, batch_steps=True)
    policy_gradient_loss(lp[None], adv, w).backward()
    auto = _grads(policy)
    assert states.grad is None and rewards.grad is None

    # surrogate built from the means alone: only mu carries theta
    policy.module.zero_grad(set_to_none=True)
    cache = policy.encode(cond)
    ts, nxt = [80, 60, 40, 20, 0], [60, 40, 20, 0, -1]
    x = states.detach()
    surrogate = 0.0
    for k, (t, tn) in enumerate(zip(ts, nxt)):
        a, an = schedule.alpha_bar(t), schedule.alpha_bar(tn)
        eps = policy.predict_eps(cache, x[:, k], torch.full((4,), t))
        x0 = ((x[:, k] - math.sqrt(1 - a) * eps) / math.sqrt(a)).clamp(-1, 1)
        eps_c = (x[:, k] - math.sqrt(a) * x0) / math.sqrt(1 - a)
        sig = math.sqrt((1 - an) / (1 - a) * (1 - a / an))
        mu = math.sqrt(an) * x0 + math.sqrt(max(1 - an - sig**2, 0.0)) * eps_c
        s = max(sig, 0.1)
        score = ((x[:, k + 1] - mu) / s**2).detach()
        surrogate = surrogate + (adv.advantages[0][:, None, None] * w[k] * score * mu).sum()
    (-surrogate / (4 * 5 * 24)).backward()
    for name, g in _grads(policy).items():
        torch.testing.assert_close(auto[name], g, rtol=1e-9, atol=1e-12)
    policy.module.zero_grad(set_to_none=True)


def test_ppo_clip_first_update_equals_reinforce(setup):
    policy, schedule, cfg, cond, chain = setup
    rewards = torch.tensor([[0.1, 0.9, 0.4, 0.6]], dtype=torch.float64)
    adv = group_advantages(rewards, GRPOConfig(group_size=4))
    w = step_weights(5, 0.6, dtype=torch.float64)
    grads = []
    for clip in (None, 0.2):
        policy.module.zero_grad(set_to_none=True)
        lp = _logp_with_grad(policy, schedule, cfg, cond, chain.states[:4])[None]
        policy_gradient_loss(lp, adv, w, GRPOConfig(clip_eps=clip), old_logp=lp.detach()).backward()
        grads.append(_grads(policy))
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-12, atol=1e-14)
    policy.module.zero_grad(set_to_none=True)


def test_frozen_reference_refuses_a_trainable_parameter_tied_to_another_name():
    # the reference swaps its tensors by name without searching for ties (that search walked the whole VLM per call)
    policy = toy_policy(seed=3)
    policy.module["alias"] = nn.Linear(8, 8)
    policy.module["alias"].weight = policy.module["history"].weight  # one trainable tensor, two names
    with pytest.raises(ValueError, match="tied"):
        FrozenReference(policy)


def test_frozen_reference_is_outside_the_state_dict_and_stays_fixed():
    policy = toy_policy(seed=3)
    ref = FrozenReference(policy)
    # the state_dict holds exactly the module's own parameters: no copy of the reference was registered
    assert set(policy.module.state_dict()) == set(dict(policy.module.named_parameters()))
    assert set(ref.tensors) == set(trainable_named_parameters(policy.module))  # trainable ones only
    assert all(not t.requires_grad for t in ref.tensors.values())
    cond = torch.randn(D_COND, dtype=torch.float64)
    x = torch.randn(3, T, C, dtype=torch.float64)
    s = torch.tensor([80, 40, 0])
    before = ref.predict_eps(ref.encode(cond), x, s)
    with torch.no_grad():
        for p in trainable_named_parameters(policy.module).values():
            p.add_(0.1)
    after_ref = ref.predict_eps(ref.encode(cond), x, s)
    now = policy.predict_eps(policy.encode(cond), x, s)
    torch.testing.assert_close(before, after_ref, rtol=0, atol=0)  # the reference kept the SFT weights
    assert not torch.allclose(now, before)  # the policy itself moved
    assert not after_ref.requires_grad


def test_anchor_losses():
    lp = torch.tensor([[-1.0, -2.0], [-3.0, 0.0]])
    assert float(teacher_chain_bc_loss(lp)) == pytest.approx(1.5)
    a = torch.ones(2, 8, 3, requires_grad=True)
    b = torch.zeros(2, 8, 3)
    loss = eps_mse_regularizer(a, b)
    assert float(loss.detach()) == pytest.approx(1.0)
    loss.backward()
    torch.testing.assert_close(a.grad, torch.full_like(a, 2.0 / 48))
    same = torch.tensor([-1.0, 0.5])
    assert float(k3_kl_regularizer(same, same)) == 0.0
    assert float(k3_kl_regularizer(torch.tensor([0.0]), torch.tensor([-1.0]))) == pytest.approx(math.exp(-1))
    with pytest.raises(ValueError, match="bc_weight"):
        AnchorConfig(bc_weight=-1)
    with pytest.raises(ValueError, match="clamp_min"):
        LogProbConfig(clamp_min=None)
