"""`FeatureProcessor`: NAVSIM agent inputs -> the agent's per-scene feature tensors -> the model's `ConditionFeatures`.

The one home of the agent's features: the prompt (through `backbone.prompt`), the fixed-length padding, the
collate, the lossless uint8 pixel codec, the fingerprint that ties a feature cache to its settings, and the
per-scene seeds of the sampling noise.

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

Sampling noise is deterministic per scene: the initial noise of a scene is drawn from a generator seeded by the
agent's seed and a hash of the scene's integer features (prompt token ids, image grid, uint8 pixel codes; see
`scene_noise_seed`), so a scene gets the same trajectory alone, in any batch, in any worker, and under NAVSIM's
runner as under `pdms-eval`; float noise in the poses cannot pick another draw.
"""
from __future__ import annotations

import hashlib
import json
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from diffadapter_agent.agent.navsim_compat import AbstractFeatureBuilder
from diffadapter_agent.model.backbone.prompt import (ConditionFeatures, EgoStatusSample, PlanningSample,
                                                     build_features, has_scene_slots, prompt_text,
                                                     sample_from_agent_input)

CONCATENATED_KEYS = ("pixel_values", "pixel_values_u8", "image_grid_thw")  # joined along patches / images
CAMERAS = ("CAM_F0",)  # the features read the front camera ...
CAMERA_FRAMES = (3,)  # ... of the current frame (history index 3)


class FeatureProcessor:
    """Builds, batches and reads the agent's features for one backbone processor and one setting of the bounds.

    Args:
        processor: the backbone's (image-only) Qwen3-VL processor; `min_pixels` / `max_pixels` set its image-size
            bounds [pixels] (None keeps the backbone's).
        backbone: the `QwenVLBackbone` whose `rope_index` gives the M-RoPE positions.
        max_prompt_tokens: fixed feature length (prompts are left-padded to it; longer ones are an error).
        history_length: T, ego states given to the history encoder.
        history_scale: factor on the history x, y [m] as the history encoder reads them.
        backbone_kind: "tiny" or "qwen3-vl" (part of the fingerprint).
    """

    def __init__(self, processor: Any, backbone: Any, *, max_prompt_tokens: int, history_length: int,
                 history_scale: float = 1.0, min_pixels: Optional[int] = None, max_pixels: Optional[int] = None,
                 backbone_kind: str = "qwen3-vl") -> None:
        self.processor = processor
        self.backbone = backbone
        self.max_prompt_tokens = int(max_prompt_tokens)
        self.history_length = int(history_length)
        self.history_scale = float(history_scale)
        self.backbone_kind = backbone_kind
        self.scene_slots = has_scene_slots(processor.tokenizer)  # the prompt ends with the slot line
        size = dict(processor.image_processor.size)
        if min_pixels is not None:
            size["shortest_edge"] = int(min_pixels)
        if max_pixels is not None:
            size["longest_edge"] = int(max_pixels)
        processor.image_processor.size = size

    @property
    def image_processor(self) -> Any:
        return self.processor.image_processor

    def camera_request(self) -> Tuple[Tuple[str, ...], Tuple[int, ...]]:
        """(camera names, history frame indices) the features need: CAM_F0 of the current frame."""
        return CAMERAS, CAMERA_FRAMES

    # ----------------------------------------------------------------------------------------- one scene

    def build(self, agent_input: Any) -> Dict[str, torch.Tensor]:
        """One scene's feature tensors (CPU, unbatched); see the module docstring."""
        cond = build_features([sample_from_agent_input(agent_input)], self.processor, self.backbone,
                              history_length=self.history_length, slots=self.scene_slots)
        length, limit = int(cond.input_ids.shape[1]), self.max_prompt_tokens
        if length > limit:
            raise ValueError(f"prompt has {length} tokens, more than max_prompt_tokens={limit}; raise "
                             f"max_prompt_tokens or lower max_pixels")
        pad = limit - length
        pad_id = int(self.processor.tokenizer.pad_token_id)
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
        out.update(encode_pixels(cond.pixel_values, self.image_processor))
        return out

    # ---------------------------------------------------------------------------------------------- batch

    @staticmethod
    def collate(items: Sequence[Mapping[str, torch.Tensor]]) -> Dict[str, torch.Tensor]:
        """Batch per-scene features: fixed-size tensors are stacked, image patches concatenated."""
        if not items:
            raise ValueError("collate needs at least one item")
        return {key: (torch.cat if key in CONCATENATED_KEYS else torch.stack)([item[key] for item in items])
                for key in items[0]}

    def condition_features(self, batch: Mapping[str, torch.Tensor], *, pixels: bool = True) -> ConditionFeatures:
        """Collated (or NAVSIM-default-collated) features -> the model's `ConditionFeatures`, trimmed.

        `pixels=False` leaves `pixel_values` out (None): enough for the history encoder, no decoding.
        """
        mask = batch["attention_mask"]
        if mask.dim() != 2:
            raise ValueError(f"attention_mask must be batched (B, L), got shape {tuple(mask.shape)}")
        keep = mask.bool().any(dim=0)
        first = int(torch.nonzero(keep)[0]) if keep.any() else 0
        trim = slice(first, mask.shape[1])
        values = None
        if pixels:
            if "pixel_values_u8" in batch:
                values = decode_pixels(batch["pixel_values_u8"], self.image_processor)
            else:
                values = batch["pixel_values"].float()
            if values.dim() == 3:  # stacked by a default collate: (B, P, D)
                values = values.reshape(-1, values.shape[-1])
        status = batch.get("ego_status")  # None when the features predate it
        return ConditionFeatures(
            input_ids=batch["input_ids"][:, trim], attention_mask=batch["attention_mask"][:, trim],
            mm_token_type_ids=batch["mm_token_type_ids"][:, trim], pixel_values=values,
            image_grid_thw=batch["image_grid_thw"].reshape(-1, 3),
            position_ids=batch["position_ids"][:, :, trim].permute(1, 0, 2).contiguous(),
            history_poses=self._history_poses(batch), history_valid=batch["history_valid"].bool(),
            ego_status=None if status is None else status.double())

    def _history_poses(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(B, T, 3) history poses as the history encoder reads them: x, y scaled by `history_scale`."""
        poses = batch["history_poses"].double()
        if self.history_scale == 1.0:
            return poses
        return torch.cat([poses[..., :2] * self.history_scale, poses[..., 2:]], dim=-1)

    # ----------------------------------------------------------------------------------------- fingerprint

    def info(self) -> Dict[str, Any]:
        """Everything that shapes the features (stored beside a feature cache)."""
        ip = self.image_processor
        return {"backbone": self.backbone_kind, "max_prompt_tokens": self.max_prompt_tokens,
                "history_length": self.history_length, "ego_status": "v2,a2,cmd4",
                "vocab": len(self.processor.tokenizer), "image_size": dict(ip.size), "patch_size": ip.patch_size,
                "merge_size": ip.merge_size, "image_mean": list(ip.image_mean), "image_std": list(ip.image_std),
                "prompt": _prompt_probe(self.scene_slots)}

    def fingerprint(self) -> str:
        """A short hash of `info()` (a stale feature cache is refused)."""
        text = json.dumps(self.info(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


class DiffAdapterFeatureBuilder(AbstractFeatureBuilder):
    """NAVSIM's feature builder over a `FeatureProcessor`: AgentInput -> the per-scene feature tensors."""

    def __init__(self, processor: FeatureProcessor):
        self._processor = processor

    def get_unique_name(self) -> str:
        return "diffadapter_features"

    def compute_features(self, agent_input: Any) -> Dict[str, torch.Tensor]:
        return self._processor.build(agent_input)


# ------------------------------------------------------------------------------------------------ pixel codec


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


# ------------------------------------------------------------------------------------------------ noise seeds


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


def initial_noise(features: Mapping[str, torch.Tensor], base_seed: int, shape: Tuple[int, int]) -> torch.Tensor:
    """(B, *shape) float64 standard normal noise, one generator per scene, seeded by `scene_noise_seed`."""
    noise = []
    for seed in scene_noise_seeds(features, base_seed):
        gen = torch.Generator().manual_seed(seed)
        noise.append(torch.randn(shape, generator=gen, dtype=torch.float64))
    return torch.stack(noise)


# ------------------------------------------------------------------------------------------------ helpers


def _left_pad(x: torch.Tensor, pad: int, value: int) -> torch.Tensor:
    """Pad the last dimension of `x` on the left by `pad` entries of `value`."""
    if pad == 0:
        return x.to(torch.int64).contiguous()
    shape = (*x.shape[:-1], pad)
    return torch.cat([torch.full(shape, value, dtype=torch.int64), x.to(torch.int64)], dim=-1)


def _prompt_probe(slots: bool = False) -> str:
    """Hash of the prompt text of a fixed sample: changes whenever the prompt template changes."""
    status = EgoStatusSample(np.array([-1.0, 0.5, 0.1]), np.array([5.0, 0.0]), np.array([0.1, 0.0]))
    probe = PlanningSample(np.zeros((8, 8, 3), np.uint8), np.array([0, 1, 0, 0]), (status,) * 4)
    return hashlib.sha256(prompt_text(probe, slots).encode()).hexdigest()[:12]
