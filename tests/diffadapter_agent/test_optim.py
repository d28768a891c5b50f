"""The SFT learning-rate schedule: linear warm-up, cosine to the floor."""
import math

import pytest
import torch

from diffadapter_agent.training.optim import OptimConfig, build_optimizer, build_scheduler, lr_at


def test_warmup_then_cosine_to_the_floor():
    cfg = OptimConfig(lr=1e-5, min_lr=1e-6, warmup_steps=500, total_steps=2500)
    assert lr_at(0, cfg) == pytest.approx(1e-5 / 500)
    assert lr_at(249, cfg) == pytest.approx(0.5e-5)
    assert lr_at(499, cfg) == pytest.approx(1e-5)
    assert lr_at(500, cfg) == pytest.approx(1e-5)
    assert lr_at(1500, cfg) == pytest.approx(1e-6 + 0.5 * 9e-6)  # half-way through the cosine
    assert lr_at(2500, cfg) == pytest.approx(1e-6) and lr_at(10_000, cfg) == pytest.approx(1e-6)
    decay = [lr_at(s, cfg) for s in range(500, 2501, 100)]
    assert all(a >= b for a, b in zip(decay, decay[1:]))


def test_scheduler_follows_lr_at_and_optimizer_takes_only_trainable():
    cfg = OptimConfig(lr=1e-3, min_lr=1e-4, warmup_steps=3, total_steps=10)
    frozen, trained = torch.nn.Parameter(torch.zeros(2), requires_grad=False), torch.nn.Parameter(torch.zeros(2))
    opt = build_optimizer([frozen, trained], cfg)
    assert len(opt.param_groups[0]["params"]) == 1
    sched = build_scheduler(opt, cfg)
    seen = []
    for _ in range(12):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx([lr_at(s, cfg) for s in range(12)])


def test_bad_values_are_rejected():
    with pytest.raises(ValueError, match="min_lr"):
        OptimConfig(lr=1e-5, min_lr=1e-4)
    with pytest.raises(ValueError, match="no trainable parameters"):
        build_optimizer([torch.nn.Parameter(torch.zeros(1), requires_grad=False)], OptimConfig())
    assert math.isclose(lr_at(0, OptimConfig(warmup_steps=0, total_steps=5, lr=2.0, min_lr=1.0)), 2.0)
