"""The RFT loop on a toy policy and a toy reward (rft_fixtures.py): what changes, what is written, exact resumption,
learning."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from diffadapter_agent.model.diffusion.schedule import NoiseSchedule
from diffadapter_agent.training.rft.grpo import GRPOConfig
from diffadapter_agent.training.rft.history import RFTLog
from diffadapter_agent.training.rft.policy import FrozenReference
from diffadapter_agent.training.rft.rewards import GroupScores
from diffadapter_agent.training.rft.trainer import CheckpointSpec, ModuleCheckpointer, RFTConfig, RFTTrainer
from rft_fixtures import FEATURES, TOKENS, C, T, ToyPolicy, ToyReward

def _trainer(tmp_path, policy, **cfg):
    config = RFTConfig(epochs=cfg.pop("epochs", 2), scenes_per_step=cfg.pop("scenes_per_step", 3),
                       grpo=GRPOConfig(group_size=4), **cfg)
    return RFTTrainer(policy, NoiseSchedule(), ToyReward(), FEATURES.__getitem__, lambda x: x, TOKENS, tmp_path,
                      ModuleCheckpointer(policy.module, CheckpointSpec(kind="toy", config={"toy": True})), config,
                      eval_tokens=TOKENS[:2], eval_reward=ToyReward())


def _params(module):
    return {n: p.detach().clone() for n, p in module.named_parameters()}


def test_short_run_changes_only_trainable_weights_and_writes_artifacts(tmp_path):
    policy = ToyPolicy()
    trainer = _trainer(tmp_path, policy, max_steps=3, lr=1e-3, min_lr=1e-4)
    ref_before = {k: v.clone() for k, v in trainer.reference.tensors.items()}
    before = _params(policy.module)
    records = trainer.fit()
    after = _params(policy.module)

    assert [r.step for r in records] == [1, 2, 3]
    for name in before:
        frozen = name.startswith("backbone.")
        assert torch.equal(before[name], after[name]) == frozen, name
    for name, t in trainer.reference.tensors.items():
        assert torch.equal(t, ref_before[name]), name
    assert records[0].lr == pytest.approx(1e-3) and records[-1].lr < records[0].lr
    for r in records:
        assert r.time_sampling > 0 and r.time_scoring >= 0 and r.time_backward > 0
        assert 0.0 <= r.zero_variance_fraction <= 1.0 and np.isfinite(r.loss)
        assert r.bc_loss != 0.0 and r.ref_loss >= 0.0

    ckpt = tmp_path / "checkpoints" / "step_0000003"
    assert (tmp_path / "checkpoints" / "LATEST").read_text().strip() == ckpt.name
    stored = load_file(str(ckpt / "model.safetensors"))
    assert set(stored) == {n for n, p in policy.module.named_parameters() if p.requires_grad}
    header = json.loads((ckpt / "config.json").read_text())
    assert header["kind"] == "toy" and header["meta"]["rft"]["step"] == 3
    steps, evals = RFTLog(tmp_path).read()
    assert len(steps) == 3 and [e.step for e in evals] == [0, 2, 3]  # start, end of epoch 0, end of run
    assert (tmp_path / "rft_curves.png").stat().st_size > 10_000


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    full = ToyPolicy()
    _trainer(tmp_path / "full", full, max_steps=3, lr=1e-3, plot=False).fit()

    part = ToyPolicy()
    first = _trainer(tmp_path / "part", part, max_steps=3, lr=1e-3, plot=False)
    first.fit(stop_at=2)  # as if interrupted after step 2
    resumed_policy = ToyPolicy()  # same frozen backbone; trainable weights perturbed: resume must overwrite them
    with torch.no_grad():
        for p in resumed_policy.module.parameters():
            if p.requires_grad:
                p.add_(0.5)
    resumed = _trainer(tmp_path / "part", resumed_policy, max_steps=3, lr=1e-3, plot=False)
    resumed.reference = FrozenReference(resumed_policy, first.reference.tensors)  # the SFT weights, as the CLI does
    assert resumed.resume() and resumed.step == 2
    resumed.fit()
    for (name, a), b in zip(full.module.named_parameters(), resumed_policy.module.parameters()):
        if a.requires_grad:
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7, msg=name)
    steps, _ = RFTLog(tmp_path / "part").read()
    assert [r.step for r in steps] == [1, 2, 3]


def test_zero_variance_fraction_is_logged(tmp_path):
    class ConstantReward(ToyReward):
        def __call__(self, tokens, trajectories):
            out = super().__call__(tokens, trajectories)
            r = out.reward.copy()
            r[0] = 0.5  # the first group of every step has equal rewards
            return GroupScores(reward=r, score=r, nc=out.nc, dac=out.dac, ep=r, ttc=out.ttc, comfort=out.comfort)

    trainer = _trainer(tmp_path, ToyPolicy(), max_steps=1, plot=False)
    trainer.reward = ConstantReward()
    (record,) = trainer.fit()
    assert record.zero_variance_fraction == pytest.approx(1 / 3)


def _toy_sft(policy: ToyPolicy, shift: float, steps: int = 200) -> None:
    """Fit the toy denoiser to targets offset by ``shift`` (a biased SFT policy for RFT to correct)."""
    schedule = NoiseSchedule()
    alpha_bar = torch.tensor([schedule.alpha_bar(t) for t in range(schedule.num_train_steps)])
    opt = torch.optim.Adam([p for p in policy.module.parameters() if p.requires_grad], lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    targets = {k: torch.tensor(v, dtype=torch.float32) for k, v in ToyReward().targets.items()}
    for _ in range(steps):
        loss = 0.0
        for tok in TOKENS:
            x0 = targets[tok] + shift + 0.1 * torch.randn(16, T, C, generator=gen)
            t = torch.randint(0, schedule.num_train_steps, (16,), generator=gen)
            eps = torch.randn(16, T, C, generator=gen)
            a = alpha_bar[t][:, None, None]
            x_t = a.sqrt() * x0 + (1 - a).sqrt() * eps
            loss = loss + ((policy.predict_eps(policy.encode(FEATURES[tok]), x_t, t) - eps) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_rft_raises_the_toy_reward(tmp_path):
    """From a biased toy SFT policy, 20 steps of pure policy gradient raise the deterministic-sampling reward."""
    from diffadapter_agent.training.rft.losses import AnchorConfig

    policy = ToyPolicy()
    _toy_sft(policy, shift=0.3)
    trainer = _trainer(tmp_path, policy, epochs=20, scenes_per_step=6, lr=3e-3, min_lr=3e-3, plot=False,
                       anchors=AnchorConfig(bc_weight=0.0, ref_weight=0.0))
    before = trainer.evaluate(TOKENS, ToyReward()).reward.mean()
    trainer.fit()
    after = trainer.evaluate(TOKENS, ToyReward()).reward.mean()
    assert after > before + 0.08, (before, after)


class RebindToyPolicy(ToyPolicy):
    """The toy with a two-part cache (frozen "VLM" part, trainable part) and the ``rebind`` hook."""

    def encode(self, features):
        with torch.no_grad():
            frozen = self.module["backbone"](features)
        return frozen, self.module["history"](frozen)

    def rebind(self, cache, features):
        return cache[0], self.module["history"](cache[0])

    def predict_eps(self, cache, x_s, s):
        return super().predict_eps(cache[1], x_s, s)


def test_kept_condition_caches_change_nothing_but_the_cost(tmp_path):
    runs = []
    for keep in (0, 16):
        policy = RebindToyPolicy()
        calls = []
        encode = policy.encode
        policy.encode = lambda f, _e=encode: calls.append(1) or _e(f)
        trainer = _trainer(tmp_path / str(keep), policy, max_steps=4, lr=1e-3, plot=False,
                           condition_cache_scenes=keep)
        trainer.fit()
        runs.append(({n: p.detach().clone() for n, p in policy.module.named_parameters()}, len(calls)))
    (plain, n_plain), (kept, n_kept) = runs
    for name in plain:
        torch.testing.assert_close(plain[name], kept[name], rtol=0, atol=0, msg=name)
    evaluations = 3 * 2  # start + two end-of-epoch evaluations of two tokens each (they encode afresh)
    assert n_plain == 4 * 3 + evaluations  # 4 steps of 3 scenes
    assert n_kept == len(TOKENS) + evaluations  # each training scene's frozen part encoded once


def test_moving_average_is_a_trailing_mean():
    from diffadapter_agent.training.rft.history import moving_average

    assert moving_average([1.0, 3.0, 5.0, 7.0], 2) == [1.0, 2.0, 4.0, 6.0]
    assert moving_average([2.0, 4.0], 1) == [2.0, 4.0]
