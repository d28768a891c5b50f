"""DiffAdapterVLA: trajectory denoising inside the frozen late layers of a Qwen3-VL (paper, Methodology).

API (what the sampler, training and the agent call)::

    backbone = load_backbone(path, dtype="bfloat16")            # or QwenVLBackbone(build_tiny_backbone()[0], proc)
    model = DiffAdapterVLA(backbone, DiffAdapterConfig())
    feats = build_features([sample_from_agent_input(a) for a in inputs], backbone.processor, backbone)
    cache = model.encode_condition(feats)                        # once per scene batch (VLM under no_grad)
    cache = model.prepare_adapter_memory(cache)                  # optional, inference: W_c-projected condition
    eps = model.predict_eps(cache, x_s, s)                       # x_s (B·N, H, d) normalised, s int | (B·N,)
    eps, diag = model.predict_eps(cache, x_s, s, return_diagnostics=True)
    eps_ref = model.predict_eps_joint(cache, x_s, s)             # reference: the joint sequence, full 4D mask

Samples are scene-major: rows b·N .. b·N + N - 1 of `x_s` belong to scene b, N = x_s.shape[0] // B; the cached
condition tensors are shared by the N samples through views (never copied). `predict_eps` is differentiable in
the trainable modules (training calls `encode_condition` + `predict_eps` with grad enabled; the backbone is
frozen and the condition runs under no_grad, the history encoder's g_t keeps its graph). Only
`trainable_parameters()` belong in an optimizer; `trainable_state_dict()` is what a checkpoint stores.

Glossary: B scenes, N samples per scene, H = 8 future poses (trajectory tokens), d = 3 pose dims, Lc
condition tokens (padded), D VLM hidden size, K late layers, split = L - K.

Paths. "inside" (the paper): after each frozen late layer j the DiffAdapter A_j updates the trajectory slice
(eq. adapter-writeback). The fast path runs the 8 trajectory tokens through each late layer against that
layer's cached condition K/V (`backbone.late_layers.cached_layer_forward`); the joint path runs the whole
[C^{split}, Z] sequence through the stock layers under the 4D asymmetric mask. Both are exact copies of
each other because condition rows never attend to trajectory columns; the tests pin fast == joint in float64.
With ``attention="bidirectional"`` the condition does read the trajectory, the cache is no longer exact, and
`predict_eps` runs the joint path. The "outside_late" / "final_only" interfaces never put trajectory tokens
into the VLM: the K adapters form a stack outside it, reading late layer j's (or the final layer's) cached
condition states, so their joint and fast paths are the same computation.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Dict, Iterator, List, Optional, Sequence, Tuple, Union

import torch
from torch import nn

from diffadapter_agent.model.attention import additive_mask, joint_mask
from diffadapter_agent.model.backbone.late_layers import cached_layer_forward, trajectory_rope
from diffadapter_agent.model.backbone.prompt import ConditionFeatures
from diffadapter_agent.model.backbone.slots import STATED_DIM, has_scene_slots, stated_values
from diffadapter_agent.model.backbone.wrapper import QwenVLBackbone, attention_implementation
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.diagnostics import AdapterDiagnostics, summarize
from diffadapter_agent.model.modules.adapter import AdapterStats, DiffAdapter, Memory
from diffadapter_agent.model.modules.embedding import TrajectoryEmbedding, timestep_embedding
from diffadapter_agent.model.modules.history import HistoryEncoder
from diffadapter_agent.model.modules.readout import TrajectoryReadout

Timesteps = Union[int, torch.Tensor]


@dataclass(frozen=True)
class ConditionCache:
    """Everything the denoising steps need from one scene batch; built once by `encode_condition`.

    keys/values: K x (B, kv_heads, Lc, head_dim) post-RoPE condition K/V of the late layers; hidden: K x
    (B, Lc, D) the late layers' condition outputs C~ (pre final norm); split_hidden: (B, Lc, D) C^{L-K};
    valid: (B, Lc) bool; position_ids: (3, B, Lc); next_position: (B,) first free M-RoPE position p0;
    history: (B, D) g_t or None; adapter_memory: K cross-attention (keys, values) or None; slot_answers:
    (B, S, V) the frozen VLM's answer distribution at its scene slots (`slot_readout`) or None.
    """

    keys: Tuple[torch.Tensor, ...]
    values: Tuple[torch.Tensor, ...]
    hidden: Tuple[torch.Tensor, ...]
    split_hidden: torch.Tensor
    valid: torch.Tensor
    position_ids: torch.Tensor
    next_position: torch.Tensor
    history: Optional[torch.Tensor] = None
    adapter_memory: Optional[Tuple[Memory, ...]] = None
    slot_answers: Optional[torch.Tensor] = None

    @property
    def batch_size(self) -> int:
        return int(self.valid.shape[0])

    @property
    def condition_length(self) -> int:
        return int(self.valid.shape[1])

    def unbatch(self) -> List["ConditionCache"]:
        """One single-scene cache per scene, trimmed to its valid tokens, on the CPU, without g_t / adapter memory.

        The frozen part of the condition: a trainer may keep it per scene and `stack` it back every epoch.
        """
        out = []
        for b in range(self.batch_size):
            cols = torch.nonzero(self.valid[b]).reshape(-1)
            cut = slice(int(cols[0]), int(cols[-1]) + 1)  # left padding: one contiguous valid run
            out.append(ConditionCache(
                keys=tuple(k[b:b + 1, :, cut].cpu() for k in self.keys),
                values=tuple(v[b:b + 1, :, cut].cpu() for v in self.values),
                hidden=tuple(h[b:b + 1, cut].cpu() for h in self.hidden),
                split_hidden=self.split_hidden[b:b + 1, cut].cpu(), valid=self.valid[b:b + 1, cut].cpu(),
                position_ids=self.position_ids[:, b:b + 1, cut].cpu(),
                next_position=self.next_position[b:b + 1].cpu(),
                slot_answers=None if self.slot_answers is None else self.slot_answers[b:b + 1].cpu()))
        return out

    @classmethod
    def stack(cls, parts: Sequence["ConditionCache"], device: Optional[torch.device] = None,
              history: Optional[torch.Tensor] = None) -> "ConditionCache":
        """One batch from caches (e.g. `unbatch` parts), each left-padded to the longest condition, on `device`.

        `history`: the batch's g_t (B, D) (a part's own g_t is not kept: it depends on trainable weights).
        """
        if not parts:
            raise ValueError("ConditionCache.stack needs at least one cache")
        length = max(p.condition_length for p in parts)

        def join(tensors: Sequence[torch.Tensor], dim: int, batch_dim: int = 0) -> torch.Tensor:
            padded = []
            for t in tensors:  # pad `dim` on the left with zeros (False for the validity mask)
                missing = length - t.shape[dim]
                if missing:
                    shape = list(t.shape)
                    shape[dim] = missing
                    t = torch.cat([torch.zeros(shape, dtype=t.dtype, device=t.device), t], dim=dim)
                padded.append(t)
            return torch.cat(padded, dim=batch_dim).to(device)

        layers = range(len(parts[0].keys))
        with_slots = [p.slot_answers is not None for p in parts]
        if any(with_slots) and not all(with_slots):
            raise ValueError("ConditionCache.stack: some parts carry slot answers and some do not")
        slot_answers = torch.cat([p.slot_answers for p in parts]).to(device) if all(with_slots) else None
        return cls(keys=tuple(join([p.keys[j] for p in parts], 2) for j in layers),
                   values=tuple(join([p.values[j] for p in parts], 2) for j in layers),
                   hidden=tuple(join([p.hidden[j] for p in parts], 1) for j in layers),
                   split_hidden=join([p.split_hidden for p in parts], 1), valid=join([p.valid for p in parts], 1),
                   position_ids=join([p.position_ids for p in parts], 2, batch_dim=1),
                   next_position=torch.cat([p.next_position for p in parts]).to(device), history=history,
                   slot_answers=slot_answers)


@dataclass(frozen=True)
class JointOutputs:
    """`DiffAdapterVLA.joint_forward` results: eps (B·N, H, d); condition_hidden K x (B·N, Lc, D)."""

    eps: torch.Tensor
    condition_hidden: Tuple[torch.Tensor, ...]
    diagnostics: Optional[AdapterDiagnostics] = None


def next_free_position(position_ids: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """p0 = max M-RoPE position over the valid tokens + 1, per sample. (3, B, L), (B, L) -> (B,)."""
    masked = position_ids.masked_fill(~valid[None], -1)
    return masked.amax(dim=(0, 2)) + 1


class DiffAdapterVLA(nn.Module):
    """The frozen backbone plus the trainable trajectory embedding, history encoder, DiffAdapters and readout.

    The backbone is cast to `config.dtype` and the trainable modules to `config.trainable_torch_dtype` (float32
    master weights under a bf16 backbone); load the backbone in the configured dtype to avoid a full-size cast.
    Casts at the seams (docs/model.md, "Precision"): trajectory tokens enter every frozen layer and the frozen
    final norm in the backbone dtype, each trainable module casts what it reads to its own dtype; both paths make
    the same casts, and autograd carries the gradient through them into the trainable weights.
    """

    def __init__(self, backbone: QwenVLBackbone, config: DiffAdapterConfig = DiffAdapterConfig()):
        super().__init__()
        self.config = config
        self.backbone = backbone
        self.split = backbone.check_num_late(config.num_late_layers)
        hidden = backbone.hidden_size
        self.embedding = TrajectoryEmbedding(config.pose_dim, config.num_future_poses, hidden,
                                             config.timestep_embed_dim, config.init_std)
        if config.slot_readout and not has_scene_slots(getattr(backbone.processor, "tokenizer", None)):
            raise ValueError("slot_readout=True needs a backbone with scene slots (a mini-VLM pretrained with "
                             "--questions slots); this backbone's tokenizer has none")
        self.history_encoder = (HistoryEncoder(hidden, config.history_mlp_ratio, config.init_std,
                                               use_status=config.ego_status_input,
                                               slot_dim=STATED_DIM if config.slot_readout else 0)
                                if config.use_history_encoder else None)
        self.adapters = (nn.ModuleList(DiffAdapter(hidden, config.adapter_dim, config.adapter_heads,
                                                   config.timestep_embed_dim, config.adapter_ffn_ratio,
                                                   config.use_history_encoder, config.init_std)
                                       for _ in range(config.num_late_layers))
                         if config.use_adapters else None)
        self.readout = TrajectoryReadout(hidden, config.pose_dim, config.init_std)
        backbone.to(config.torch_dtype)
        for module in self._trainable_modules():
            module.to(config.trainable_torch_dtype)

    # ----------------------------------------------------------------------------------- trainable bookkeeping

    def _trainable_modules(self) -> Iterator[nn.Module]:
        for name in ("embedding", "history_encoder", "adapters", "readout"):
            module = getattr(self, name)
            if module is not None:
                yield module

    def trainable_parameters(self) -> List[nn.Parameter]:
        return [p for m in self._trainable_modules() for p in m.parameters()]

    def num_trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.trainable_parameters())

    def trainable_state_dict(self) -> Dict[str, torch.Tensor]:
        """The trainable tensors by name (the backbone is never included)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("backbone.")}

    def load_trainable_state_dict(self, state: Dict[str, torch.Tensor]) -> None:
        """Strict load of `trainable_state_dict()` output; a missing/unexpected key raises ValueError naming it."""
        own = self.trainable_state_dict()
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        if missing or unexpected:
            raise ValueError(f"trainable state mismatch: missing {missing[:8]}, unexpected {unexpected[:8]}")
        for key, value in state.items():
            if tuple(value.shape) != tuple(own[key].shape):
                raise ValueError(f"trainable state {key!r}: shape {tuple(value.shape)} != {tuple(own[key].shape)}")
        self.load_state_dict(state, strict=False)

    def train(self, mode: bool = True) -> "DiffAdapterVLA":
        super().train(mode)
        self.backbone.train(False)
        return self

    @property
    def late_layers(self) -> List[nn.Module]:
        return list(self.backbone.layers[self.split:])

    # ------------------------------------------------------------------------------------------- condition

    def encode_condition(self, features: ConditionFeatures) -> ConditionCache:
        """The condition stream once per scene batch: stock VLM forward (no_grad) + history encoder (with grad)."""
        device = self.backbone.text_model.embed_tokens.weight.device
        features = features.to(device)
        valid = features.attention_mask.bool()
        stream = self.backbone.condition_stream(
            input_ids=features.input_ids, attention_mask=features.attention_mask,
            position_ids=features.position_ids, mm_token_type_ids=features.mm_token_type_ids,
            pixel_values=features.pixel_values, image_grid_thw=features.image_grid_thw,
            num_late=self.config.num_late_layers)
        slot_answers = (self.backbone.slot_answers(stream.hidden[-1], features.input_ids)
                        if self.config.slot_readout else None)
        return ConditionCache(keys=stream.keys, values=stream.values, hidden=stream.hidden,
                              split_hidden=stream.split_hidden, valid=valid, position_ids=features.position_ids,
                              next_position=next_free_position(features.position_ids, valid),
                              history=self.encode_history(features, slot_answers), slot_answers=slot_answers)

    def stack_condition(self, parts: Sequence[ConditionCache], features: ConditionFeatures) -> ConditionCache:
        """`encode_condition` from frozen parts (`ConditionCache.unbatch` of an earlier call) plus a fresh g_t.

        Only the history fields of `features` are read (its `pixel_values` may be None); same result as
        `encode_condition(features)` without the VLM forward.
        """
        device = self.backbone.text_model.embed_tokens.weight.device
        stacked = ConditionCache.stack(parts, device)
        return replace(stacked, history=self.encode_history(features.to(device), stacked.slot_answers))

    def encode_history(self, features: ConditionFeatures, slot_answers: Optional[torch.Tensor] = None
                       ) -> Optional[torch.Tensor]:
        """g_t (B, D) of the history encoder (with grad), or None without one.

        Reads the history fields of `features` (and its ego status with `ego_status_input`) and, with
        `slot_readout`, the cache's `slot_answers` (B, S, V), as the numbers they state (`slots.stated_values`).
        """
        if self.history_encoder is None:
            return None
        slots = None if slot_answers is None else stated_values(slot_answers)
        return self.history_encoder(features.history_poses, features.history_valid, features.history_rho,
                                    features.ego_status, slots)

    def _condition_source(self, cache: ConditionCache, j: int) -> torch.Tensor:
        """The condition states adapter j reads on the cached path: late layer j, or the final layer."""
        return cache.hidden[-1] if self.config.interface == "final_only" else cache.hidden[j]

    def prepare_adapter_memory(self, cache: ConditionCache) -> ConditionCache:
        """Precompute every adapter's W_c-projected condition K/V (scene-level constants) into the cache.

        Valid until the adapter weights change: use it for sampling, not across optimizer steps.
        """
        if self.adapters is None or not self.config.exact_cache:
            return cache
        memory = tuple(a.condition_memory(self._condition_source(cache, j)) for j, a in enumerate(self.adapters))
        return replace(cache, adapter_memory=memory)

    # ------------------------------------------------------------------------------------------ trajectory

    def _inputs(self, cache: ConditionCache, x: torch.Tensor, s: Timesteps) -> Tuple[int, torch.Tensor, torch.Tensor]:
        cfg = self.config
        if x.dim() != 3 or x.shape[1:] != (cfg.num_future_poses, cfg.pose_dim):
            raise ValueError(f"x_s must have shape (B·N, {cfg.num_future_poses}, {cfg.pose_dim}), "
                             f"got {tuple(x.shape)}")
        b = cache.batch_size
        if x.shape[0] % b:
            raise ValueError(f"x_s has {x.shape[0]} rows, not a multiple of the cache's {b} scenes")
        n = x.shape[0] // b
        steps = torch.as_tensor(s, device=x.device)
        if steps.dim() == 0:
            steps = steps.expand(x.shape[0])
        if steps.shape != (x.shape[0],):
            raise ValueError(f"timesteps must be a scalar or shape ({x.shape[0]},), got {tuple(steps.shape)}")
        time_features = timestep_embedding(steps, cfg.timestep_embed_dim).to(cfg.trainable_torch_dtype)
        return n, x.to(cfg.trainable_torch_dtype), time_features

    def predict_eps(self, cache: ConditionCache, x: torch.Tensor, s: Timesteps, *,
                    return_diagnostics: bool = False):
        """eps_hat (B·N, H, d) for normalised x_s (B·N, H, d) at diffusion step(s) s — the fast path.

        Uses the per-layer condition cache; falls back to `predict_eps_joint` for ``attention="bidirectional"``,
        where the cache is not exact. With `return_diagnostics`, returns (eps, AdapterDiagnostics).
        """
        if not self.config.exact_cache:
            return self.predict_eps_joint(cache, x, s, return_diagnostics=return_diagnostics)
        n, x, time_features = self._inputs(cache, x, s)
        b = cache.batch_size
        z = self.embedding(x, time_features).view(b, n, *x.shape[1:2], -1)  # (B, N, H, D)
        time_features = time_features.view(b, n, -1)
        dtype = self.backbone.dtype
        bias = additive_mask(cache.valid[:, None, None, :], dtype)  # (B, 1, 1, Lc)
        memories = cache.adapter_memory
        stats: List[AdapterStats] = []
        layers = self.late_layers
        if self.config.interface == "inside":
            z = z.to(dtype)
            rope = trajectory_rope(self.backbone.rotary_emb, z, cache.next_position, z.shape[2])
        for j in range(self.config.num_late_layers):
            if self.config.interface == "inside":
                z = cached_layer_forward(layers[j], z.to(dtype), rope, cache.keys[j], cache.values[j], bias)
            if self.adapters is not None:
                adapter = self.adapters[j]
                memory = memories[j] if memories is not None else adapter.condition_memory(
                    self._condition_source(cache, j))
                z = self._apply_adapter(adapter, z, memory, bias, time_features, cache.history, stats,
                                        return_diagnostics)
        eps = self.readout(z.to(dtype), self.backbone.final_norm).reshape(b * n, *x.shape[1:])
        return (eps, summarize(stats)) if return_diagnostics else eps

    @staticmethod
    def _apply_adapter(adapter: DiffAdapter, z: torch.Tensor, memory: Memory, bias: torch.Tensor,
                       time_features: torch.Tensor, history: Optional[torch.Tensor], stats: List[AdapterStats],
                       with_stats: bool) -> torch.Tensor:
        if not with_stats:
            return adapter(z, memory, bias, time_features, history)
        z, record = adapter(z, memory, bias, time_features, history, with_stats=True)
        stats.append(record)
        return z

    def predict_eps_joint(self, cache: ConditionCache, x: torch.Tensor, s: Timesteps, *,
                          return_diagnostics: bool = False):
        """eps_hat via the reference joint path (condition + trajectory through the late layers, 4D mask)."""
        out = self.joint_forward(cache, x, s, return_diagnostics=return_diagnostics)
        return (out.eps, out.diagnostics) if return_diagnostics else out.eps

    def joint_forward(self, cache: ConditionCache, x: torch.Tensor, s: Timesteps, *,
                      return_diagnostics: bool = False) -> JointOutputs:
        """The paper's formulation: [C^l, Z^l] through each frozen late layer under eq. (asymmetric-joint-mask).

        The condition is replicated per sample (B·N rows): this is the reference, not the fast path. For the
        "outside_late" / "final_only" interfaces there is no joint sequence and this is `predict_eps`.
        """
        if self.config.interface != "inside":
            eps = self.predict_eps(cache, x, s, return_diagnostics=return_diagnostics)
            eps, diag = eps if return_diagnostics else (eps, None)
            return JointOutputs(eps=eps, condition_hidden=tuple(cache.hidden), diagnostics=diag)
        n, x, time_features = self._inputs(cache, x, s)
        b, lc, m = cache.batch_size, cache.condition_length, x.shape[1]
        dtype = self.backbone.dtype
        rows = torch.arange(b, device=x.device).repeat_interleave(n)  # scene of each sample
        valid = cache.valid[rows]  # (B·N, Lc)
        traj_pos = (cache.next_position[rows, None] + torch.arange(m, device=x.device))[None].expand(3, -1, -1)
        positions = torch.cat([cache.position_ids[:, rows], traj_pos], dim=-1)  # (3, B·N, Lc + H)
        mask = additive_mask(joint_mask(valid, m, self.config.attention), dtype)  # (B·N, 1, L, L)
        bias = additive_mask(valid[:, None, None, :], dtype)
        history = cache.history[rows] if cache.history is not None else None
        time_features = time_features[:, None]  # (B·N, 1, t)
        cond = cache.split_hidden[rows]  # (B·N, Lc, D)
        z = self.embedding(x, time_features[:, 0]).to(dtype)  # (B·N, H, D)
        cos_sin = self.backbone.rotary_emb(cond, positions)
        cond_out: List[torch.Tensor] = []
        stats: List[AdapterStats] = []
        with attention_implementation(self.backbone, self._joint_kernel()):
            for j, layer in enumerate(self.late_layers):
                h = layer(torch.cat([cond, z.to(dtype)], dim=1), position_embeddings=cos_sin, attention_mask=mask,
                          position_ids=positions[0])
                cond, z = h[:, :lc], h[:, lc:]
                cond_out.append(cond)
                if self.adapters is not None:
                    adapter = self.adapters[j]
                    z = self._apply_adapter(adapter, z[:, None], adapter.condition_memory(cond), bias,
                                            time_features, history, stats, return_diagnostics)[:, 0]
        eps = self.readout(z.to(dtype), self.backbone.final_norm)
        return JointOutputs(eps=eps, condition_hidden=tuple(cond_out),
                            diagnostics=summarize(stats) if return_diagnostics else None)

    def _joint_kernel(self) -> str:
        current = self.backbone.vlm.config.text_config._attn_implementation
        return current if current in ("sdpa", "eager") else "sdpa"
