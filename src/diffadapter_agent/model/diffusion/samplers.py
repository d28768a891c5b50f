"""Reduced-step samplers for the trajectory denoiser, decoupled from the network.

A sampler only sees an :class:`EpsFn`: ``eps_fn(x_s, s) -> eps`` with ``x_s`` (B, H, d) in normalised space and
``s`` (B,) int64 timesteps. The model wraps its condition cache in such a closure (one condition forward per scene,
then one cheap call per step); tests use toy closures. The sampler never sees the VLM, the VLM never sees the
schedule.

Three samplers share one step structure. At level ``t`` with ``a = alpha_bar[t]`` and next level ``t'``
(``a' = alpha_bar[t']``, ``a' = 1`` after the last step):

    eps_hat = eps_fn(x_t, t)
    x0_hat  = clip((x_t - sqrt(1 - a) eps_hat) / sqrt(a), -c, c)           # paper, appendix, "x0 projection"

* **x0 projection** (the paper's deterministic sampler, default): ``x_t' = sqrt(a') x0_hat``. The state carries no
  noise term after the first step; the last step returns ``x0_hat``.
* **DDIM, eta = 0**: ``eps' = (x_t - sqrt(a) x0_hat) / sqrt(1 - a)`` (the noise consistent with the clipped
  estimate), ``x_t' = sqrt(a') x0_hat + sqrt(1 - a') eps'``.
* **Stochastic (DiffGRPO chains)**: ``x_t' = mu + std z`` with ``sigma = eta sqrt((1 - a') / (1 - a) (1 - a / a'))``
  and ``std = max(sigma, min_std)``. The floor keeps exploration noise on the last steps, where sigma is ~0
  (DiffGRPO needs it; ReCogDrive uses 0.04). The mean is one of two:

  - ``method="ddim"`` (ReCogDrive's chains): ``mu = sqrt(a') x0_hat + sqrt(max(1 - a' - sigma^2, 0)) eps'``;
    with eta = 1 and stride 1 this is the DDPM ancestral step.
  - ``method="x0_projection"``: ``mu = sqrt(a') x0_hat``, the paper's deterministic update, so the
    deterministic sampler is exactly the chain with every draw set to zero. A policy gradient on these chains
    improves the sampler that is evaluated (docs/diffgrpo.md).

The stochastic sampler returns the whole chain (x_T .. x_0), the per-step means and stds and the per-step Gaussian
log-probabilities; :func:`chain_log_prob` recomputes those log-probabilities for a stored chain under the current
network (with gradients), which is what a policy-gradient update needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from .schedule import CLEAN_TIMESTEP, TIMESTEP_SPACINGS, NoiseSchedule, sampling_timesteps

DETERMINISTIC_METHODS = ("x0_projection", "ddim")
LOG_PROB_REDUCTIONS = ("sum", "mean")
ROW_ORDERS = ("step_major", "chain_major")
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class EpsFn(Protocol):
    """The network as a sampler sees it."""

    def __call__(self, x_s: Tensor, s: Tensor) -> Tensor:
        """Predict the noise. ``x_s`` (B, H, d) normalised; ``s`` (B,) int64 timesteps; returns (B, H, d)."""
        ...


# ------------------------------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class SamplerConfig:
    """Deterministic sampling.

    Attributes:
        method: "x0_projection" (paper) or "ddim" (eta = 0).
        num_steps: N denoising steps (paper: 5).
        spacing: how the N levels are picked from the S training levels (see ``sampling_timesteps``).
        clip_x0: clip each clean estimate to [-clip_x0, clip_x0] in normalised units (paper: 1); None disables.
    """

    method: str = "x0_projection"
    num_steps: int = 5
    spacing: str = "leading"
    clip_x0: float | None = 1.0

    def __post_init__(self) -> None:
        if self.method not in DETERMINISTIC_METHODS:
            raise ValueError(f"sampler method must be one of {DETERMINISTIC_METHODS}, got {self.method!r}")
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        if self.spacing not in TIMESTEP_SPACINGS:
            raise ValueError(f"spacing must be one of {TIMESTEP_SPACINGS}, got {self.spacing!r}")
        if self.clip_x0 is not None and self.clip_x0 <= 0:
            raise ValueError(f"clip_x0 must be positive or None, got {self.clip_x0}")


@dataclass(frozen=True)
class StochasticSamplerConfig:
    """Stochastic chains (DiffGRPO rollouts).

    Attributes:
        method: transition mean: "ddim" (ReCogDrive) or "x0_projection" (the paper's deterministic update plus
            noise; see the module docstring).
        num_steps: K transitions (ReCogDrive and the paper's sampler: 5).
        spacing: level spacing, the same choices as deterministic sampling (default: the same schedule).
        eta: 1 gives DDPM-like posterior variance; 0 gives DDIM (then only the floor adds noise).
        min_std: floor on every transition's std, in normalised units (exploration noise; ReCogDrive 0.04).
        clip_x0: clip of each clean estimate, as for deterministic sampling.
        noise_clip: clip the standard-normal draws to [-noise_clip, noise_clip] (ReCogDrive: 5). None (default)
            keeps the draws exactly Gaussian, so the recorded log-probability is the exact sampling density.
        final_clip: clip of the returned trajectory (the stored chain keeps the unclipped last state).
    """

    num_steps: int = 5
    spacing: str = "leading"
    eta: float = 1.0
    min_std: float = 0.04
    clip_x0: float | None = 1.0
    noise_clip: float | None = None
    final_clip: float | None = 1.0
    method: str = "ddim"

    def __post_init__(self) -> None:
        if self.method not in DETERMINISTIC_METHODS:
            raise ValueError(f"chain method must be one of {DETERMINISTIC_METHODS}, got {self.method!r}")
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        if self.spacing not in TIMESTEP_SPACINGS:
            raise ValueError(f"spacing must be one of {TIMESTEP_SPACINGS}, got {self.spacing!r}")
        if self.eta < 0:
            raise ValueError(f"eta must be >= 0, got {self.eta}")
        if self.min_std <= 0:
            raise ValueError(f"min_std must be > 0 (a zero std has no log-density), got {self.min_std}")
        for name in ("clip_x0", "noise_clip", "final_clip"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ValueError(f"{name} must be positive or None, got {value}")


# ------------------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class SampleResult:
    """Output of a deterministic sampler.

    Attributes:
        trajectory: (B, H, d) the final clean estimate, normalised units.
        timesteps: the N levels visited, noisiest first.
        states: (B, N + 1, H, d) the states x_{t_0} .. x_{t_{N-1}} fed to the network, then the output;
            only with ``return_intermediates=True``.
        x0_predictions: (B, N, H, d) the clipped clean estimate of every step; only with intermediates.
    """

    trajectory: Tensor
    timesteps: tuple[int, ...]
    states: Tensor | None = None
    x0_predictions: Tensor | None = None


@dataclass(frozen=True)
class Chain:
    """A stochastic denoising chain, everything a policy-gradient update needs (all detached).

    Attributes:
        states: (B, K + 1, H, d) x_T (index 0, the initial noise) .. x_0 (index K, before ``final_clip``).
        means: (B, K, H, d) the mean of transition k (from states[:, k] to states[:, k + 1]).
        stds: (K,) the std of transition k (floored); the same for every row and coordinate.
        log_probs: (B, K) log N(states[:, k + 1]; means[:, k], stds[k]^2 I), summed over the H * d coordinates.
        timesteps: the K levels, noisiest first; transition k starts at ``timesteps[k]``.
        trajectory: (B, H, d) states[:, K] clipped to ``final_clip``.
    """

    states: Tensor
    means: Tensor
    stds: Tensor
    log_probs: Tensor
    timesteps: tuple[int, ...]
    trajectory: Tensor


# ----------------------------------------------------------------------------------------- step algebra
def _check_state(x: Tensor, name: str = "x_T") -> None:
    if x.dim() != 3:
        raise ValueError(f"{name} must have shape (B, H, d), got {tuple(x.shape)}")


def _predict(eps_fn: EpsFn, x: Tensor, t: int) -> Tensor:
    s = torch.full((x.shape[0],), t, dtype=torch.int64, device=x.device)
    eps = eps_fn(x, s)
    if eps.shape != x.shape:
        raise ValueError(f"eps_fn returned shape {tuple(eps.shape)} for an input of shape {tuple(x.shape)}")
    return eps


def project_x0(x: Tensor, eps: Tensor, alpha_bar: float, clip: float | None) -> Tensor:
    """The clean estimate of the paper's appendix: ``clip((x - sqrt(1-a) eps) / sqrt(a), -clip, clip)``."""
    x0 = (x - math.sqrt(1.0 - alpha_bar) * eps) / math.sqrt(alpha_bar)
    return x0 if clip is None else x0.clamp(-clip, clip)


def transition_sigma(alpha_bar: float, alpha_bar_next: float, eta: float) -> float:
    """DDIM's ``sigma = eta sqrt((1 - a') / (1 - a) * (1 - a / a'))`` for a step from level a to a' (a < a')."""
    return eta * math.sqrt(max((1.0 - alpha_bar_next) / (1.0 - alpha_bar) * (1.0 - alpha_bar / alpha_bar_next), 0.0))


def transition_mean(
    x: Tensor, eps: Tensor, alpha_bar: float, alpha_bar_next: float, sigma: float, clip: float | None
) -> tuple[Tensor, Tensor]:
    """Mean of the DDIM transition from ``x`` at level ``a`` to level ``a'``; returns ``(mean, x0_hat)``.

    The noise direction uses the eps consistent with the clipped estimate, so clipping never leaves a state that
    contradicts its own clean estimate.
    """
    x0 = project_x0(x, eps, alpha_bar, clip)
    eps_consistent = (x - math.sqrt(alpha_bar) * x0) / math.sqrt(1.0 - alpha_bar)
    direction = math.sqrt(max(1.0 - alpha_bar_next - sigma**2, 0.0))
    return math.sqrt(alpha_bar_next) * x0 + direction * eps_consistent, x0


def chain_mean(
    config: StochasticSamplerConfig, x: Tensor, eps: Tensor, alpha_bar: float, alpha_bar_next: float, sigma: float
) -> Tensor:
    """Mean (B, H, d) of a stochastic chain's transition from ``x`` at level ``a`` to ``a'``, per ``config.method``."""
    if config.method == "x0_projection":
        return math.sqrt(alpha_bar_next) * project_x0(x, eps, alpha_bar, config.clip_x0)
    return transition_mean(x, eps, alpha_bar, alpha_bar_next, sigma, config.clip_x0)[0]


def _levels(schedule: NoiseSchedule, timesteps: tuple[int, ...]) -> list[tuple[int, float, float]]:
    """``(t, alpha_bar[t], alpha_bar[t_next])`` per step; the last step's target is the clean level."""
    nxt = list(timesteps[1:]) + [CLEAN_TIMESTEP]
    return [(t, schedule.alpha_bar(t), schedule.alpha_bar(tn)) for t, tn in zip(timesteps, nxt)]


def step_stds(schedule: NoiseSchedule, config: StochasticSamplerConfig, std_floor: float | None = None) -> Tensor:
    """The (K,) float64 transition stds of the stochastic sampler: ``max(sigma_k, floor)``."""
    floor = config.min_std if std_floor is None else std_floor
    ts = sampling_timesteps(schedule.num_train_steps, config.num_steps, config.spacing)
    sig = [transition_sigma(a, an, config.eta) for _, a, an in _levels(schedule, ts)]
    return torch.tensor([max(s, floor) for s in sig], dtype=torch.float64)


def gaussian_log_density(x: Tensor, mean: Tensor, std: float | Tensor) -> Tensor:
    """Element-wise ``log N(x; mean, std^2)``; ``std`` a scalar or broadcastable tensor."""
    std_t = torch.as_tensor(std, dtype=x.dtype, device=x.device)
    z = (x - mean) / std_t
    return -0.5 * z * z - torch.log(std_t) - _LOG_SQRT_2PI


# ----------------------------------------------------------------------------------- deterministic samplers
def sample(
    eps_fn: EpsFn,
    schedule: NoiseSchedule,
    x_T: Tensor,
    config: SamplerConfig | None = None,
    return_intermediates: bool = False,
) -> SampleResult:
    """Deterministic reduced-step sampling from the initial noise ``x_T`` (B, H, d).

    Runs ``config.num_steps`` network calls. Identical ``x_T`` give identical trajectories, whatever the network
    evaluation path (cached or joint), up to floating-point differences of that path.
    """
    config = config or SamplerConfig()
    _check_state(x_T)
    timesteps = sampling_timesteps(schedule.num_train_steps, config.num_steps, config.spacing)
    x = x_T
    states, x0s = [x], []
    for t, a, a_next in _levels(schedule, timesteps):
        eps = _predict(eps_fn, x, t)
        if config.method == "x0_projection":
            x0 = project_x0(x, eps, a, config.clip_x0)
            x = math.sqrt(a_next) * x0
        else:
            x, x0 = transition_mean(x, eps, a, a_next, 0.0, config.clip_x0)
        x0s.append(x0)
        states.append(x)
    trajectory = x0s[-1]  # the last step's clean estimate (a' = 1, so equal to x)
    if not return_intermediates:
        return SampleResult(trajectory=trajectory, timesteps=timesteps)
    return SampleResult(
        trajectory=trajectory,
        timesteps=timesteps,
        states=torch.stack(states, dim=1),
        x0_predictions=torch.stack(x0s, dim=1),
    )


# -------------------------------------------------------------------------------------- stochastic chains
def _draw_noise(config: StochasticSamplerConfig, like: Tensor, generator: torch.Generator | None) -> Tensor:
    z = torch.randn(like.shape, generator=generator, dtype=like.dtype, device="cpu").to(like.device)
    return z if config.noise_clip is None else z.clamp(-config.noise_clip, config.noise_clip)


@torch.no_grad()
def sample_chain(
    eps_fn: EpsFn,
    schedule: NoiseSchedule,
    x_T: Tensor,
    config: StochasticSamplerConfig | None = None,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
) -> Chain:
    """Draw one stochastic chain per row of ``x_T`` (B, H, d), without gradients.

    Args:
        eps_fn: the network (see :class:`EpsFn`).
        schedule: the training noise schedule.
        x_T: (B, H, d) initial states (standard-normal noise in normalised space).
        config: sampler settings.
        generator: CPU generator for the per-step noise (drawn on CPU, then moved, so seeds are device-independent).
        noise: optional explicit per-step standard-normal draws (K, B, H, d); overrides ``generator``
            (``noise_clip`` still applies).
    """
    config = config or StochasticSamplerConfig()
    _check_state(x_T)
    timesteps = sampling_timesteps(schedule.num_train_steps, config.num_steps, config.spacing)
    if noise is not None and noise.shape != (len(timesteps), *x_T.shape):
        raise ValueError(f"noise must have shape {(len(timesteps), *x_T.shape)}, got {tuple(noise.shape)}")
    stds = step_stds(schedule, config)
    x = x_T
    states, means, log_probs = [x], [], []
    for k, (t, a, a_next) in enumerate(_levels(schedule, timesteps)):
        sigma = transition_sigma(a, a_next, config.eta)
        mean = chain_mean(config, x, _predict(eps_fn, x, t), a, a_next, sigma)
        if noise is None:
            z = _draw_noise(config, x, generator)
        else:
            z = noise[k].to(x)
            z = z if config.noise_clip is None else z.clamp(-config.noise_clip, config.noise_clip)
        std = float(stds[k])
        x = mean + std * z
        states.append(x)
        means.append(mean)
        log_probs.append(gaussian_log_density(x, mean, std).flatten(1).sum(dim=1))
    final = states[-1]
    trajectory = final if config.final_clip is None else final.clamp(-config.final_clip, config.final_clip)
    return Chain(
        states=torch.stack(states, dim=1),
        means=torch.stack(means, dim=1),
        stds=stds,
        log_probs=torch.stack(log_probs, dim=1),
        timesteps=timesteps,
        trajectory=trajectory,
    )


def chain_log_prob(
    eps_fn: EpsFn,
    schedule: NoiseSchedule,
    states: Tensor,
    config: StochasticSamplerConfig | None = None,
    std_floor: float | None = None,
    reduce: str = "sum",
    clamp: tuple[float, float] | None = None,
    batch_steps: bool = False,
    row_order: str = "step_major",
) -> Tensor:
    """Log-probabilities (B, K) of stored chains under the current network, differentiable through ``eps_fn``.

    With the defaults (``std_floor=None`` uses the sampling floor, ``reduce="sum"``, no clamp) this is exactly
    the density the chain was sampled from, i.e. equal to ``Chain.log_probs`` for unchanged parameters.
    ReCogDrive's surrogate is ``std_floor=0.1, reduce="mean", clamp=(-5, 2)``.

    Args:
        states: (B, K + 1, H, d) a stored chain (``Chain.states``); treated as constants.
        std_floor: std floor for the log-density (None: ``config.min_std``).
        reduce: "sum" (exact joint density of the H * d coordinates) or "mean" over them.
        clamp: optional (low, high) clamp of the per-coordinate log-densities before reducing.
        batch_steps: call ``eps_fn`` once on all K * B transitions instead of K calls of B rows. The closure must
            then accept K * B rows, ordered by ``row_order``.
        row_order: for ``batch_steps``: "step_major" (row ``k * B + b`` is step k of chain b) or "chain_major"
            (row ``b * K + k``). Chain-major keeps each chain's rows together, which matches ``DiffAdapterVLA``'s
            scene-major convention (rows of one scene contiguous) when one cache holds several scenes; with a
            one-scene cache either order works.
    """
    config = config or StochasticSamplerConfig()
    if reduce not in LOG_PROB_REDUCTIONS:
        raise ValueError(f"reduce must be one of {LOG_PROB_REDUCTIONS}, got {reduce!r}")
    timesteps = sampling_timesteps(schedule.num_train_steps, config.num_steps, config.spacing)
    n_steps = len(timesteps)
    if states.dim() != 4 or states.shape[1] != n_steps + 1:
        raise ValueError(f"states must have shape (B, {n_steps + 1}, H, d), got {tuple(states.shape)}")
    states = states.detach()
    stds = step_stds(schedule, config, std_floor)
    levels = _levels(schedule, timesteps)
    b = states.shape[0]
    if row_order not in ROW_ORDERS:
        raise ValueError(f"row_order must be one of {ROW_ORDERS}, got {row_order!r}")
    if batch_steps:
        ts = torch.tensor([t for t, _, _ in levels], dtype=torch.int64, device=states.device)
        if row_order == "step_major":
            x_in = states[:, :-1].transpose(0, 1).reshape(n_steps * b, *states.shape[2:])  # (K*B, H, d)
            s = ts.repeat_interleave(b)
        else:
            x_in = states[:, :-1].reshape(b * n_steps, *states.shape[2:])  # (B*K, H, d)
            s = ts.repeat(b)
        eps_all = eps_fn(x_in, s)
        if eps_all.shape != x_in.shape:
            raise ValueError(f"eps_fn returned shape {tuple(eps_all.shape)} for {tuple(x_in.shape)}")
        if row_order == "step_major":
            eps_steps = eps_all.reshape(n_steps, b, *states.shape[2:])
        else:
            eps_steps = eps_all.reshape(b, n_steps, *states.shape[2:]).transpose(0, 1)
    out = []
    for k, (t, a, a_next) in enumerate(levels):
        x = states[:, k]
        eps = eps_steps[k] if batch_steps else _predict(eps_fn, x, t)
        sigma = transition_sigma(a, a_next, config.eta)
        mean = chain_mean(config, x, eps, a, a_next, sigma)
        lp = gaussian_log_density(states[:, k + 1], mean, float(stds[k])).flatten(1)  # (B, H*d)
        if clamp is not None:
            lp = lp.clamp(clamp[0], clamp[1])
        out.append(lp.sum(dim=1) if reduce == "sum" else lp.mean(dim=1))
    return torch.stack(out, dim=1)
