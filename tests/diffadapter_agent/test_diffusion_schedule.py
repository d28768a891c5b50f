"""The DDPM schedule: shape, monotonicity, the forward process and the reduced-step levels."""

import math

import pytest
import torch

from diffadapter_agent.model.diffusion import NoiseSchedule, NoiseScheduleConfig, denoising_loss, sampling_timesteps


@pytest.fixture(scope="module")
def schedule() -> NoiseSchedule:
    return NoiseSchedule()


@pytest.mark.parametrize("kind", ["cosine", "linear"])
def test_alphas_cumprod_strictly_decreasing_in_unit_interval(kind):
    sched = NoiseSchedule(NoiseScheduleConfig(kind=kind))
    a = sched.alphas_cumprod
    assert a.shape == (100,) and a.dtype == torch.float64
    assert torch.all(a[1:] < a[:-1])
    assert 0.0 < float(a[-1]) < 1e-3 and 0.99 < float(a[0]) < 1.0
    assert torch.all((sched.betas > 0) & (sched.betas <= 0.999))


def test_cosine_values_match_the_recogdrive_table(schedule):
    # alpha_bar at the five leading levels, as tabulated for ReCogDrive's T = 100 cosine schedule.
    expected = {80: 0.085, 60: 0.326, 40: 0.633, 20: 0.889, 0: 0.9994}
    for t, value in expected.items():
        assert schedule.alpha_bar(t) == pytest.approx(value, abs=6e-4)
    assert schedule.alpha_bar(-1) == 1.0


def test_alpha_bar_rejects_out_of_range(schedule):
    with pytest.raises(ValueError, match="timestep 100"):
        schedule.alpha_bar(100)
    with pytest.raises(ValueError, match="integer"):
        schedule.alpha_bar_at(torch.tensor([1.0]), torch.zeros(1, 8, 3))


def test_add_noise_mean_and_variance(schedule):
    g = torch.Generator().manual_seed(0)
    n, t = 200_000, 40
    x0 = torch.full((n, 1, 1), 0.7, dtype=torch.float64)
    noise = torch.randn(x0.shape, generator=g, dtype=torch.float64)
    xt = schedule.add_noise(x0, noise, torch.full((n,), t))
    a = schedule.alpha_bar(t)
    assert float(xt.mean()) == pytest.approx(math.sqrt(a) * 0.7, abs=5e-3)
    assert float(xt.var()) == pytest.approx(1.0 - a, rel=1e-2)


def test_add_noise_exact_per_row(schedule):
    x0, noise = torch.randn(3, 8, 3, dtype=torch.float64), torch.randn(3, 8, 3, dtype=torch.float64)
    t = torch.tensor([0, 50, 99])
    xt = schedule.add_noise(x0, noise, t)
    for i in range(3):
        a = schedule.alpha_bar(int(t[i]))
        torch.testing.assert_close(xt[i], math.sqrt(a) * x0[i] + math.sqrt(1 - a) * noise[i])
    with pytest.raises(ValueError, match="same shape"):
        schedule.add_noise(x0, noise[:, :4], t)


def test_training_pair_is_seeded_and_consistent(schedule):
    x0 = torch.randn(16, 8, 3)
    xt1, t1, e1 = schedule.training_pair(x0, torch.Generator().manual_seed(3))
    xt2, t2, e2 = schedule.training_pair(x0, torch.Generator().manual_seed(3))
    assert torch.equal(xt1, xt2) and torch.equal(t1, t2) and torch.equal(e1, e2)
    assert int(t1.min()) >= 0 and int(t1.max()) <= 99 and t1.dtype == torch.int64
    torch.testing.assert_close(xt1, schedule.add_noise(x0, e1, t1))
    assert float(denoising_loss(e1, e1)) == 0.0
    assert float(denoising_loss(e1 + 1.0, e1)) == pytest.approx(1.0)


def test_leading_levels_are_equally_spaced():
    assert sampling_timesteps(100, 5, "leading") == (80, 60, 40, 20, 0)
    assert sampling_timesteps(100, 5, "trailing") == (99, 79, 59, 39, 19)
    assert sampling_timesteps(100, 5, "linspace") == (99, 74, 50, 25, 0)
    for n in (1, 2, 3, 4, 10, 20):
        ts = sampling_timesteps(100, n)
        assert len(ts) == n and ts[-1] == 0
        gaps = {a - b for a, b in zip(ts, ts[1:])}
        assert len(gaps) <= 1  # one common stride
    with pytest.raises(ValueError, match="num_steps"):
        sampling_timesteps(100, 101)
    with pytest.raises(ValueError, match="spacing"):
        sampling_timesteps(100, 5, "uniform")


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="kind"):
        NoiseScheduleConfig(kind="sigmoid")
    with pytest.raises(ValueError, match="num_train_steps"):
        NoiseScheduleConfig(num_train_steps=1)
