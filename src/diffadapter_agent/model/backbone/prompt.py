"""Prompt and condition features from agent inputs (paper: front camera, route information, 4 ego states).

The planner reads, per scene, a `PlanningSample`: the CAM_F0 image (H, W, 3) uint8, the navigation command
one-hot (4,) = [left, straight, right, unknown] and 4 ego statuses (oldest first, index -1 = now), each with
pose (x [m], y [m], heading [rad]) in the current ego frame, velocity (2,) [m/s] and acceleration (2,)
[m/s^2]. `sample_from_agent_input` converts any object shaped like NAVSIM's `AgentInput` (duck typing:
``cameras[-1].cam_f0.image``, ``ego_statuses[i].ego_pose / ego_velocity / ego_acceleration / driving_command``).

The prompt is Qwen chat markup written out directly (identical for the tiny tokenizer and the real one)::

    <|im_start|>system
    You are a driving assistant that plans safe and accurate trajectories.<|im_end|>
    <|im_start|>user
    Front camera: <|vision_start|><|image_pad|><|vision_end|>
    Navigation command: turn left.
    Ego history in the current ego frame (x, y in m, heading in rad), oldest first:
    t-1.5 s: (-6.12, 0.04, 0.01); t-1.0 s: (...); t-0.5 s: (...); t+0.0 s: (0.00, 0.00, 0.00).
    Current velocity (8.25, -0.10) m/s, acceleration (0.31, 0.02) m/s^2.
    Plan the ego trajectory for the next 4 seconds.<|im_end|>
    <|im_start|>assistant

A backbone whose tokenizer holds the scene-slot tokens (`SLOT_TOKENS`: the mini driving-VLM pretrained with
``--questions slots``) gets one more line at the end of the user turn, ``Scene: <|slot_0|>...<|slot_11|>``: fixed
text, the same for every scene, at whose positions that VLM was taught to state the road ahead and the lead
vehicle (docs/mini-vlm.md, "Scene slots"); any other tokenizer (Cosmos-Reason2-8B's) gets the prompt above.

The processor expands `<|image_pad|>` to the image's token count. `build_features` pads a batch (left or right),
returns the validity mask, and computes explicit M-RoPE positions with the backbone's stock `get_rope_index`
(never the stateful `rope_deltas`).
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any, Optional, Sequence, Tuple

import numpy as np
import torch

from diffadapter_agent.model.backbone.slots import SLOT_TOKENS, has_scene_slots
from pdms.se2 import global_to_local

COMMANDS = ("turn left", "go straight", "turn right", "unknown")
HISTORY_DT = 0.5  # [s] NAVSIM history spacing (2 Hz)
SYSTEM_PROMPT = "You are a driving assistant that plans safe and accurate trajectories."
IMAGE_PLACEHOLDER = "<|vision_start|><|image_pad|><|vision_end|>"
SLOT_LINE = "Scene: " + "".join(SLOT_TOKENS)


@dataclass(frozen=True)
class EgoStatusSample:
    pose: np.ndarray  # (3,) x [m], y [m], heading [rad] in the current ego frame
    velocity: np.ndarray  # (2,) [m/s]
    acceleration: np.ndarray  # (2,) [m/s^2]


@dataclass(frozen=True)
class PlanningSample:
    image: np.ndarray  # (H, W, 3) uint8, CAM_F0 of the current frame
    command: np.ndarray  # (4,) one-hot [left, straight, right, unknown]
    statuses: Tuple[EgoStatusSample, ...]  # oldest first; index -1 = current frame

    def __post_init__(self) -> None:
        image = np.asarray(self.image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be an (H, W, 3) uint8 array, got shape {image.shape} dtype {image.dtype}")
        if np.asarray(self.command).shape != (4,):
            raise ValueError(f"command must be a (4,) one-hot, got shape {np.asarray(self.command).shape}")
        if len(self.statuses) < 1:
            raise ValueError("statuses must hold at least the current ego status")


def _vec(obj: Any, name: str, size: int) -> np.ndarray:
    value = np.asarray(getattr(obj, name), dtype=np.float64).reshape(-1)
    if value.shape != (size,):
        raise ValueError(f"ego status field {name!r} must have {size} values, got shape {value.shape}")
    return value


def sample_from_agent_input(agent_input: Any) -> PlanningSample:
    """A `PlanningSample` from an AgentInput-like object (NAVSIM field names).

    Poses flagged ``in_global_frame`` are moved into the current ego frame first.
    """
    try:
        statuses = list(agent_input.ego_statuses)
        image = agent_input.cameras[-1].cam_f0.image
    except (AttributeError, IndexError, TypeError) as exc:
        raise ValueError(f"agent input lacks ego_statuses / cameras[-1].cam_f0.image: {exc}") from exc
    if image is None:
        raise ValueError("agent input: cameras[-1].cam_f0.image is None (the CAM_F0 image was not loaded)")
    if not statuses:
        raise ValueError("agent input: ego_statuses is empty")
    poses = np.stack([_vec(s, "ego_pose", 3) for s in statuses])
    if getattr(statuses[-1], "in_global_frame", False):
        poses = global_to_local(poses, poses[-1])  # heading wrapped to [-pi, pi)
    ego = tuple(EgoStatusSample(pose, _vec(s, "ego_velocity", 2), _vec(s, "ego_acceleration", 2))
                for pose, s in zip(poses, statuses))
    return PlanningSample(image=np.asarray(image), command=_vec(statuses[-1], "driving_command", 4), statuses=ego)


def command_text(command: np.ndarray) -> str:
    """One-hot (4,) -> "turn left" | "go straight" | "turn right" | "unknown" (all-zero -> "unknown")."""
    command = np.asarray(command, dtype=np.float64)
    if not np.any(command > 0):
        return COMMANDS[3]
    return COMMANDS[int(np.argmax(command))]


def _fmt(values: np.ndarray) -> str:
    # round first and add 0.0 so that -0.001 and -0.0 print as 0.00
    return ", ".join(f"{round(float(v), 2) + 0.0:.2f}" if np.isfinite(v) else "n/a" for v in values)


def prompt_text(sample: PlanningSample, slots: bool = False) -> str:
    """The chat-markup prompt of one sample (see the module docstring); `slots` appends `SLOT_LINE`."""
    n = len(sample.statuses)
    history = "; ".join(f"t{-(n - 1 - i) * HISTORY_DT:+.1f} s: ({_fmt(s.pose)})" for i, s in enumerate(sample.statuses))
    now = sample.statuses[-1]
    user = (f"Front camera: {IMAGE_PLACEHOLDER}\n"
            f"Navigation command: {command_text(sample.command)}.\n"
            f"Ego history in the current ego frame (x, y in m, heading in rad), oldest first:\n{history}.\n"
            f"Current velocity ({_fmt(now.velocity)}) m/s, acceleration ({_fmt(now.acceleration)}) m/s^2.\n"
            "Plan the ego trajectory for the next 4 seconds.")
    if slots:
        user += "\n" + SLOT_LINE
    return (f"<|im_start|>system\n{SYSTEM_PROMPT}<|im_end|>\n"
            f"<|im_start|>user\n{user}<|im_end|>\n<|im_start|>assistant\n")


@dataclass(frozen=True)
class ConditionFeatures:
    """A padded batch of condition inputs. B scenes, L padded tokens, T history states."""

    input_ids: torch.Tensor  # (B, L) long
    attention_mask: torch.Tensor  # (B, L) long, 1 = valid token
    mm_token_type_ids: torch.Tensor  # (B, L) 0 text, 1 image
    pixel_values: Optional[torch.Tensor]  # (patches, C·T·P·P) float
    image_grid_thw: Optional[torch.Tensor]  # (images, 3) long
    position_ids: torch.Tensor  # (3, B, L) long, explicit M-RoPE positions (pads 0)
    history_poses: torch.Tensor  # (B, T, 3) float64, ego poses in the current ego frame
    history_valid: torch.Tensor  # (B, T) bool
    history_rho: Optional[torch.Tensor] = None  # (B,) valid-history statistic; None = fraction valid
    # (B, 8) float64 current velocity [m/s], acceleration [m/s^2], command one-hot; read only with ego_status_input
    ego_status: Optional[torch.Tensor] = None

    @property
    def batch_size(self) -> int:
        return int(self.input_ids.shape[0])

    def to(self, device: Any) -> "ConditionFeatures":
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        moved = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in moved.items()}
        return replace(self, **moved)


def history_arrays(samples: Sequence[PlanningSample], length: int) -> Tuple[np.ndarray, np.ndarray]:
    """(B, T, 3) poses and (B, T) validity, the last `length` statuses, front-padded as invalid if fewer.

    A status is invalid when its pose is not finite.
    """
    poses = np.zeros((len(samples), length, 3))
    valid = np.zeros((len(samples), length), dtype=bool)
    for b, sample in enumerate(samples):
        recent = sample.statuses[-length:]
        for i, status in enumerate(recent):
            t = length - len(recent) + i
            pose = np.asarray(status.pose, dtype=np.float64)
            valid[b, t] = bool(np.all(np.isfinite(pose)))
            poses[b, t] = pose if valid[b, t] else 0.0
    return poses, valid


def ego_status_array(samples: Sequence[PlanningSample]) -> np.ndarray:
    """(B, 8) current ego status per sample: velocity (2) [m/s], acceleration (2) [m/s^2], command one-hot (4)."""
    rows = [np.concatenate([np.asarray(s.statuses[-1].velocity, np.float64).reshape(2),
                            np.asarray(s.statuses[-1].acceleration, np.float64).reshape(2),
                            np.asarray(s.command, np.float64).reshape(4)]) for s in samples]
    return np.nan_to_num(np.stack(rows), nan=0.0, posinf=0.0, neginf=0.0)


def build_features(samples: Sequence[PlanningSample], processor: Any, backbone: Any, *,
                   padding_side: str = "left", history_length: int = 4,
                   slots: Optional[bool] = None) -> ConditionFeatures:
    """Tokenise, pad and position a batch of samples.

    Args:
        samples: the scenes, each a `PlanningSample` (use `sample_from_agent_input` for AgentInputs).
        processor: an (image-only) Qwen3-VL processor.
        backbone: the `QwenVLBackbone` whose `rope_index` gives the M-RoPE positions.
        padding_side: "left" or "right".
        history_length: T, statuses given to the history encoder.
        slots: end the prompts with the scene-slot line; None: when the processor's tokenizer has the slots.
    """
    if padding_side not in ("left", "right"):
        raise ValueError(f"padding_side ({padding_side!r}) must be 'left' or 'right'")
    if not samples:
        raise ValueError("build_features needs at least one sample")
    if slots is None:
        slots = has_scene_slots(processor.tokenizer)
    texts = [prompt_text(s, slots) for s in samples]
    images = [np.asarray(s.image) for s in samples]
    batch = processor(text=texts, images=images, padding=True, padding_side=padding_side, return_tensors="pt")
    positions = backbone.rope_index(batch["input_ids"], batch["mm_token_type_ids"], batch.get("image_grid_thw"),
                                    batch["attention_mask"])
    poses, valid = history_arrays(samples, history_length)
    return ConditionFeatures(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                             mm_token_type_ids=batch["mm_token_type_ids"], pixel_values=batch.get("pixel_values"),
                             image_grid_thw=batch.get("image_grid_thw"), position_ids=positions,
                             history_poses=torch.from_numpy(poses), history_valid=torch.from_numpy(valid),
                             ego_status=torch.from_numpy(ego_status_array(samples)))
