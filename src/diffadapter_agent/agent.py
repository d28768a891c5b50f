"""`DiffAdapterAgent`: DiffAdapterVLA as a NAVSIM agent (and, without NAVSIM, as a standalone planner).

Interface (NAVSIM's `AbstractAgent`, ../shared/reference/navsim.md §1): `name`, `initialize`,
`get_sensor_config` (CAM_F0 of the current frame; ego statuses always come with the input),
`get_feature_builders` / `get_target_builders`, `forward` -> {"trajectory": [B, 8, 3]}, `compute_loss`,
`get_optimizers`, `get_training_callbacks`, `compute_trajectory`. Plus what `pdms-eval` and `diffadapter-train`
use: `compute_trajectories` (batched, device-safe), `build_features`, `collate`, `denoising_loss`,
`sample_batch`, `save_checkpoint`, `load_weights`.

Features (one scene, unbatched; what the feature cache stores and NAVSIM's default collate can stack):

    input_ids, attention_mask, mm_token_type_ids   (Lmax,) int64, left-padded to `max_prompt_tokens`
    position_ids                                   (3, Lmax) int64 explicit M-RoPE positions (pads 0)
    pixel_values_u8 | pixel_values                 (P, C·T·ps·ps) the processor's patches, as uint8 when that
                                                   round-trips exactly (it does for Qwen's rescale+normalize)
    image_grid_thw                                 (1, 3) int64
    history_poses (4, 3) float64, history_valid (4,) bool
    ego_status (8,) float64                        current velocity, acceleration, command (read by the model
                                                   only with `ego_status_input`)

A batch is trimmed to its longest prompt before the VLM runs, so the fixed padding costs no compute; the
model's outputs do not depend on padding (explicit positions, masked keys).

Training in NAVSIM's Lightning module: `forward` receives only the features, but the DDPM objective needs the
targets. So in training mode `forward` returns an empty dict and `compute_loss` runs the whole objective
(condition under no_grad, noised targets, eps prediction, MSE). In eval mode `forward` samples trajectories.

Sampling is deterministic per scene: the initial noise of a scene is drawn from a generator seeded by the
agent's seed and a hash of the scene's integer features (prompt token ids, image grid, uint8 pixel codes; see
`scene_noise_seed`), so a scene gets the same trajectory alone, in any batch, in any worker, and under NAVSIM's
runner as under `pdms-eval`; float noise in the poses cannot pick another draw.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from .checkpoint import (Checkpoint, CheckpointError, check_state_dict, load_checkpoint, save_checkpoint)
from .config import DiffAdapterConfig
from .training.distributed import check_device
from .diffusion import NoiseSchedule, NoiseScheduleConfig, PoseNormalizer, SamplerConfig, denoising_loss, sample
from .navsim_compat import (NUM_POSES, AbstractAgent, AbstractFeatureBuilder, AbstractTargetBuilder, SensorConfig,
                            Trajectory, current_frame_sensor_config, init_abstract_agent, make_trajectory)
from .training.optim import OptimConfig, build_optimizer, build_scheduler

CHECKPOINT_KIND = "diffadapter"
TINY = "tiny"
TOKEN_KEYS = ("input_ids", "attention_mask", "mm_token_type_ids")
HISTORY_KEYS = ("history_poses", "history_valid")


class DiffAdapterFeatureBuilder(AbstractFeatureBuilder):
    """AgentInput -> the agent's per-scene feature tensors (see the module docstring)."""

    def __init__(self, agent: "DiffAdapterAgent"):
        self._agent = agent

    def get_unique_name(self) -> str:
        return "diffadapter_features"

    def compute_features(self, agent_input: Any) -> Dict[str, torch.Tensor]:
        return self._agent.build_features(agent_input)


class TrajectoryTargetBuilder(AbstractTargetBuilder):
    """`trajectory` (8, 3) float32: the logged future poses in the current rear-axle frame."""

    def get_unique_name(self) -> str:
        return "trajectory_target"

    def compute_targets(self, scene: Any) -> Dict[str, torch.Tensor]:
        future = scene.get_future_trajectory(NUM_POSES)
        return {"trajectory": torch.as_tensor(np.asarray(getattr(future, "poses", future)), dtype=torch.float32)}


class DiffAdapterAgent(AbstractAgent):
    """DiffAdapterVLA behind NAVSIM's agent interface.

    Args:
        checkpoint_path: a checkpoint (or training run) to load in `initialize`; its config fixes the backbone
            and the model, so `backbone`/`model` must then be left at their defaults or agree with it.
        backbone: "tiny" (the offline toy Qwen3-VL, built from its seed) or a local path / hub id of a
            Qwen3-VL checkpoint (Cosmos-Reason2-8B) or an Alpamayo-1.5 checkpoint directory.
        backbone_dtype: dtype of the frozen VLM ("float32" default on CPU and for the tiny model, "bfloat16"
            recommended for the 8B model on GPU). The trainable heads stay float32 (`DiffAdapterConfig.
            trainable_dtype`), so do their optimizer state and checkpoints.
        model: `DiffAdapterConfig` overrides (e.g. {"num_late_layers": 12}); default `DiffAdapterConfig.tiny()`
            for the tiny backbone and the paper's config otherwise.
        sampler: `SamplerConfig` fields (default: 5 deterministic x0-projection steps, as the paper).
        device: where `initialize` puts the model ("cpu", "cuda", "cuda:1").
        history_scale: factor applied to the history x, y [m] before the history encoder (default 1). The
            encoder's LayerNorm after its input projection is nearly invariant to the input's scale, so with
            poses of tens of metres it sees the direction of the history rather than its length (the speed);
            0.1 (units of 10 m) keeps the speed visible. Stored in the checkpoint.
        backbone_config: only for an Alpamayo-1.5 `backbone` whose config.json names no `vlm_name_or_path`: the
            Qwen3-VL config source (a local Cosmos-Reason2-8B directory).
        seed: base seed of the per-scene sampling noise.
        max_prompt_tokens: fixed feature length (prompts are left-padded to it; longer ones are an error).
        min_pixels, max_pixels: image-size bounds of the processor [pixels] (None: the backbone's).
        normalization_path: pose statistics (JSON of `PoseNormalizer.save`) for training under NAVSIM's own
            trainer, which never calls `set_normalizer` (`diffadapter-train --write-normalization` writes it);
            a checkpoint's statistics replace it in `initialize`.
        lr, min_lr, warmup_steps, total_steps, weight_decay: `get_optimizers` (NAVSIM's trainer).
    """

    requires_checkpoint = True  # evaluation harnesses (pdms-eval) refuse to run it on random weights

    def __init__(self, checkpoint_path: Optional[str] = None, backbone: str = TINY,
                 backbone_dtype: Optional[str] = None, model: Optional[Mapping[str, Any]] = None,
                 sampler: Optional[Mapping[str, Any]] = None, device: str = "cpu", seed: int = 0,
                 backbone_config: Optional[str] = None, history_scale: Optional[float] = None,
                 max_prompt_tokens: Optional[int] = None, min_pixels: Optional[int] = None,
                 max_pixels: Optional[int] = None, normalization_path: Optional[str] = None, lr: float = 1e-5, min_lr: float = 1e-6, warmup_steps: int = 500,
                 total_steps: int = 10_000, weight_decay: float = 1e-4) -> None:
        init_abstract_agent(self, requires_scene=False)
        self._checkpoint_path = checkpoint_path
        self._device = check_device(device)
        self._seed = int(seed)
        self._optim = OptimConfig(lr=lr, min_lr=min_lr, warmup_steps=warmup_steps, total_steps=total_steps,
                                  weight_decay=weight_decay)
        setup = {"backbone": backbone, "backbone_config": backbone_config, "backbone_dtype": backbone_dtype,
                 "model": dict(model or {}), "history_scale": history_scale,
                 "max_prompt_tokens": max_prompt_tokens, "min_pixels": min_pixels, "max_pixels": max_pixels}
        self._checkpoint: Optional[Checkpoint] = None
        if checkpoint_path is not None:
            self._checkpoint = load_checkpoint(checkpoint_path, expected_kind=CHECKPOINT_KIND)
            setup = _merge_setup(setup, self._checkpoint.config, str(self._checkpoint.path))
        self._setup = _complete_setup(setup)
        self._sampler = SamplerConfig(**{**self._setup.get("sampler", {}), **dict(sampler or {})})
        self.model = _build_model(self._setup)
        self.schedule = NoiseSchedule(NoiseScheduleConfig(**self._setup["schedule"]))
        self.normalizer: Optional[PoseNormalizer] = None
        if normalization_path is not None:
            self.normalizer = PoseNormalizer.load(normalization_path)
        self._processor = self.model.backbone.processor
        _apply_pixel_bounds(self._processor, self._setup)

    # ------------------------------------------------------------------------------------ NAVSIM interface

    def name(self) -> str:
        return "diffadapter"

    def get_sensor_config(self) -> SensorConfig:
        return current_frame_sensor_config()

    def initialize(self) -> None:
        """Load the checkpoint given at construction (strictly) and move the model to the device."""
        if self._checkpoint is not None:
            self._load(self._checkpoint)
            self._checkpoint = None  # free the CPU copy
        self.to(self._device)
        self.eval()

    def get_feature_builders(self) -> List[AbstractFeatureBuilder]:
        return [DiffAdapterFeatureBuilder(self)]

    def get_target_builders(self) -> List[AbstractTargetBuilder]:
        return [TrajectoryTargetBuilder()]

    def forward(self, features: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        if self.training:
            return {}  # the DDPM objective needs the targets: see compute_loss
        return {"trajectory": self.sample_batch(features)}

    def compute_loss(self, features: Dict[str, torch.Tensor], targets: Dict[str, torch.Tensor],
                     predictions: Dict[str, torch.Tensor]) -> torch.Tensor:
        return self.denoising_loss(features, targets["trajectory"])

    def get_optimizers(self) -> Dict[str, Any]:
        optimizer = build_optimizer(self.trainable_parameters(), self._optim)
        return {"optimizer": optimizer,
                "lr_scheduler": {"scheduler": build_scheduler(optimizer, self._optim), "interval": "step"}}

    def get_training_callbacks(self) -> list:
        try:
            from .training.lightning_export import ExportCheckpointCallback
        except ImportError:  # no pytorch_lightning: nothing to register
            return []
        return [ExportCheckpointCallback(self)]

    def compute_trajectory(self, agent_input: Any) -> Trajectory:
        return make_trajectory(self.compute_trajectories([agent_input])[0])

    # ------------------------------------------------------------------------------------ batched inference

    def compute_trajectories(self, agent_inputs: Sequence[Any], scenes: Optional[Sequence[Any]] = None) -> np.ndarray:
        """(B, 8, 3) float32 poses for a list of agent inputs, on whatever device the model lives."""
        items = [self.build_features(a) for a in agent_inputs]
        return self.sample_batch(self.collate(items)).float().cpu().numpy()

    @torch.no_grad()
    def sample_batch(self, features: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Denoise trajectories for a batch of features; returns (B, 8, 3) poses on the CPU (float64)."""
        normalizer = self._require_normalizer()
        cond = self.condition_features(features)
        cache = self.model.prepare_adapter_memory(self.model.encode_condition(cond))
        x_t = self._initial_noise(features).to(self._model_device(), self.model.config.trainable_torch_dtype)

        def eps_fn(x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            return self.model.predict_eps(cache, x, s).to(x.dtype)

        result = sample(eps_fn, self.schedule, x_t, self._sampler)
        return normalizer.unnormalize(result.trajectory.double().cpu(), clip=True)

    def _initial_noise(self, features: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(B, 8, 3) float64 standard normal noise, one generator per scene, seeded by `scene_noise_seed`."""
        cfg = self.model.config
        noise = []
        for seed in scene_noise_seeds(features, self._seed):
            gen = torch.Generator().manual_seed(seed)
            noise.append(torch.randn((cfg.num_future_poses, cfg.pose_dim), generator=gen, dtype=torch.float64))
        return torch.stack(noise)

    # ------------------------------------------------------------------------------------ training

    def denoising_loss(self, features: Mapping[str, torch.Tensor], target: torch.Tensor,
                       generator: Optional[torch.Generator] = None,
                       frozen: Optional[Sequence[Mapping[str, Any]]] = None) -> torch.Tensor:
        """The paper's L_denoise for a batch: target (B, 8, 3) poses -> MSE of the predicted noise.

        `frozen`: the scenes' `frozen_condition` parts, to skip the VLM forward (same result).
        """
        normalizer = self._require_normalizer()
        device = self._model_device()
        dtype = self.model.config.trainable_torch_dtype
        x0 = normalizer.normalize(target.to(device=device, dtype=torch.float64)).to(dtype)
        x_t, t, eps = self.schedule.training_pair(x0, generator)
        if frozen is not None:
            cache = self._assemble_condition(frozen, features)
        else:
            cache = self.model.encode_condition(self.condition_features(features))
        return denoising_loss(self.model.predict_eps(cache, x_t, t).to(dtype), eps)

    @torch.no_grad()
    def frozen_condition(self, features: Mapping[str, torch.Tensor]) -> List[Dict[str, torch.Tensor]]:
        """The frozen part of the condition (VLM keys/values/states) per scene, trimmed to its valid tokens, CPU.

        Deterministic (the VLM is frozen and in eval mode), so a trainer may compute it once per scene and reuse it
        every epoch (`diffadapter-train --memo-condition`); `denoising_loss(..., frozen=...)` takes it back.
        """
        cond = self.condition_features(features)
        cache = self.model.encode_condition(cond)
        out = []
        for b in range(cache.batch_size):
            valid = cache.valid[b]
            cols = torch.nonzero(valid).reshape(-1)
            start, stop = int(cols[0]), int(cols[-1]) + 1  # left padding: one contiguous valid run
            cut = slice(start, stop)
            out.append({
                "keys": [k[b, :, cut].cpu() for k in cache.keys], "values": [v[b, :, cut].cpu() for v in cache.values],
                "hidden": [h[b, cut].cpu() for h in cache.hidden], "split_hidden": cache.split_hidden[b, cut].cpu(),
                "position_ids": cache.position_ids[:, b, cut].cpu(), "next_position": cache.next_position[b].cpu(),
            })
        return out

    def _assemble_condition(self, frozen: Sequence[Mapping[str, Any]], features: Mapping[str, torch.Tensor]) -> Any:
        """A `ConditionCache` from per-scene frozen parts (left-padded to the longest) plus a fresh g_t."""
        from .model import ConditionCache

        device = self._model_device()
        length = max(int(f["split_hidden"].shape[0]) for f in frozen)

        def pad(t: torch.Tensor, dim: int) -> torch.Tensor:
            missing = length - t.shape[dim]
            if missing == 0:
                return t
            shape = list(t.shape)
            shape[dim] = missing
            return torch.cat([torch.zeros(shape, dtype=t.dtype), t], dim=dim)

        stack = lambda parts, dim: torch.stack([pad(p, dim) for p in parts]).to(device)  # noqa: E731
        n_layers = len(frozen[0]["keys"])
        valid = torch.stack([pad(torch.ones(int(f["split_hidden"].shape[0]), dtype=torch.bool), 0) for f in frozen])
        history = None
        if self.model.history_encoder is not None:
            history = self.model.history_encoder(self._history_poses(features).to(device),
                                                 features["history_valid"].bool().to(device), None,
                                                 _ego_status(features, device))
        return ConditionCache(
            keys=tuple(stack([f["keys"][j] for f in frozen], 1) for j in range(n_layers)),
            values=tuple(stack([f["values"][j] for f in frozen], 1) for j in range(n_layers)),
            hidden=tuple(stack([f["hidden"][j] for f in frozen], 0) for j in range(n_layers)),
            split_hidden=stack([f["split_hidden"] for f in frozen], 0), valid=valid.to(device),
            position_ids=torch.stack([pad(f["position_ids"], 1) for f in frozen], dim=1).to(device),
            next_position=torch.stack([f["next_position"] for f in frozen]).to(device), history=history)

    def trainable_parameters(self) -> List[torch.nn.Parameter]:
        return self.model.trainable_parameters()

    def set_normalizer(self, normalizer: PoseNormalizer) -> None:
        self.normalizer = normalizer

    def _require_normalizer(self) -> PoseNormalizer:
        if self.normalizer is None:
            raise ValueError("the agent has no pose normalisation: load a checkpoint (checkpoint_path=...) or call "
                             "set_normalizer() with statistics fitted on the training split")
        return self.normalizer

    def _model_device(self) -> torch.device:
        return self.model.backbone.text_model.embed_tokens.weight.device

    # ------------------------------------------------------------------------------------ features

    def build_features(self, agent_input: Any) -> Dict[str, torch.Tensor]:
        """One scene's feature tensors (CPU, unbatched); see the module docstring."""
        from .backbone import build_features, sample_from_agent_input

        sample_ = sample_from_agent_input(agent_input)
        cond = build_features([sample_], self._processor, self.model.backbone,
                              history_length=self.model.config.history_length)
        length, limit = int(cond.input_ids.shape[1]), int(self._setup["max_prompt_tokens"])
        if length > limit:
            raise ValueError(f"prompt has {length} tokens, more than max_prompt_tokens={limit}; raise "
                             f"max_prompt_tokens or lower max_pixels")
        pad = limit - length
        pad_id = int(self._processor.tokenizer.pad_token_id)
        out = {
            "input_ids": _left_pad(cond.input_ids[0], pad, pad_id),
            "attention_mask": _left_pad(cond.attention_mask[0], pad, 0),
            "mm_token_type_ids": _left_pad(cond.mm_token_type_ids[0], pad, 0),
            "position_ids": _left_pad(cond.position_ids[:, 0], pad, 0),
            "image_grid_thw": cond.image_grid_thw.to(torch.int64),
            "history_poses": cond.history_poses[0].to(torch.float64),
            "history_valid": cond.history_valid[0].to(torch.bool),
            "ego_status": cond.ego_status[0].to(torch.float64),
        }
        packed = encode_pixels(cond.pixel_values, self._processor.image_processor)
        out.update(packed)
        return out

    def collate(self, items: Sequence[Mapping[str, torch.Tensor]]) -> Dict[str, torch.Tensor]:
        """Batch per-scene features: fixed-size tensors are stacked, image patches concatenated."""
        if not items:
            raise ValueError("collate needs at least one item")
        batch: Dict[str, torch.Tensor] = {}
        for key in items[0]:
            values = [item[key] for item in items]
            if key in ("pixel_values", "pixel_values_u8", "image_grid_thw"):
                batch[key] = torch.cat(values, dim=0)
            else:
                batch[key] = torch.stack(values)
        return batch

    def condition_features(self, batch: Mapping[str, torch.Tensor]) -> Any:
        """Collated (or NAVSIM-default-collated) features -> the model's `ConditionFeatures`, trimmed."""
        from .backbone import ConditionFeatures

        mask = batch["attention_mask"]
        if mask.dim() != 2:
            raise ValueError(f"attention_mask must be batched (B, L), got shape {tuple(mask.shape)}")
        keep = mask.bool().any(dim=0)
        first = int(torch.nonzero(keep)[0]) if keep.any() else 0
        trim = slice(first, mask.shape[1])
        if "pixel_values_u8" in batch:
            pixels = decode_pixels(batch["pixel_values_u8"], self._processor.image_processor)
        else:
            pixels = batch["pixel_values"].float()
        if pixels.dim() == 3:  # stacked by a default collate: (B, P, D)
            pixels = pixels.reshape(-1, pixels.shape[-1])
        grid = batch["image_grid_thw"].reshape(-1, 3)
        return ConditionFeatures(
            input_ids=batch["input_ids"][:, trim], attention_mask=batch["attention_mask"][:, trim],
            mm_token_type_ids=batch["mm_token_type_ids"][:, trim], pixel_values=pixels,
            image_grid_thw=grid, position_ids=batch["position_ids"][:, :, trim].permute(1, 0, 2).contiguous(),
            history_poses=self._history_poses(batch), history_valid=batch["history_valid"].bool(),
            ego_status=_ego_status(batch, None))

    def _history_poses(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(B, T, 3) history poses as the history encoder reads them: x, y scaled by `history_scale`."""
        poses = batch["history_poses"].double()
        scale = float(self._setup["history_scale"])
        if scale == 1.0:
            return poses
        return torch.cat([poses[..., :2] * scale, poses[..., 2:]], dim=-1)

    def camera_request(self) -> Tuple[Tuple[str, ...], Tuple[int, ...]]:
        """(camera names, history frame indices) the features need: CAM_F0 of the current frame."""
        return ("CAM_F0",), (3,)

    def feature_info(self) -> Dict[str, Any]:
        ip = self._processor.image_processor
        return {"backbone": "tiny" if self._setup["backbone"] == TINY else "qwen3-vl",
                "max_prompt_tokens": self._setup["max_prompt_tokens"],
                "history_length": self.model.config.history_length, "ego_status": "v2,a2,cmd4", "vocab": len(self._processor.tokenizer),
                "image_size": dict(ip.size), "patch_size": ip.patch_size, "merge_size": ip.merge_size,
                "image_mean": list(ip.image_mean), "image_std": list(ip.image_std),
                "prompt": _prompt_probe()}

    def feature_fingerprint(self) -> str:
        """A short hash of everything that shapes the features (a stale feature cache is refused)."""
        text = json.dumps(self.feature_info(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    # ------------------------------------------------------------------------------------ checkpoints

    def save_checkpoint(self, path: str | Path, *, optimizer: Optional[torch.optim.Optimizer] = None,
                        trainer_state: Optional[Mapping[str, Any]] = None,
                        meta: Optional[Mapping[str, Any]] = None) -> Path:
        """Write the trainable weights, the setup and the normalisation (docs/checkpoint-format.md)."""
        normalizer = self._require_normalizer()
        config = {**self._setup, "sampler": {"method": self._sampler.method, "num_steps": self._sampler.num_steps,
                                             "spacing": self._sampler.spacing, "clip_x0": self._sampler.clip_x0}}
        info = {"backbone_fingerprint": backbone_fingerprint(self.model.backbone),
                "trainable_parameters": self.model.num_trainable_parameters(), **dict(meta or {})}
        return save_checkpoint(path, self.model.trainable_state_dict(), kind=CHECKPOINT_KIND, config=config,
                               normalization=normalizer.to_dict(), meta=info, optimizer=optimizer,
                               trainer_state=trainer_state)

    def load_weights(self, path: str | Path) -> None:
        """Load the trainable weights and normalisation of a checkpoint whose setup matches this agent's."""
        ckpt = load_checkpoint(path, expected_kind=CHECKPOINT_KIND)
        _merge_setup(dict(self._setup), ckpt.config, str(ckpt.path))
        self._load(ckpt)

    def _load(self, ckpt: Checkpoint) -> None:
        expected = self.model.trainable_state_dict()
        check_state_dict(expected, ckpt.tensors, str(ckpt.path / "model.safetensors"))
        stored = ckpt.meta.get("backbone_fingerprint")
        if stored is not None and stored not in (backbone_fingerprint(self.model.backbone),
                                                 backbone_fingerprint(self.model.backbone, legacy=True)):
            raise CheckpointError(f"{ckpt.path} was trained on a different backbone than "
                                  f"{self._setup['backbone']!r} (fingerprint mismatch)")
        self.model.load_trainable_state_dict({k: v.to(expected[k].dtype) for k, v in ckpt.tensors.items()})
        if ckpt.normalization is None:
            raise CheckpointError(f"{ckpt.path} has no normalization.json")
        self.normalizer = PoseNormalizer.from_dict(ckpt.normalization, source=str(ckpt.path))


# ---------------------------------------------------------------------------------------- helpers


def scene_noise_seed(base_seed: int, input_ids: np.ndarray, image_grid_thw: np.ndarray,
                     pixels: np.ndarray) -> int:
    """Seed of one scene's initial sampling noise, from integer content only (docs/model.md, "Sampling noise").

    input_ids: (L,) the prompt's valid token ids; image_grid_thw: (images, 3); pixels: the scene's image patches,
    uint8 codes (what the features store for Qwen-style processors) or, for a processor whose output has no exact
    uint8 form, its float32 values. Hashed with BLAKE2b (8 bytes) over fixed little-endian encodings, so the seed
    is the same in every process and on every platform. No float the bridge computes (poses, velocities) enters
    directly: they reach the seed only through the prompt, whose 2-decimal text the model reads anyway, so a
    last-bit difference in an AgentInput changes neither the prompt nor the seed.
    """
    digest = hashlib.blake2b(digest_size=8, person=b"diffadapter-eps")
    digest.update(int(base_seed).to_bytes(8, "little", signed=True))
    pixels = np.asarray(pixels)
    parts = (np.asarray(input_ids, dtype="<i8"), np.asarray(image_grid_thw, dtype="<i8"),
             pixels if pixels.dtype == np.uint8 else pixels.astype("<f4"))
    for part in parts:
        digest.update(np.asarray(part.shape, dtype="<i8").tobytes())
        digest.update(part.dtype.str.encode())
        digest.update(np.ascontiguousarray(part).tobytes())
    return int.from_bytes(digest.digest(), "little") % (2 ** 63)


def scene_noise_seeds(features: Mapping[str, torch.Tensor], base_seed: int) -> List[int]:
    """`scene_noise_seed` of every scene of a collated (or NAVSIM-default-collated) feature batch."""
    mask = features["attention_mask"]
    batch_size = int(mask.shape[0])
    grid = features["image_grid_thw"].reshape(-1, 3).cpu().numpy()  # (images, 3)
    if grid.shape[0] % batch_size:
        raise ValueError(f"{grid.shape[0]} image grids for {batch_size} scenes")
    per_scene = grid.shape[0] // batch_size
    key = "pixel_values_u8" if "pixel_values_u8" in features else "pixel_values"
    pixels = features[key].cpu()
    if key == "pixel_values":
        pixels = pixels.float()
    if pixels.dim() == 3:  # stacked by a default collate: (B, P, D)
        scene_pixels = [pixels[b] for b in range(batch_size)]
    else:  # concatenated: (sum P, D), each image t * h * w patches
        counts = [int(np.prod(grid[b * per_scene:(b + 1) * per_scene], axis=1).sum()) for b in range(batch_size)]
        if sum(counts) != pixels.shape[0]:
            raise ValueError(f"{pixels.shape[0]} image patches, the image grids give {sum(counts)}")
        scene_pixels = list(torch.split(pixels, counts))
    ids = features["input_ids"].cpu()
    valid = mask.bool().cpu()
    return [scene_noise_seed(base_seed, ids[b][valid[b]].numpy(), grid[b * per_scene:(b + 1) * per_scene],
                             scene_pixels[b].numpy()) for b in range(batch_size)]


def _ego_status(batch: Mapping[str, torch.Tensor], device: Any) -> Optional[torch.Tensor]:
    """(B, 8) float64 ego status of a batch (None when the features predate it), optionally moved to `device`."""
    status = batch.get("ego_status")
    if status is None:
        return None
    status = status.double()
    return status if device is None else status.to(device)


def _left_pad(x: torch.Tensor, pad: int, value: int) -> torch.Tensor:
    """Pad the last dimension of `x` on the left by `pad` entries of `value`."""
    if pad == 0:
        return x.to(torch.int64).contiguous()
    shape = (*x.shape[:-1], pad)
    return torch.cat([torch.full(shape, value, dtype=torch.int64), x.to(torch.int64)], dim=-1)


def _pixel_stats(image_processor: Any, channels: int) -> Tuple[np.ndarray, np.ndarray, float]:
    mean = np.broadcast_to(np.asarray(image_processor.image_mean, dtype=np.float64), (channels,))
    std = np.broadcast_to(np.asarray(image_processor.image_std, dtype=np.float64), (channels,))
    return mean, std, float(image_processor.rescale_factor)


def decode_pixels(codes: torch.Tensor, image_processor: Any, channels: int = 3) -> torch.Tensor:
    """uint8 patch codes (…, D) -> the processor's float32 pixel values, through its own rescale/normalize."""
    array = codes.cpu().numpy()
    flat = array.reshape(-1, array.shape[-1])
    n, d = flat.shape
    x = flat.reshape(n, channels, d // channels).transpose(1, 0, 2)  # (C, n, D/C): channels first
    x = image_processor.rescale(x, image_processor.rescale_factor) if image_processor.do_rescale else x.astype(np.float32)
    if image_processor.do_normalize:
        x = image_processor.normalize(x, image_processor.image_mean, image_processor.image_std)
    x = np.ascontiguousarray(x.transpose(1, 0, 2).reshape(n, d), dtype=np.float32)
    return torch.from_numpy(x.reshape(array.shape))


def encode_pixels(pixel_values: torch.Tensor, image_processor: Any, channels: int = 3) -> Dict[str, torch.Tensor]:
    """{"pixel_values_u8": codes} when decoding them reproduces `pixel_values` bit for bit, else the floats."""
    pv = pixel_values.detach().cpu().float()
    n, d = pv.shape
    if d % channels == 0 and image_processor.do_rescale:
        mean, std, scale = _pixel_stats(image_processor, channels)
        per_col = np.repeat(np.arange(channels), d // channels)
        raw = (pv.numpy().astype(np.float64) * (std[per_col] if image_processor.do_normalize else 1.0)
               + (mean[per_col] if image_processor.do_normalize else 0.0)) / scale
        codes = np.rint(raw)
        if codes.min() >= 0 and codes.max() <= 255:
            codes_t = torch.from_numpy(codes.astype(np.uint8))
            if torch.equal(decode_pixels(codes_t, image_processor, channels), pv):
                return {"pixel_values_u8": codes_t}
    return {"pixel_values": pv}


def backbone_fingerprint(backbone: Any, *, legacy: bool = False) -> str:
    """Hash of a few frozen tensors: tells whether a checkpoint was trained on this very backbone.

    The values are hashed at bf16 precision, so the same weights loaded in float32, bf16 or float64 give the same
    fingerprint (a head trained over a float32 backbone runs over its bf16 copy). `legacy=True`: the hash that
    checkpoints written before this rule hold (values rounded to 4 decimals, which depends on the dtype).
    """
    digest = hashlib.sha256()
    named = dict(backbone.named_parameters())
    for name in sorted(named)[:: max(1, len(named) // 8)][:8]:
        values = named[name].detach().reshape(-1)[:1024]
        digest.update(name.encode())
        if legacy:
            digest.update(np.round(values.float().cpu().numpy(), 4).tobytes())
        else:
            digest.update(values.to(torch.bfloat16).float().cpu().numpy().tobytes())
    return digest.hexdigest()[:16]


def _prompt_probe() -> str:
    """Hash of the prompt text of a fixed sample: changes whenever the prompt template changes."""
    from .backbone import EgoStatusSample, PlanningSample, prompt_text

    status = EgoStatusSample(np.array([-1.0, 0.5, 0.1]), np.array([5.0, 0.0]), np.array([0.1, 0.0]))
    probe = PlanningSample(np.zeros((8, 8, 3), np.uint8), np.array([0, 1, 0, 0]), (status,) * 4)
    return hashlib.sha256(prompt_text(probe).encode()).hexdigest()[:12]


def _complete_setup(setup: Mapping[str, Any]) -> Dict[str, Any]:
    """Fill defaults that depend on the backbone (model config, dtype, prompt length, schedule)."""
    out = dict(setup)
    tiny = out["backbone"] == TINY
    base = DiffAdapterConfig.tiny() if tiny else DiffAdapterConfig()
    overrides = dict(out.get("model") or {})
    dtype = out.get("backbone_dtype") or overrides.get("dtype") or "float32"
    overrides["dtype"] = dtype
    out["model"] = base.replace(**overrides).to_dict()
    out["backbone_dtype"] = dtype
    if out.get("history_scale") is None:
        out["history_scale"] = 1.0
    out.setdefault("backbone_seed", 0)
    out.setdefault("backbone_layers", 4)
    if out.get("max_prompt_tokens") is None:
        out["max_prompt_tokens"] = 512 if tiny else 4096
    out.setdefault("schedule", {"num_train_steps": 100, "kind": "cosine"})
    return out


_SETUP_KEYS = ("backbone", "backbone_dtype", "model", "max_prompt_tokens", "min_pixels", "max_pixels",
               "history_scale")
# `backbone_config` (Alpamayo's VLM config source) is a location, never a model setting: always taken as given.


def _merge_setup(given: Mapping[str, Any], stored: Mapping[str, Any], source: str) -> Dict[str, Any]:
    """The checkpoint's setup, after checking that explicitly given constructor values agree with it."""
    defaults = {"backbone": TINY, "backbone_dtype": None, "model": {}, "max_prompt_tokens": None,
                "min_pixels": None, "max_pixels": None, "history_scale": None}
    merged = dict(stored)
    merged["backbone_config"] = given.get("backbone_config")
    for key in _SETUP_KEYS:
        value = given.get(key)
        if value == defaults[key] or value is None:
            continue
        if key == "model":
            # a field the checkpoint predates (e.g. ego_status_input) reads as its default
            stored_model = DiffAdapterConfig.from_dict(stored.get("model", {})).to_dict()
            conflicts = {k: (v, stored_model.get(k)) for k, v in value.items() if stored_model.get(k) != v}
            if conflicts:
                raise CheckpointError(f"{source}: model settings {conflicts} (given, checkpoint) contradict the "
                                      f"checkpoint; leave them out to use the checkpoint's")
            continue
        if key == "backbone":
            if stored.get("backbone") == TINY:
                raise CheckpointError(f"{source} was trained on the tiny backbone, not {value!r}")
            merged[key] = value  # the same weights at another path; the backbone fingerprint is checked on load
            continue
        if key in ("backbone_dtype",):
            merged[key] = value  # a dtype change (e.g. bf16 inference of an fp32-trained head) is allowed
            continue
        if stored.get(key) != value:
            raise CheckpointError(f"{source}: {key}={value!r} contradicts the checkpoint's {stored.get(key)!r}")
    return merged


def _build_model(setup: Mapping[str, Any]) -> Any:
    from .backbone import QwenVLBackbone, load_backbone
    from .model import DiffAdapterVLA

    config = DiffAdapterConfig.from_dict({**setup["model"], "dtype": setup["backbone_dtype"]})
    if setup["backbone"] == TINY:
        from .backbone.tiny import build_tiny_backbone

        vlm, processor = build_tiny_backbone(int(setup["backbone_seed"]), num_layers=int(setup["backbone_layers"]),
                                             dtype=config.torch_dtype)
        backbone = QwenVLBackbone(vlm, processor)
    else:
        backbone = load_backbone(setup["backbone"], dtype=setup["backbone_dtype"], local_files_only=True,
                                 vlm_config=setup.get("backbone_config"))
    return DiffAdapterVLA(backbone, config)


def _apply_pixel_bounds(processor: Any, setup: Mapping[str, Any]) -> None:
    size = dict(processor.image_processor.size)
    if setup.get("min_pixels") is not None:
        size["shortest_edge"] = int(setup["min_pixels"])
    if setup.get("max_pixels") is not None:
        size["longest_edge"] = int(setup["max_pixels"])
    processor.image_processor.size = size
