"""`DiffAdapterConfig`: everything that shapes the DiffAdapterVLA model, as one frozen dataclass.

The defaults are the paper's (Methodology and Appendix of `diffadapter-vla-paper.tex`): K = 12 late layers, a
384-dimensional adapter bottleneck with 8 heads, 8 future poses of (x, y, heading), 4 history states. The
ablation switches reproduce the paper's experiments (see `docs/model.md`, "Switches"):

==========================  ======================================================================================
switch                      meaning
==========================  ======================================================================================
``num_late_layers``         K, the number of final VLM layers that carry trajectory tokens (Table "late-layer span")
``use_adapters=False``      "no DiffAdapter": trajectory tokens pass the frozen late layers with no update between
                            them; needs ``use_history_encoder=False`` (g_t is read only by the adapters)
``use_history_encoder``     False: "no history encoder", no g_t and no history-fusion stage in the adapters
``attention``               "asymmetric" (eq. asymmetric-joint-mask) or "bidirectional" (condition queries may also
                            read the trajectory tokens; only the joint path is exact then, `predict_eps` uses it)
``ego_status_input``        True: an extension beyond the paper (default off): the current ego velocity, acceleration
                            and driving command, as numbers, are embedded and added inside the history encoder
                            (`modules.history`); needs ``use_history_encoder=True``
``slot_readout``            True: an extension beyond the paper (default off): what the frozen VLM states at its scene
                            slots (`QwenVLBackbone.slot_answers`, read as numbers by `slots.stated_values`) is
                            embedded and added inside the history encoder; needs ``use_history_encoder=True`` and
                            a slot-pretrained backbone
``interface``               "inside" (the paper's model), "outside_late" (the K adapters are stacked outside the VLM,
                            adapter j cross-attends to late layer j's condition states), "final_only" (the same stack,
                            every adapter cross-attends to the final layer's condition states)
==========================  ======================================================================================

The number of denoising steps belongs to the sampler (`diffadapter_agent.model.diffusion`), not to this config.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Optional

import torch

from pdms.config import CANDIDATE_SAMPLING

ATTENTION_MODES = ("asymmetric", "bidirectional")
INTERFACES = ("inside", "outside_late", "final_only")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16, "float64": torch.float64}


def resolve_dtype(name: str) -> torch.dtype:
    """`"bfloat16"` -> `torch.bfloat16`; raises ValueError naming the accepted names."""
    try:
        return DTYPES[name]
    except KeyError:
        raise ValueError(f"dtype {name!r} is not one of {sorted(DTYPES)}") from None


@dataclass(frozen=True)
class DiffAdapterConfig:
    # --- trajectory --------------------------------------------------------------------------------------------
    num_future_poses: int = CANDIDATE_SAMPLING.num_poses  # H = 8, future waypoints at 2 Hz (4 s horizon, NAVSIM)
    pose_dim: int = 3  # d, (x [m], y [m], heading [rad]) in the current ego frame, normalised to [-1, 1]
    history_length: int = 4  # T_h, ego states given to the history encoder (NAVSIM: 4 at 2 Hz, index -1 = now)
    # --- where the trajectory lives ----------------------------------------------------------------------------
    num_late_layers: int = 12  # K, final VLM layers equipped with DiffAdapters (paper default 12)
    # --- DiffAdapter -------------------------------------------------------------------------------------------
    adapter_dim: int = 384  # bottleneck width of each DiffAdapter
    adapter_heads: int = 8  # heads of the adapter self- and cross-attention (adapter_dim must divide)
    adapter_ffn_ratio: float = 4.0  # hidden width of the adapter FFN / history-fusion MLP, x adapter_dim
    timestep_embed_dim: int = 256  # width of the sinusoidal diffusion-step embedding (even)
    # hidden width of the history encoder's two MLPs, x VLM hidden size. The paper gives no width; 1.75 reproduces
    # its trainable-share table (2.03 / 2.54 / 3.05 / 3.56 / 4.06 % at K = 4..20) within 0.02 pp on the 8B model
    history_mlp_ratio: float = 1.75
    # --- ablation switches -------------------------------------------------------------------------------------
    use_adapters: bool = True  # False: "no DiffAdapter"
    use_history_encoder: bool = True  # False: "no history trajectory encoder"
    # not in the paper: current ego status (velocity, acceleration, command; 8 numbers) embedded into g_t
    ego_status_input: bool = False
    # not in the paper: what the frozen VLM states at its scene slots (14 numbers) embedded into g_t
    slot_readout: bool = False
    attention: str = "asymmetric"  # "asymmetric" | "bidirectional"
    interface: str = "inside"  # "inside" | "outside_late" | "final_only"
    # --- numerics ----------------------------------------------------------------------------------------------
    dtype: str = "float32"  # dtype of the frozen backbone ("bfloat16" for the 8B model, "float64" in tests)
    # dtype of the trainable weights (and so of their AdamW state and the checkpoints). None = float32 master
    # weights whatever the backbone (float64 with a float64 backbone); see `trainable_torch_dtype`
    trainable_dtype: Optional[str] = None
    init_std: float = 0.02  # [1] std of the normal init of trainable linear/embedding weights

    def __post_init__(self) -> None:
        positive = ("num_future_poses", "pose_dim", "history_length", "num_late_layers", "adapter_dim",
                    "adapter_heads", "timestep_embed_dim")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} ({value!r}) must be a positive integer")
        if self.adapter_dim % self.adapter_heads:
            raise ValueError(f"adapter_dim ({self.adapter_dim}) must be divisible by adapter_heads "
                             f"({self.adapter_heads})")
        if self.timestep_embed_dim % 2:
            raise ValueError(f"timestep_embed_dim ({self.timestep_embed_dim}) must be even")
        for name in ("adapter_ffn_ratio", "history_mlp_ratio", "init_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} ({getattr(self, name)!r}) must be > 0")
        if self.attention not in ATTENTION_MODES:
            raise ValueError(f"attention ({self.attention!r}) must be one of {ATTENTION_MODES}")
        if self.interface not in INTERFACES:
            raise ValueError(f"interface ({self.interface!r}) must be one of {INTERFACES}")
        resolve_dtype(self.dtype)
        if self.trainable_dtype is not None:
            resolve_dtype(self.trainable_dtype)
        if not self.use_adapters and self.use_history_encoder:
            raise ValueError("use_adapters=False needs use_history_encoder=False: the history feature g_t is read "
                             "only by the DiffAdapters (the paper ablates both together)")
        if self.ego_status_input and not self.use_history_encoder:
            raise ValueError("ego_status_input=True needs use_history_encoder=True: the ego status is embedded "
                             "into the history feature g_t")
        if self.slot_readout and not self.use_history_encoder:
            raise ValueError("slot_readout=True needs use_history_encoder=True: the slot answers are embedded into "
                             "the history feature g_t")
        if self.interface != "inside" and not self.use_adapters:
            raise ValueError(f"interface={self.interface!r} needs use_adapters=True: outside the VLM the adapters "
                             "are the whole trajectory network")
        if self.attention == "bidirectional" and self.interface != "inside":
            raise ValueError(f"attention='bidirectional' needs interface='inside' (got {self.interface!r}): "
                             "outside the VLM there is no joint attention to open")

    # ------------------------------------------------------------------------------------------------ helpers

    @property
    def torch_dtype(self) -> torch.dtype:
        return resolve_dtype(self.dtype)

    @property
    def trainable_torch_dtype(self) -> torch.dtype:
        """The trainable modules' dtype: `trainable_dtype`, else float32 (float64 under a float64 backbone).

        A bf16 backbone does not make the trainable weights bf16: AdamW steps of ~lr on bf16 weights round away
        (bf16 spacing at 1.0 is 7.8e-3), so the heads keep float32 master weights; the casts at the seams to the
        frozen layers are in `DiffAdapterVLA` (docs/model.md, "Precision").
        """
        if self.trainable_dtype is not None:
            return resolve_dtype(self.trainable_dtype)
        return torch.float64 if self.torch_dtype == torch.float64 else torch.float32

    @property
    def exact_cache(self) -> bool:
        """True when the per-layer condition cache is exact (the condition never reads the trajectory)."""
        return self.attention == "asymmetric"

    @classmethod
    def tiny(cls, **overrides: Any) -> "DiffAdapterConfig":
        """A config for the tiny offline backbone (`backbone.tiny`): K = 2, a 32-wide bottleneck, 4 heads."""
        base = dict(num_late_layers=2, adapter_dim=32, adapter_heads=4, timestep_embed_dim=32)
        base.update(overrides)
        cls.check_fields(base)
        return cls(**base)

    def replace(self, **changes: Any) -> "DiffAdapterConfig":
        self.check_fields(changes)
        return dataclasses.replace(self, **changes)

    @classmethod
    def check_fields(cls, data: Mapping[str, Any]) -> None:
        """ValueError naming every key of ``data`` that is not a field."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown DiffAdapterConfig field(s): {unknown}; known: {', '.join(sorted(known))}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DiffAdapterConfig":
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        cls.check_fields(data)
        return cls(**dict(data))
