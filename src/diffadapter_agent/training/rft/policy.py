"""The policy as the RFT loop sees it, and the frozen SFT reference that shares its frozen backbone.

The loop needs two things from a denoiser: encode one scene's condition once, and predict epsilon for any number
of chain states of that scene against the encoded condition. :class:`ScenePolicy` is that contract; the
DiffAdapterVLA model satisfies it through :class:`diffadapter_agent.training.rft.model_policy.ModelPolicy`, the tests
through a tiny MLP.

**The reference lives outside the trainable state_dict.** :class:`FrozenReference` holds a detached copy of the
*trainable* tensors at the start of RFT (the SFT weights) as a plain dict, not as a module or buffer, and
evaluates the policy's own methods with those tensors swapped in by ``torch.func.functional_call``. The frozen
backbone is therefore shared (never copied), the RFT checkpoint holds one set of trainable weights, and nothing
of the reference can receive a gradient or an optimizer update.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Protocol

import torch
from torch import Tensor, nn
from torch.func import functional_call


class ScenePolicy(Protocol):
    """A trajectory denoiser whose condition is encoded once per scene.

    ``module`` owns every parameter; those with ``requires_grad`` are what RFT trains.
    """

    module: nn.Module
    trajectory_shape: tuple[int, int]  # (t, c) of one normalised trajectory, e.g. (8, 3)

    def encode(self, features: Any) -> Any:
        """Encode one scene's condition (called once per scene and step, with grad mode as the caller sets)."""
        ...

    def predict_eps(self, cache: Any, x_s: Tensor, s: Tensor) -> Tensor:
        """Epsilon for ``x_s`` (n, t, c) at timesteps ``s`` (n,) int64, all against one scene's ``cache``."""
        ...

    # Optional hooks:
    #   rebind(cache, features) -> cache: recompute only the parts of a cache that depend on trainable weights
    #       (the reference reuses the policy's frozen part; the trainer can keep frozen parts across steps).
    #   prepare_sampling(cache) -> cache: precompute weight-dependent constants for a no-grad rollout.


class _Invoke(nn.Module):
    """Holds a module so that ``functional_call`` can swap its tensors while an arbitrary callable runs."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, fn: Callable[..., Any], *args: Any) -> Any:
        return fn(*args)


def trainable_named_parameters(module: nn.Module) -> dict[str, nn.Parameter]:
    """The parameters RFT updates: those with ``requires_grad``, by name."""
    return {name: p for name, p in module.named_parameters() if p.requires_grad}


class FrozenReference:
    """The frozen SFT policy: ``policy``'s methods evaluated with a fixed copy of its trainable tensors.

    Args:
        policy: the policy being trained; its frozen parameters are shared, not copied.
        tensors: name -> tensor for every trainable parameter (default: a detached clone of the current ones,
            i.e. the SFT weights when the reference is built right after loading the SFT checkpoint).
    """

    def __init__(self, policy: ScenePolicy, tensors: Mapping[str, Tensor] | None = None) -> None:
        trainable = trainable_named_parameters(policy.module)
        if not trainable:
            raise ValueError("the policy has no trainable parameters; nothing to fine-tune against a reference")
        if tensors is None:
            tensors = {name: p.detach().clone() for name, p in trainable.items()}
        missing = sorted(set(trainable) - set(tensors))
        unexpected = sorted(set(tensors) - set(trainable))
        if missing or unexpected:
            raise ValueError(f"reference tensors do not match the trainable parameters: "
                             f"missing {missing[:5]}, unexpected {unexpected[:5]}")
        for name, p in trainable.items():
            if tuple(tensors[name].shape) != tuple(p.shape):
                raise ValueError(f"reference tensor {name} has shape {tuple(tensors[name].shape)}, "
                                 f"parameter has {tuple(p.shape)}")
        names_of: dict[int, list[str]] = {}
        for name, p in policy.module.named_parameters(remove_duplicate=False):
            names_of.setdefault(id(p), []).append(name)
        tied = [names for names in names_of.values() if len(names) > 1 and any(n in trainable for n in names)]
        if tied:  # each call swaps the tensors by name only (no search for ties: it walked the whole VLM per call)
            raise ValueError(f"trainable parameters are tied to others ({tied[0]}); the reference cannot swap them")
        self._policy = policy
        self._invoke = _Invoke(policy.module)
        self._tensors = {f"inner.{name}": t.detach().to(device=trainable[name].device, dtype=trainable[name].dtype)
                         for name, t in tensors.items()}

    @property
    def tensors(self) -> dict[str, Tensor]:
        """The reference tensors by parameter name (read-only use)."""
        return {name[len("inner."):]: t for name, t in self._tensors.items()}

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        with torch.no_grad():
            return functional_call(self._invoke, self._tensors, (fn, *args), strict=False, tie_weights=False)

    def encode(self, features: Any) -> Any:
        """The reference's condition cache of one scene (no grad)."""
        return self._call(self._policy.encode, features)

    def encode_from(self, cache: Any, features: Any) -> Any:
        """The reference's cache, reusing the frozen part of the policy's ``cache`` when the policy can.

        A policy with a ``rebind(cache, features)`` method recomputes only its trainable part (for the model:
        the history encoding), so the frozen VLM is not run a second time; otherwise this is :meth:`encode`.
        """
        rebind = getattr(self._policy, "rebind", None)
        if rebind is None:
            return self.encode(features)
        return self._call(rebind, cache, features)

    def prepare_sampling(self, cache: Any) -> Any:
        """The policy's ``prepare_sampling`` under the reference's weights (identity when it has none)."""
        prepare = getattr(self._policy, "prepare_sampling", None)
        return cache if prepare is None else self._call(prepare, cache)

    def predict_eps(self, cache: Any, x_s: Tensor, s: Tensor) -> Tensor:
        """The reference's epsilon (no grad) against a cache from :meth:`encode`."""
        return self._call(self._policy.predict_eps, cache, x_s, s)


class RecordingEpsFn:
    """An ``EpsFn`` over one scene's cache that also keeps every epsilon it returned (for the regulariser)."""

    def __init__(self, predict: Callable[[Any, Tensor, Tensor], Tensor], cache: Any) -> None:
        self._predict = predict
        self._cache = cache
        self.calls: list[tuple[Tensor, Tensor, Tensor]] = []  # (x_s, s, eps) per call

    def __call__(self, x_s: Tensor, s: Tensor) -> Tensor:
        eps = self._predict(self._cache, x_s, s)
        self.calls.append((x_s, s, eps))
        return eps


def eps_fn(predict: Callable[[Any, Tensor, Tensor], Tensor], cache: Any) -> Callable[[Tensor, Tensor], Tensor]:
    """Bind one scene's cache to a predictor, giving the ``EpsFn`` the samplers take."""

    def call(x_s: Tensor, s: Tensor) -> Tensor:
        return predict(cache, x_s, s)

    return call
