"""The two anchors of DiffGRPO besides the policy gradient, and how transitions are scored.

Shapes follow the glossary of :mod:`diffadapter_agent.training.rft.grpo` (b scenes, g chains, k transitions,
t poses, c channels).

**Transition log-density.** A denoising transition is an isotropic Gaussian N(x_{k+1}; mu_theta(x_k), s_k^2)
over the t * c = 24 coordinates; ``diffusion.chain_log_prob`` evaluates it for stored chains. By default
(:class:`LogProbConfig`) the std is floored at 0.1, each coordinate's log-density is clamped to [-5, 2] and the 24
values are averaged (ReCogDrive's surrogate, kept for parity: the mean instead of the sum divides the effective
learning rate by 24, and the floor caps the per-step gradient scale 1/s^2 at 100). ``std_floor=None,
reduction="sum"`` and no clamp give the exact sampling density.

**Teacher-chain behaviour cloning (weight 0.1).** Once per step and scene, the frozen SFT reference policy
samples one chain with the same stochastic sampler; the loss is minus the current policy's log-likelihood of
that chain, averaged over transitions without step weights. In expectation this is the forward
KL(pi_ref || pi_theta) up to a constant: it pulls the policy back over the reference's support.

**SFT-reference regulariser (weight 0.05).** The paper names it but leaves its form open. We use the mean
squared difference between the current and the frozen reference epsilon predictions on the states of the
policy's own chains:

    L_ref = mean_{b,g,k,t,c} ( eps_theta(x_k, tau_k) - eps_ref(x_k, tau_k) )^2

Why this form: a transition's mean is affine in the predicted epsilon,
mu = sqrt(a_t'/a_t) x + (sqrt(1 - a_t' - sig^2) - sqrt(a_t')sqrt(1 - a_t)/sqrt(a_t)) eps (before the x0 clamp),
and two Gaussians with the same std s differ by KL = |mu_theta - mu_ref|^2 / (2 s^2). So L_ref is, step by step,
a reweighted *exact* reverse KL(pi_theta || pi_ref) of the transition kernels on the policy's own states --
deterministic given the states, hence free of the Monte-Carlo noise of a k3 estimate from G = 8 chains -- and it
is measured in the very units of the SFT objective (epsilon MSE), so 0.05 has a scale one can reason about. It
needs one no-grad reference forward on states the log-prob pass evaluates anyway. The k3 estimator
(exp(l_ref - l) - (l_ref - l) - 1) on the same transitions is available as ``ref_form="k3"``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from diffadapter_agent.model.diffusion.samplers import gaussian_log_density

RegularizerForm = Literal["eps_mse", "k3"]
Reduction = Literal["mean", "sum"]


@dataclass(frozen=True)
class AnchorConfig:
    """Weights and forms of the anchors (defaults: the paper's appendix, Training Protocol)."""

    bc_weight: float = 0.1  # [-] teacher-chain behaviour-cloning anchor lambda_BC
    ref_weight: float = 0.05  # [-] SFT-reference regulariser
    ref_form: RegularizerForm = "eps_mse"  # "eps_mse" (default, see module docstring) or "k3"
    bc_chains_per_scene: int = 1  # [chains] reference chains per scene for the BC anchor

    def __post_init__(self) -> None:
        if self.bc_weight < 0.0:
            raise ValueError(f"bc_weight ({self.bc_weight}) must be >= 0")
        if self.ref_weight < 0.0:
            raise ValueError(f"ref_weight ({self.ref_weight}) must be >= 0")
        if self.ref_form not in ("eps_mse", "k3"):
            raise ValueError(f"ref_form ({self.ref_form!r}) must be 'eps_mse' or 'k3'")
        if self.bc_chains_per_scene < 1:
            raise ValueError(f"bc_chains_per_scene ({self.bc_chains_per_scene}) must be >= 1")


@dataclass(frozen=True)
class LogProbConfig:
    """How a stored chain's transitions are scored under the current policy (see ``diffusion.chain_log_prob``).

    Defaults: ReCogDrive's surrogate -- a std floor of 0.1 (sampling uses 0.04), per-coordinate clamp to
    [-5, 2], mean over the t * c coordinates. ``std_floor=None, reduction="sum", clamp=None`` is the exact
    sampling density.
    """

    std_floor: float | None = 0.1  # [normalised units] floor of the transition std in the log-density
    reduction: Reduction = "mean"  # "mean" over the t*c coordinates (ReCogDrive) or "sum" (exact density)
    clamp_min: float | None = -5.0  # [nats per coordinate] lower clamp; None together with clamp_max = off
    clamp_max: float | None = 2.0  # [nats per coordinate] upper clamp

    def __post_init__(self) -> None:
        if self.std_floor is not None and self.std_floor <= 0.0:
            raise ValueError(f"std_floor ({self.std_floor}) must be > 0 or None")
        if self.reduction not in ("mean", "sum"):
            raise ValueError(f"reduction ({self.reduction!r}) must be 'mean' or 'sum'")
        if (self.clamp_min is None) != (self.clamp_max is None):
            raise ValueError("clamp_min and clamp_max must both be set or both be None")
        if self.clamp_min is not None and self.clamp_min >= self.clamp_max:
            raise ValueError(f"clamp_min ({self.clamp_min}) must be < clamp_max ({self.clamp_max})")

    @property
    def clamp(self) -> tuple[float, float] | None:
        return None if self.clamp_min is None else (self.clamp_min, self.clamp_max)


def clamp_hit_fraction(states: Tensor, means: Tensor, stds: Tensor, config: LogProbConfig) -> float:
    """Share of coordinates whose log-density falls outside the clamp, hence carry no gradient (for logging).

    ``states`` (n, k + 1, t, c) and ``means`` (n, k, t, c) of a rollout (its means are the current policy's
    as long as no update happened since); ``stds`` (k,) the sampling stds, floored here as in the loss.
    """
    if config.clamp is None:
        return 0.0
    floor = 0.0 if config.std_floor is None else config.std_floor
    std = stds.clamp(min=floor).to(means)[None, :, None, None]  # (1, k, 1, 1)
    lp = gaussian_log_density(states[:, 1:], means, std)  # (n, k, t, c)
    hit = (lp < config.clamp_min) | (lp > config.clamp_max)
    return float(hit.float().mean().item())


def teacher_chain_bc_loss(logp_teacher: Tensor) -> Tensor:
    """Minus the mean log-likelihood, under the current policy, of reference chains (b, n, k) -> scalar."""
    if logp_teacher.numel() == 0:
        raise ValueError("teacher-chain log-probabilities are empty")
    return -logp_teacher.mean()


def eps_mse_regularizer(eps_theta: Tensor, eps_ref: Tensor) -> Tensor:
    """Mean squared difference of current and frozen-reference epsilon predictions (same shape) -> scalar."""
    if eps_theta.shape != eps_ref.shape:
        raise ValueError(f"eps_theta {tuple(eps_theta.shape)} and eps_ref {tuple(eps_ref.shape)} differ in shape")
    return (eps_theta - eps_ref.detach()).pow(2).mean()


def k3_kl_regularizer(logp_theta: Tensor, logp_ref: Tensor) -> Tensor:
    """Schulman's k3 estimate of KL(pi_theta || pi_ref) from log-probs of the policy's own transitions."""
    if logp_theta.shape != logp_ref.shape:
        raise ValueError(f"logp_theta {tuple(logp_theta.shape)} and logp_ref {tuple(logp_ref.shape)} differ")
    log_ratio = logp_ref.detach() - logp_theta
    return (torch.exp(log_ratio) - log_ratio - 1.0).mean()
