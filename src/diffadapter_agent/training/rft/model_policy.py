"""DiffAdapterVLA as an RFT :class:`~diffadapter_agent.training.rft.policy.ScenePolicy`.

* ``encode`` is ``model.encode_condition`` on one scene's ``ConditionFeatures``: the frozen VLM runs once under
  ``no_grad`` and keeps every late layer's condition keys/values; the trainable history encoder's ``g_t`` keeps its
  graph, so the log-prob pass after scoring back-propagates into it.
* ``predict_eps`` is the model's cached fast path. All rows of ``x_s`` belong to the one scene of the cache
  (the G chains, and in the log-prob pass all G x K transitions plus the teacher chain's), and the model shares
  the cached condition tensors across them through views -- no copies of condition tokens per sample.
* ``rebind`` gives the frozen reference its condition without running the VLM again: the VLM part of a cache
  does not depend on trainable weights, so only ``g_t`` is recomputed (with the reference's history encoder, when
  :class:`~diffadapter_agent.training.rft.policy.FrozenReference` calls it) and the adapter memory is dropped. The
  trainer also uses it to keep the VLM part of each scene's cache across steps (``condition_cache_scenes``).
* ``prepare_sampling`` adds the adapters' projected condition keys/values once per rollout (the weights do not
  change during it), so the 5 x (G + 1) sampling calls do not recompute them.
"""

from __future__ import annotations

from dataclasses import replace
import torch
from torch import Tensor

from diffadapter_agent.model.backbone.prompt import ConditionFeatures
from diffadapter_agent.model.vla import ConditionCache, DiffAdapterVLA


class ModelPolicy:
    """Adapter from :class:`DiffAdapterVLA` to the RFT loop's policy contract."""

    def __init__(self, model: DiffAdapterVLA) -> None:
        self.model = model
        self.module = model
        self.trajectory_shape = (model.config.num_future_poses, model.config.pose_dim)

    @property
    def device(self) -> torch.device:
        return self.model.backbone.text_model.embed_tokens.weight.device

    def encode(self, features: ConditionFeatures) -> ConditionCache:
        if features.batch_size != 1:
            raise ValueError(f"RFT encodes one scene at a time, got features of {features.batch_size} scenes")
        return self.model.encode_condition(features)

    def predict_eps(self, cache: ConditionCache, x_s: Tensor, s: Tensor) -> Tensor:
        eps = self.model.predict_eps(cache, x_s.to(self.device), s.to(self.device))
        return eps.to(dtype=x_s.dtype, device=x_s.device)

    def prepare_sampling(self, cache: ConditionCache) -> ConditionCache:
        """``cache`` plus every adapter's projected condition K/V, for the no-grad rollout (weights fixed)."""
        with torch.no_grad():
            return self.model.prepare_adapter_memory(cache)

    def rebind(self, cache: ConditionCache, features: ConditionFeatures) -> ConditionCache:
        """``cache`` with its trainable part (g_t) recomputed by the current weights; the VLM part is shared."""
        if self.model.history_encoder is None:
            return replace(cache, adapter_memory=None)
        # the same inputs as ``encode_condition`` gives the history encoder (the VLM's slot answers from the cache)
        history = self.model.encode_history(features.to(self.device), cache.slot_answers)
        return replace(cache, history=history, adapter_memory=None)

