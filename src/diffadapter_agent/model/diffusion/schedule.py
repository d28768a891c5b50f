"""DDPM noise schedule for trajectory diffusion (S = 100 training steps).

Conventions (read these before the code):

* Timesteps are 0-indexed integers ``t in {0, ..., S-1}``; the paper's ``s in {1, ..., S}`` is ``t = s - 1``.
  ``t = S - 1`` is the noisiest level. The sentinel ``t = -1`` means "clean data" (``alpha_bar = 1``); samplers use
  it as the target level of their last step.
* ``alpha_bar[t]`` (the paper's ``\\bar\\alpha_s``) is the signal fraction of ``x_t``:
  ``x_t = sqrt(alpha_bar[t]) * x_0 + sqrt(1 - alpha_bar[t]) * eps`` with ``eps ~ N(0, I)``.
* All schedule arithmetic is float64; values are cast to the tensor's dtype only where they meet a tensor.
  Timesteps used by samplers are host ints, so no device sync is needed to read a schedule value.

Choice of beta schedule (the paper only says "DDPM ... 100 diffusion steps"): the cosine schedule of improved
DDPM (Nichol & Dhariwal 2021, offset s = 0.008, betas clipped at 0.999). Reasons:

1. With only 100 steps the original linear schedule (beta 1e-4 .. 0.02, designed for 1000 steps) would end at
   ``alpha_bar[99] ~ 0.37``: the last level would still hold most of the signal, so sampling from N(0, I) would be
   far off the training distribution. The cosine schedule reaches ``alpha_bar[99] ~ 2.4e-7`` by construction.
2. ReCogDrive's DiffGRPO, which the paper's RFT stage follows, uses exactly this schedule with T = 100; keeping it
   makes the stochastic-chain statistics (sigma per step, the std floors) comparable to that reference.

A linearly spaced alternative (``kind="linear"``) rescales DDPM's beta range by ``1000 / S`` so that it also
reaches a near-zero ``alpha_bar`` at ``S`` steps; it exists for ablations only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

SCHEDULE_KINDS = ("cosine", "linear")
TIMESTEP_SPACINGS = ("leading", "trailing", "linspace")
CLEAN_TIMESTEP = -1  # sentinel timestep: alpha_bar = 1 (clean data)


@dataclass(frozen=True)
class NoiseScheduleConfig:
    """How the forward (noising) process is defined.

    Attributes:
        num_train_steps: S, the number of DDPM training levels (paper: 100).
        kind: "cosine" (default, improved-DDPM) or "linear" (DDPM's range rescaled by 1000 / S).
        cosine_offset: s in the cosine schedule's ``cos^2(((t/S) + s) / (1 + s) * pi/2)``; dimensionless.
        max_beta: upper clip on every beta_t (the cosine schedule's last beta would otherwise be 1).
        linear_beta_start: first beta of the linear schedule at the 1000-step reference (rescaled by 1000 / S).
        linear_beta_end: last beta of the linear schedule at the 1000-step reference (rescaled by 1000 / S).
    """

    num_train_steps: int = 100
    kind: str = "cosine"
    cosine_offset: float = 0.008
    max_beta: float = 0.999
    linear_beta_start: float = 1e-4
    linear_beta_end: float = 0.02

    def __post_init__(self) -> None:
        if self.num_train_steps < 2:
            raise ValueError(f"num_train_steps must be >= 2, got {self.num_train_steps}")
        if self.kind not in SCHEDULE_KINDS:
            raise ValueError(f"schedule kind must be one of {SCHEDULE_KINDS}, got {self.kind!r}")
        if not 0.0 < self.max_beta < 1.0:
            raise ValueError(f"max_beta must lie in (0, 1), got {self.max_beta}")
        if self.cosine_offset < 0.0:
            raise ValueError(f"cosine_offset must be >= 0, got {self.cosine_offset}")
        if not 0.0 < self.linear_beta_start < self.linear_beta_end:
            raise ValueError(
                "linear betas must satisfy 0 < start < end, got "
                f"start={self.linear_beta_start}, end={self.linear_beta_end}"
            )


def cosine_betas(num_steps: int, offset: float = 0.008, max_beta: float = 0.999) -> Tensor:
    """Improved-DDPM cosine betas, float64 of shape (num_steps,).

    ``beta_t = 1 - f(t + 1) / f(t)`` with ``f(u) = cos^2((u / S + offset) / (1 + offset) * pi / 2)``, clipped.
    """
    u = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    f = torch.cos((u + offset) / (1.0 + offset) * (math.pi / 2.0)) ** 2
    return torch.clamp(1.0 - f[1:] / f[:-1], max=max_beta)


def linear_betas(num_steps: int, start: float = 1e-4, end: float = 0.02) -> Tensor:
    """DDPM's linear betas with the range rescaled from 1000 steps to ``num_steps``; float64 (num_steps,)."""
    scale = 1000.0 / num_steps
    return torch.linspace(start * scale, min(end * scale, 0.999), num_steps, dtype=torch.float64)


class NoiseSchedule:
    """The forward process q(x_t | x_0) and the algebra samplers and losses need.

    Attributes:
        config: the :class:`NoiseScheduleConfig` it was built from.
        betas: float64 (S,).
        alphas_cumprod: float64 (S,), strictly decreasing, in (0, 1).
    """

    def __init__(self, config: NoiseScheduleConfig | None = None) -> None:
        self.config = config or NoiseScheduleConfig()
        c = self.config
        if c.kind == "cosine":
            betas = cosine_betas(c.num_train_steps, c.cosine_offset, c.max_beta)
        else:
            betas = linear_betas(c.num_train_steps, c.linear_beta_start, c.linear_beta_end)
        self.betas = betas
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)
        self._alpha_bar_list = [float(a) for a in self.alphas_cumprod]  # host copy for scalar look-ups

    @property
    def num_train_steps(self) -> int:
        return self.config.num_train_steps

    # ----------------------------------------------------------------------------------------------- look-ups
    def alpha_bar(self, t: int) -> float:
        """``alpha_bar`` at one host-int timestep; ``t = -1`` (:data:`CLEAN_TIMESTEP`) gives 1.0."""
        if t == CLEAN_TIMESTEP:
            return 1.0
        if not 0 <= t < self.num_train_steps:
            raise ValueError(f"timestep {t} is outside [0, {self.num_train_steps - 1}] (or -1 for clean)")
        return self._alpha_bar_list[t]

    def alpha_bar_at(self, t: Tensor, like: Tensor) -> Tensor:
        """``alpha_bar[t]`` for a batch of timesteps (B,) int, shaped (B, 1, ..., 1) to broadcast against ``like``."""
        if t.dtype not in (torch.int32, torch.int64):
            raise ValueError(f"timesteps must be an integer tensor, got dtype {t.dtype}")
        t_cpu = t.detach().to("cpu", torch.int64)
        if t_cpu.numel() and (int(t_cpu.min()) < 0 or int(t_cpu.max()) >= self.num_train_steps):
            raise ValueError(
                f"timesteps must lie in [0, {self.num_train_steps - 1}], got min {int(t_cpu.min())}, "
                f"max {int(t_cpu.max())}"
            )
        a = self.alphas_cumprod[t_cpu].to(device=like.device, dtype=like.dtype)
        return a.reshape(-1, *([1] * (like.dim() - 1)))

    # ------------------------------------------------------------------------------------- forward process
    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """Sample ``x_t ~ q(x_t | x_0)`` given the noise: ``sqrt(a) x0 + sqrt(1 - a) noise``.

        Args:
            x0: clean (normalised) trajectories, (B, ...).
            noise: standard-normal noise of the same shape.
            t: (B,) integer timesteps in [0, S-1].
        """
        if x0.shape != noise.shape:
            raise ValueError(f"x0 {tuple(x0.shape)} and noise {tuple(noise.shape)} must have the same shape")
        if t.shape != (x0.shape[0],):
            raise ValueError(f"timesteps must have shape ({x0.shape[0]},), got {tuple(t.shape)}")
        a = self.alpha_bar_at(t, x0)
        return a.sqrt() * x0 + (1.0 - a).sqrt() * noise

    def sample_timesteps(
        self, batch: int, generator: torch.Generator | None = None, device: torch.device | str = "cpu"
    ) -> Tensor:
        """Training timesteps drawn uniformly from {0, ..., S-1}; (batch,) int64 on ``device``."""
        t = torch.randint(0, self.num_train_steps, (batch,), generator=generator, dtype=torch.int64)
        return t.to(device)

    def training_pair(
        self, x0: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One DDPM training example per row: returns ``(x_t, t, eps)``; the regression target is ``eps``.

        ``t`` (B,) is uniform over the S levels and ``eps`` is drawn with ``generator`` (on CPU, then moved to
        ``x0``'s device, so a seed gives the same draw on every device).
        """
        t = self.sample_timesteps(x0.shape[0], generator)
        eps = torch.randn(x0.shape, generator=generator, dtype=x0.dtype).to(x0.device)
        t = t.to(x0.device)
        return self.add_noise(x0, eps, t), t, eps


def sampling_timesteps(num_train_steps: int, num_steps: int, spacing: str = "leading") -> tuple[int, ...]:
    """The ``num_steps`` levels a reduced-step sampler visits, noisiest first (host ints).

    * ``"leading"`` (default; DDIM's original spacing and ReCogDrive's): ``t_i = i * (S // N)``, so S = 100,
      N = 5 gives (80, 60, 40, 20, 0). Exactly equally spaced; the last step runs at ``t = 0``.
    * ``"trailing"``: ``round(S - i * S / N) - 1``, S = 100, N = 5 gives (99, 79, 59, 39, 19); the first step
      sees the noisiest level, which matches a pure-noise start best.
    * ``"linspace"``: ``round(linspace(S - 1, 0, N))``, S = 100, N = 5 gives (99, 74, 50, 25, 0); spacing equal up to
      rounding.

    Each sampler step goes from ``t_i`` to ``t_{i+1}``; the last goes to the clean level (``t = -1``).
    """
    if spacing not in TIMESTEP_SPACINGS:
        raise ValueError(f"timestep spacing must be one of {TIMESTEP_SPACINGS}, got {spacing!r}")
    if not 1 <= num_steps <= num_train_steps:
        raise ValueError(f"num_steps ({num_steps}) must lie in [1, num_train_steps ({num_train_steps})]")
    if spacing == "leading":
        stride = num_train_steps // num_steps
        steps = [i * stride for i in range(num_steps)]
    elif spacing == "trailing":
        ratio = num_train_steps / num_steps
        steps = [int(round(num_train_steps - i * ratio)) - 1 for i in range(num_steps)]
    else:
        span = num_train_steps - 1
        steps = [int(round(span - i * span / max(num_steps - 1, 1))) for i in range(num_steps)]
    steps = sorted(set(steps), reverse=True)
    if len(steps) != num_steps:  # only possible through rounding collisions; guard anyway
        raise ValueError(f"{spacing!r} spacing gives repeated timesteps for S={num_train_steps}, N={num_steps}")
    return tuple(steps)


def denoising_loss(eps_pred: Tensor, eps: Tensor, weights: Tensor | None = None) -> Tensor:
    """The paper's L_denoise: mean squared error between predicted and true noise.

    Args:
        eps_pred, eps: (B, H, d).
        weights: optional (B,) per-sample weights (e.g. to drop invalid samples); the loss is the weighted mean
            of the per-sample MSE.
    """
    if eps_pred.shape != eps.shape:
        raise ValueError(f"eps_pred {tuple(eps_pred.shape)} and eps {tuple(eps.shape)} differ in shape")
    per_sample = (eps_pred - eps).pow(2).flatten(1).mean(dim=1)  # (B,)
    if weights is None:
        return per_sample.mean()
    if weights.shape != per_sample.shape:
        raise ValueError(f"weights must have shape {tuple(per_sample.shape)}, got {tuple(weights.shape)}")
    return (per_sample * weights).sum() / weights.sum().clamp_min(1e-12)
