"""Group-relative policy gradient over denoising chains (DiffGRPO's objective).

Dimension glossary (used in every shape comment of the ``rft`` package):

    b   scenes in a minibatch
    g   chains (samples) per scene, the GRPO group (G = 8 by default)
    k   denoising transitions per chain (K = 5 on the default sampling schedule)
    t   future poses (8 at 2 Hz)
    c   pose channels (x, y, heading; 3)

One rollout draws G stochastic chains x_0 -> x_1 -> ... -> x_K per scene, x_K is the trajectory that the
reward scores, and every transition x_k -> x_{k+1} is a Gaussian whose mean mu_theta(x_k, tau_k, cond) depends
on the trainable parameters. The policy-gradient estimator is on-policy REINFORCE with a per-scene baseline:

    A_bg   = (r_bg - mean_g r_b) / (std_g r_b + eps)          (std: unbiased, n - 1)
    w_k    = gamma^(K - 1 - k)                                (k = 0 is the noisiest transition)
    L_PG   = - mean_{b,g,k} [ A_bg * w_k * l_bgk ]            (l: reduced transition log-density)

**Zero-variance groups.** A group whose G rewards are all equal (all trajectories collide, or all score 1.0)
carries no ranking information. Its advantages are set to exactly 0 (computing them would divide a rounding
residue by ``eps`` and can yield advantages of order one), so it contributes exactly no policy gradient. By
default (``zero_variance="exclude"``) such groups are also left out of the mean's denominator, so the policy
gradient keeps the same scale whether 10 % or 90 % of a batch is degenerate; ``"keep"`` counts them in the
denominator as ReCogDrive does (A = 0, diluted mean).

**PPO clip (off by default).** With ``old_logp`` and ``clip_eps`` given, the surrogate
``min(rho * A, clip(rho, 1 - eps, 1 + eps) * A) * w_k`` with ``rho = exp(l - l_old)`` replaces ``A * w_k * l``.
On the first update after a rollout rho == 1 and its gradient equals REINFORCE's; it only differs when several
updates reuse one rollout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

ZeroVariancePolicy = Literal["exclude", "keep"]


@dataclass(frozen=True)
class GRPOConfig:
    """Settings of the group-relative policy gradient (defaults: ReCogDrive's DiffGRPO, paper appendix)."""

    group_size: int = 8  # [chains per scene] G
    gamma: float = 0.6  # [-] per-transition discount; the last transition has weight 1, the first gamma^(K-1)
    advantage_eps: float = 1e-8  # [reward units] added to the group std before dividing
    zero_variance_tol: float = 1e-9  # [reward units] a group with max - min <= tol counts as zero-variance
    zero_variance: ZeroVariancePolicy = "exclude"  # "exclude": out of the PG mean; "keep": A = 0, counted
    clip_eps: float | None = None  # [-] PPO ratio clip; None = plain REINFORCE (the paper's setting)

    def __post_init__(self) -> None:
        if self.group_size < 2:
            raise ValueError(f"group_size ({self.group_size}) must be >= 2 for group-relative advantages")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma ({self.gamma}) must be in (0, 1]")
        if self.advantage_eps < 0.0:
            raise ValueError(f"advantage_eps ({self.advantage_eps}) must be >= 0")
        if self.zero_variance_tol < 0.0:
            raise ValueError(f"zero_variance_tol ({self.zero_variance_tol}) must be >= 0")
        if self.zero_variance not in ("exclude", "keep"):
            raise ValueError(f"zero_variance ({self.zero_variance!r}) must be 'exclude' or 'keep'")
        if self.clip_eps is not None and not 0.0 < self.clip_eps < 1.0:
            raise ValueError(f"clip_eps ({self.clip_eps}) must be in (0, 1) or None")


@dataclass(frozen=True)
class GroupAdvantages:
    """Per-chain advantages of one rollout (detached from any graph)."""

    advantages: Tensor  # (b, g); exactly 0 in zero-variance groups
    informative: Tensor  # (b,) bool; False for zero-variance groups

    @property
    def zero_variance_fraction(self) -> float:
        """Share of the b groups whose rewards were all equal (logged every step)."""
        return float(1.0 - self.informative.float().mean().item())

    def group(self, index: int) -> "GroupAdvantages":
        """The advantages of one group as a minibatch of one: shapes (1, g) and (1,)."""
        return GroupAdvantages(advantages=self.advantages[index:index + 1],
                               informative=self.informative[index:index + 1])


def pg_denominator_groups(advantages: GroupAdvantages, config: GRPOConfig = GRPOConfig()) -> int:
    """How many groups the policy-gradient mean of a minibatch runs over (see the module docstring)."""
    if config.zero_variance == "exclude":
        return int(advantages.informative.sum().item())
    return int(advantages.informative.numel())


def group_advantages(rewards: Tensor, config: GRPOConfig = GRPOConfig()) -> GroupAdvantages:
    """Group-normalised advantages ``(r - mean_g) / (std_g + eps)`` of rewards (b, g)."""
    if rewards.ndim != 2:
        raise ValueError(f"rewards must have shape (scenes, group), got {tuple(rewards.shape)}")
    if rewards.shape[1] < 2:
        raise ValueError(f"rewards need >= 2 chains per group for a baseline, got {rewards.shape[1]}")
    if not torch.isfinite(rewards).all():
        raise ValueError("rewards contain NaN or Inf")
    rewards = rewards.detach()
    spread = rewards.amax(dim=1) - rewards.amin(dim=1)  # (b,)
    informative = spread > config.zero_variance_tol  # (b,)
    centred = rewards - rewards.mean(dim=1, keepdim=True)  # (b, g)
    std = rewards.std(dim=1, unbiased=True, keepdim=True)  # (b, 1)
    advantages = centred / (std + config.advantage_eps)
    advantages = torch.where(informative[:, None], advantages, torch.zeros_like(advantages))
    return GroupAdvantages(advantages=advantages, informative=informative)


def step_weights(num_steps: int, gamma: float, *, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> Tensor:
    """Per-transition weights ``w_k = gamma^(K - 1 - k)`` for k = 0..K-1 (K = num_steps); shape (k,)."""
    if num_steps < 1:
        raise ValueError(f"num_steps ({num_steps}) must be >= 1")
    exponents = torch.arange(num_steps - 1, -1, -1, dtype=torch.float64)
    return (gamma ** exponents).to(dtype=dtype, device=device)


def policy_gradient_loss(
    logp: Tensor,
    advantages: GroupAdvantages,
    weights: Tensor,
    config: GRPOConfig = GRPOConfig(),
    old_logp: Tensor | None = None,
    num_groups: int | None = None,
) -> Tensor:
    """REINFORCE (or, with ``config.clip_eps`` and ``old_logp``, PPO-clip) loss of a rollout; a scalar.

    ``logp`` (b, g, k) are the reduced transition log-densities of the stored chains under the current policy
    (with grad); ``weights`` (k,) the step weights; ``old_logp`` (b, g, k) the same quantities at rollout time.
    ``num_groups`` overrides the number of groups the mean runs over (default: the informative groups of this
    call under ``zero_variance="exclude"``, all of them under ``"keep"``); a loop that back-propagates one scene
    at a time passes the minibatch's count so that the accumulated gradient equals the minibatch mean.
    Returns ``0 * logp.sum()`` when no group is informative, so that ``backward()`` still works and gives
    exactly zero gradients.
    """
    if logp.ndim != 3:
        raise ValueError(f"logp must have shape (scenes, group, steps), got {tuple(logp.shape)}")
    adv = advantages.advantages.to(dtype=logp.dtype, device=logp.device)
    if adv.shape != logp.shape[:2]:
        raise ValueError(f"advantages {tuple(adv.shape)} do not match logp {tuple(logp.shape)} in (scenes, group)")
    if weights.shape != (logp.shape[2],):
        raise ValueError(f"weights must have shape ({logp.shape[2]},), got {tuple(weights.shape)}")
    weights = weights.to(dtype=logp.dtype, device=logp.device)
    adv_bgk = adv[:, :, None]  # (b, g, 1)

    if config.clip_eps is not None and old_logp is not None:
        if old_logp.shape != logp.shape:
            raise ValueError(f"old_logp {tuple(old_logp.shape)} must match logp {tuple(logp.shape)}")
        ratio = torch.exp(logp - old_logp.detach())  # (b, g, k)
        clipped = ratio.clamp(1.0 - config.clip_eps, 1.0 + config.clip_eps)
        objective = torch.minimum(ratio * adv_bgk, clipped * adv_bgk)  # (b, g, k)
    else:
        objective = adv_bgk * logp  # (b, g, k)
    objective = objective * weights  # (b, g, k)

    informative = advantages.informative.to(device=logp.device)  # (b,)
    # Zero-variance groups have A == 0 exactly; mask them anyway so that a NaN log-prob there cannot leak in.
    objective = torch.where(informative[:, None, None], objective, torch.zeros_like(objective))
    if num_groups is not None:
        if num_groups < 0:
            raise ValueError(f"num_groups ({num_groups}) must be >= 0")
        n_groups = num_groups
    elif config.zero_variance == "exclude":
        n_groups = int(informative.sum().item())
    else:
        n_groups = logp.shape[0]
    if n_groups == 0 or not bool(informative.any()):
        return logp.sum() * 0.0
    return -objective.sum() / (n_groups * logp.shape[1] * logp.shape[2])
