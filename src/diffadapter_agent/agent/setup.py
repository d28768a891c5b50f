"""`AgentSetup`: everything a `DiffAdapterAgent` is built from, as one frozen, validated dataclass.

It is the agent's constructor settings with the backbone-dependent defaults filled in, and it is what a
checkpoint stores under `config` (docs/checkpoint-format.md): `to_dict` writes exactly the keys checkpoints have
always held, and `from_checkpoint` reads every checkpoint written so far (keys a checkpoint predates take their
defaults; an unknown key is an error naming it).

Where a setup comes from:

* `AgentSetup.create(...)`: a fresh agent, from constructor arguments (None = "the backbone's default").
* `AgentSetup.resolve(..., stored=ckpt.config)`: an agent around a checkpoint. The checkpoint's setup wins;
  an explicitly given constructor value must agree with it (`CheckpointError` otherwise), except the backbone
  location and dtype (the same weights elsewhere, or bf16 inference of an fp32-trained head) and the
  `backbone_config` location (never a model setting, always taken as given).
* `setup.check_checkpoint(stored, source)`: `load_weights` into an existing agent: the same agreement rule with
  every setting of this setup counted as given.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional

from diffadapter_agent.model.backbone import QwenVLBackbone, load_backbone
from diffadapter_agent.model.backbone.tiny import build_tiny_backbone
from diffadapter_agent.model.checkpoint import CheckpointError
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.diffusion import NoiseScheduleConfig, SamplerConfig
from diffadapter_agent.model.vla import DiffAdapterVLA

TINY = "tiny"  # the offline toy Qwen3-VL, built from `backbone_seed` / `backbone_layers`

# A constructor argument equal to its default is "not given" (the checkpoint's value is used).
_GIVEN_DEFAULTS: Dict[str, Any] = {"backbone": TINY, "backbone_dtype": None, "model": {}, "max_prompt_tokens": None,
                                   "min_pixels": None, "max_pixels": None, "history_scale": None}
_STORED_KEYS = ("backbone", "backbone_config", "backbone_dtype", "model", "history_scale", "max_prompt_tokens",
                "min_pixels", "max_pixels", "backbone_seed", "backbone_layers", "schedule", "sampler")
# a checkpoint's `schedule` has always held these two; other fields are written only when not at their default
_SCHEDULE_KEYS = ("num_train_steps", "kind")


@dataclass(frozen=True)
class AgentSetup:
    """The resolved setup of a `DiffAdapterAgent` (see the module docstring for where it comes from).

    backbone: "tiny" or a local path / hub id of a Qwen3-VL or Alpamayo-1.5 checkpoint.
    model: the network's config; `model.dtype` is the frozen backbone's dtype (`backbone_dtype`).
    max_prompt_tokens: fixed feature length [tokens] (prompts are left-padded to it).
    history_scale: factor on the history x, y [m] before the history encoder [1].
    min_pixels, max_pixels: image-size bounds of the processor [pixels] (None: the backbone's own).
    backbone_config: Alpamayo-1.5 only, the Qwen3-VL config source; a location, not a model setting.
    backbone_seed, backbone_layers: how the tiny backbone is built.
    schedule: the DDPM noise schedule the head is trained with; sampler: the deterministic sampler.
    """

    backbone: str = TINY
    model: DiffAdapterConfig = field(default_factory=DiffAdapterConfig.tiny)
    max_prompt_tokens: int = 512
    history_scale: float = 1.0
    min_pixels: Optional[int] = None
    max_pixels: Optional[int] = None
    backbone_config: Optional[str] = None
    backbone_seed: int = 0
    backbone_layers: int = 4
    schedule: NoiseScheduleConfig = NoiseScheduleConfig()
    sampler: SamplerConfig = SamplerConfig()

    def __post_init__(self) -> None:
        if not isinstance(self.backbone, str) or not self.backbone:
            raise ValueError(f"backbone must be 'tiny' or a path / hub id, got {self.backbone!r}")
        if not isinstance(self.model, DiffAdapterConfig):
            raise ValueError(f"model must be a DiffAdapterConfig, got {type(self.model).__name__}")
        for name in ("max_prompt_tokens", "backbone_layers"):
            _check_int(name, getattr(self, name), minimum=1)
        _check_int("backbone_seed", self.backbone_seed, minimum=None)
        for name in ("min_pixels", "max_pixels"):
            if getattr(self, name) is not None:
                _check_int(name, getattr(self, name), minimum=1)
        if self.min_pixels is not None and self.max_pixels is not None and self.min_pixels > self.max_pixels:
            raise ValueError(f"min_pixels={self.min_pixels} exceeds max_pixels={self.max_pixels}")
        scale = self.history_scale
        if isinstance(scale, bool) or not isinstance(scale, numbers.Real) or not math.isfinite(scale) or scale <= 0:
            raise ValueError(f"history_scale must be a positive number, got {scale!r}")
        if self.backbone_config is not None and not isinstance(self.backbone_config, str):
            raise ValueError(f"backbone_config must be a path, got {self.backbone_config!r}")
        if not isinstance(self.schedule, NoiseScheduleConfig) or not isinstance(self.sampler, SamplerConfig):
            raise ValueError("schedule and sampler must be NoiseScheduleConfig and SamplerConfig")

    @property
    def backbone_dtype(self) -> str:
        """dtype of the frozen VLM ("float32", "bfloat16", ...)."""
        return self.model.dtype

    @property
    def tiny(self) -> bool:
        return self.backbone == TINY

    # ------------------------------------------------------------------------------------------- building

    @classmethod
    def create(cls, backbone: str = TINY, backbone_dtype: Optional[str] = None,
               model: Optional[Mapping[str, Any]] = None, history_scale: Optional[float] = None,
               max_prompt_tokens: Optional[int] = None, min_pixels: Optional[int] = None,
               max_pixels: Optional[int] = None, backbone_config: Optional[str] = None,
               sampler: Optional[Mapping[str, Any]] = None) -> "AgentSetup":
        """A fresh agent's setup: the given values, the backbone's defaults for the rest.

        Defaults: `DiffAdapterConfig.tiny()` and 512 prompt tokens for the tiny backbone, the paper's config
        and 4096 tokens otherwise; dtype `backbone_dtype`, else `model["dtype"]`, else float32; history scale 1.
        """
        return cls._complete({"backbone": backbone, "backbone_config": backbone_config,
                              "backbone_dtype": backbone_dtype, "model": dict(model or {}),
                              "history_scale": history_scale, "max_prompt_tokens": max_prompt_tokens,
                              "min_pixels": min_pixels, "max_pixels": max_pixels}, sampler)

    @classmethod
    def resolve(cls, stored: Optional[Mapping[str, Any]], source: str = "checkpoint",
                sampler: Optional[Mapping[str, Any]] = None, **given: Any) -> "AgentSetup":
        """`create(**given)` without a checkpoint; with one (`stored` = its `config`), the checkpoint's setup
        after checking that the explicitly given values agree with it. `sampler` overrides the stored sampler."""
        if stored is None:
            return cls.create(**given, sampler=sampler)
        unknown = sorted(set(given) - set(_GIVEN_DEFAULTS) - {"backbone_config"})
        if unknown:
            raise TypeError(f"unknown setup argument(s): {unknown}")
        return cls._complete(_merge(given, _check_stored(stored, source), source), sampler, source)

    @classmethod
    def from_checkpoint(cls, stored: Mapping[str, Any], source: str = "checkpoint") -> "AgentSetup":
        """The setup a checkpoint's `config` describes (`backbone_config` is not taken from it)."""
        return cls.resolve(stored, source)

    def check_checkpoint(self, stored: Mapping[str, Any], source: str) -> None:
        """CheckpointError when a checkpoint's setup contradicts this one (`load_weights`)."""
        given = self.to_dict()
        _merge({k: given[k] for k in _GIVEN_DEFAULTS}, _check_stored(stored, source), source)

    @classmethod
    def _complete(cls, setup: Mapping[str, Any], sampler: Optional[Mapping[str, Any]] = None,
                  source: Optional[str] = None) -> "AgentSetup":
        """Fill the defaults that depend on the backbone; ValueError (CheckpointError for a checkpoint) if invalid."""
        try:
            tiny = setup["backbone"] == TINY
            base = DiffAdapterConfig.tiny() if tiny else DiffAdapterConfig()
            overrides = dict(setup.get("model") or {})
            overrides["dtype"] = setup.get("backbone_dtype") or overrides.get("dtype") or "float32"
            history_scale = setup.get("history_scale")
            max_prompt_tokens = setup.get("max_prompt_tokens")
            schedule = dict(setup.get("schedule") or {"num_train_steps": 100, "kind": "cosine"})
            return cls(backbone=setup["backbone"], model=base.replace(**overrides),
                       max_prompt_tokens=(512 if tiny else 4096) if max_prompt_tokens is None else max_prompt_tokens,
                       history_scale=1.0 if history_scale is None else history_scale,
                       min_pixels=setup.get("min_pixels"), max_pixels=setup.get("max_pixels"),
                       backbone_config=setup.get("backbone_config"),
                       backbone_seed=setup.get("backbone_seed", 0), backbone_layers=setup.get("backbone_layers", 4),
                       schedule=NoiseScheduleConfig(**schedule),
                       sampler=SamplerConfig(**{**dict(setup.get("sampler") or {}), **dict(sampler or {})}))
        except (TypeError, ValueError) as err:
            if source is None or isinstance(err, CheckpointError):
                raise
            raise CheckpointError(f"{source}: invalid setup in config.json ({err})") from None

    def build_model(self) -> DiffAdapterVLA:
        """The network this setup describes, with untrained heads (the tiny backbone is built from its seed)."""
        if self.tiny:
            vlm, processor = build_tiny_backbone(self.backbone_seed, num_layers=self.backbone_layers,
                                                 dtype=self.model.torch_dtype)
            backbone = QwenVLBackbone(vlm, processor)
        else:
            backbone = load_backbone(self.backbone, dtype=self.backbone_dtype, local_files_only=True,
                                     vlm_config=self.backbone_config)
        return DiffAdapterVLA(backbone, self.model)

    # -------------------------------------------------------------------------------------------- storing

    def to_dict(self) -> Dict[str, Any]:
        """The checkpoint's `config` (JSON types only)."""
        schedule = {k: getattr(self.schedule, k) for k in _SCHEDULE_KEYS}
        for f in dataclasses.fields(NoiseScheduleConfig):
            value = getattr(self.schedule, f.name)
            if f.name not in schedule and value != f.default:
                schedule[f.name] = value
        return {"backbone": self.backbone, "backbone_config": self.backbone_config,
                "backbone_dtype": self.backbone_dtype, "model": self.model.to_dict(),
                "history_scale": self.history_scale, "max_prompt_tokens": self.max_prompt_tokens,
                "min_pixels": self.min_pixels, "max_pixels": self.max_pixels,
                "backbone_seed": self.backbone_seed, "backbone_layers": self.backbone_layers, "schedule": schedule,
                "sampler": dataclasses.asdict(self.sampler)}


def _check_int(name: str, value: Any, minimum: Optional[int]) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or (minimum is not None and value < minimum):
        bound = "an integer" if minimum is None else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {bound}, got {value!r}")


def _check_stored(stored: Mapping[str, Any], source: str) -> Mapping[str, Any]:
    if not isinstance(stored, Mapping):
        raise CheckpointError(f"{source}: config must be a JSON object, got {type(stored).__name__}")
    unknown = sorted(set(stored) - set(_STORED_KEYS))
    if unknown:
        raise CheckpointError(f"{source}: unknown setup key(s) {unknown} in config.json")
    if "backbone" not in stored:
        raise CheckpointError(f"{source}: config.json names no backbone")
    return stored


def _merge(given: Mapping[str, Any], stored: Mapping[str, Any], source: str) -> Dict[str, Any]:
    """The checkpoint's setup, after checking that explicitly given constructor values agree with it."""
    merged = dict(stored)
    merged["backbone_config"] = given.get("backbone_config")
    for key, default in _GIVEN_DEFAULTS.items():
        value = given.get(key)
        if value is None or value == default:
            continue
        if key == "model":
            # a field the checkpoint predates (e.g. ego_status_input) reads as its default
            try:
                stored_model = DiffAdapterConfig.from_dict(stored.get("model", {})).to_dict()
            except (TypeError, ValueError) as err:
                raise CheckpointError(f"{source}: invalid model config in config.json ({err})") from None
            conflicts = {k: (v, stored_model.get(k)) for k, v in value.items() if stored_model.get(k) != v}
            if conflicts:
                raise CheckpointError(f"{source}: model settings {conflicts} (given, checkpoint) contradict the "
                                      f"checkpoint; leave them out to use the checkpoint's")
        elif key == "backbone":
            if stored.get("backbone") == TINY:
                raise CheckpointError(f"{source} was trained on the tiny backbone, not {value!r}")
            merged[key] = value  # the same weights at another path; the backbone fingerprint is checked on load
        elif key == "backbone_dtype":
            merged[key] = value  # a dtype change (e.g. bf16 inference of an fp32-trained head) is allowed
        elif stored.get(key) != value:
            raise CheckpointError(f"{source}: {key}={value!r} contradicts the checkpoint's {stored.get(key)!r}")
    return merged
