"""`DiffAdapterAgent`: DiffAdapterVLA as a NAVSIM agent (and, without NAVSIM, as a standalone planner).

Interface (NAVSIM's `AbstractAgent`, `navsim/agents/abstract_agent.py`): `name`, `initialize`,
`get_sensor_config` (CAM_F0 of the current frame; ego statuses always come with the input),
`get_feature_builders` / `get_target_builders`, `forward` -> {"trajectory": [B, 8, 3]}, `compute_loss`,
`get_optimizers`, `get_training_callbacks`, `compute_trajectory`. Plus what `pdms-eval` and `diffadapter-train`
use: `compute_trajectories` (batched, device-safe), `build_features`, `collate`, `denoising_loss`,
`sample_batch`, `save_checkpoint`, `load_weights`.

The agent is a thin adapter: its setup is an `AgentSetup` (`agent.setup`), its features come from a
`FeatureProcessor` (`agent.processor`: prompt, padding, pixel codec, fingerprint, noise seeds; the feature layout
is documented there), and sampling and the loss are the model layer's `DiffusionPlanner` (`agent.planner`).

Training in NAVSIM's Lightning module: `forward` receives only the features, but the DDPM objective needs the
targets. So in training mode `forward` returns an empty dict and `compute_loss` runs the whole objective
(condition under no_grad, noised targets, eps prediction, MSE). In eval mode `forward` samples trajectories.

Sampling is deterministic per scene (`processor.scene_noise_seed`): a scene gets the same trajectory alone, in
any batch, in any worker, and under NAVSIM's runner as under `pdms-eval`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from diffadapter_agent.agent.navsim_compat import (AbstractAgent, AbstractFeatureBuilder, AbstractTargetBuilder,
                                                   SensorConfig, Trajectory, current_frame_sensor_config,
                                                   init_abstract_agent, make_trajectory)
from diffadapter_agent.agent.processor import DiffAdapterFeatureBuilder, FeatureProcessor, initial_noise
from diffadapter_agent.agent.setup import TINY, AgentSetup
from diffadapter_agent.agent.targets import TrajectoryTargetBuilder
from diffadapter_agent.training.distributed import check_device
from diffadapter_agent.model.backbone.prompt import ConditionFeatures
from diffadapter_agent.model.checkpoint import (Checkpoint, CheckpointError, backbone_fingerprint,
                                               check_backbone_fingerprint, check_state_dict, load_checkpoint,
                                               save_checkpoint)
from diffadapter_agent.model.diffusion import NoiseSchedule, PoseNormalizer
from diffadapter_agent.model.planner import DiffusionPlanner
from diffadapter_agent.model.vla import ConditionCache
from diffadapter_agent.training.optim import OptimConfig, build_optimizer, build_scheduler

CHECKPOINT_KIND = "diffadapter"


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
                 max_pixels: Optional[int] = None, normalization_path: Optional[str] = None, lr: float = 1e-5,
                 min_lr: float = 1e-6, warmup_steps: int = 500, total_steps: int = 10_000,
                 weight_decay: float = 1e-4) -> None:
        init_abstract_agent(self, requires_scene=False)
        self._checkpoint_path = checkpoint_path
        self._device = check_device(device)
        self._seed = int(seed)
        self._optim = OptimConfig(lr=lr, min_lr=min_lr, warmup_steps=warmup_steps, total_steps=total_steps,
                                  weight_decay=weight_decay)
        self._checkpoint: Optional[Checkpoint] = None
        if checkpoint_path is not None:
            self._checkpoint = load_checkpoint(checkpoint_path, expected_kind=CHECKPOINT_KIND)
        self.setup = AgentSetup.resolve(
            None if self._checkpoint is None else self._checkpoint.config,
            "" if self._checkpoint is None else str(self._checkpoint.path), sampler=sampler, backbone=backbone,
            backbone_config=backbone_config, backbone_dtype=backbone_dtype, model=model,
            history_scale=history_scale, max_prompt_tokens=max_prompt_tokens, min_pixels=min_pixels,
            max_pixels=max_pixels)
        self.model = self.setup.build_model()
        self.planner = DiffusionPlanner(self.model, NoiseSchedule(self.setup.schedule), self.setup.sampler,
                                        None if normalization_path is None else PoseNormalizer.load(normalization_path))
        self.processor = FeatureProcessor(
            self.model.backbone.processor, self.model.backbone, max_prompt_tokens=self.setup.max_prompt_tokens,
            history_length=self.model.config.history_length, history_scale=self.setup.history_scale,
            min_pixels=self.setup.min_pixels, max_pixels=self.setup.max_pixels,
            backbone_kind="tiny" if self.setup.tiny else "qwen3-vl")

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
        return [DiffAdapterFeatureBuilder(self.processor)]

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
        try:  # pytorch_lightning is optional (NAVSIM's trainer brings it)
            from diffadapter_agent.training.lightning_export import ExportCheckpointCallback
        except ImportError:  # no pytorch_lightning: nothing to register
            return []
        return [ExportCheckpointCallback(self)]

    def compute_trajectory(self, agent_input: Any) -> Trajectory:
        return make_trajectory(self.compute_trajectories([agent_input])[0])

    # ------------------------------------------------------------------ features, sampling, loss (delegated)

    def compute_trajectories(self, agent_inputs: Sequence[Any], scenes: Optional[Sequence[Any]] = None) -> np.ndarray:
        """(B, 8, 3) float32 poses for a list of agent inputs, on whatever device the model lives."""
        return self.sample_batch(self.collate([self.build_features(a) for a in agent_inputs])).float().cpu().numpy()

    def sample_batch(self, features: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Denoise trajectories for a batch of features; returns (B, 8, 3) poses on the CPU (float64)."""
        cfg = self.model.config
        noise = initial_noise(features, self._seed, (cfg.num_future_poses, cfg.pose_dim))
        return self.planner.sample(self.condition_features(features), noise)

    def denoising_loss(self, features: Mapping[str, torch.Tensor], target: torch.Tensor,
                       generator: Optional[torch.Generator] = None,
                       frozen: Optional[Sequence[ConditionCache]] = None) -> torch.Tensor:
        """The paper's L_denoise for a batch: target (B, 8, 3) poses -> MSE of the predicted noise.

        `frozen`: the scenes' `frozen_condition` parts, to skip the VLM forward (same result).
        """
        if frozen is not None:
            condition = self.model.stack_condition(frozen, self.processor.condition_features(features, pixels=False))
        else:
            condition = self.model.encode_condition(self.condition_features(features))
        return self.planner.loss(condition, target, generator)

    def frozen_condition(self, features: Mapping[str, torch.Tensor]) -> List[ConditionCache]:
        """Per-scene frozen condition parts (`DiffusionPlanner.frozen_condition`) of a feature batch."""
        return self.planner.frozen_condition(self.condition_features(features))

    def build_features(self, agent_input: Any) -> Dict[str, torch.Tensor]:
        """One scene's feature tensors (CPU, unbatched); see `agent.processor`."""
        return self.processor.build(agent_input)

    def collate(self, items: Sequence[Mapping[str, torch.Tensor]]) -> Dict[str, torch.Tensor]:
        return self.processor.collate(items)

    def condition_features(self, batch: Mapping[str, torch.Tensor]) -> ConditionFeatures:
        return self.processor.condition_features(batch)

    def camera_request(self) -> Tuple[Tuple[str, ...], Tuple[int, ...]]:
        return self.processor.camera_request()

    def feature_info(self) -> Dict[str, Any]:
        return self.processor.info()

    def feature_fingerprint(self) -> str:
        return self.processor.fingerprint()

    def trainable_parameters(self) -> List[torch.nn.Parameter]:
        return self.model.trainable_parameters()

    @property
    def schedule(self) -> NoiseSchedule:
        return self.planner.schedule

    @property
    def normalizer(self) -> Optional[PoseNormalizer]:
        return self.planner.normalizer

    @normalizer.setter
    def normalizer(self, value: Optional[PoseNormalizer]) -> None:
        self.planner.normalizer = value

    def set_normalizer(self, normalizer: PoseNormalizer) -> None:
        self.planner.normalizer = normalizer

    # ------------------------------------------------------------------------------------ checkpoints

    def save_checkpoint(self, path: str | Path, *, optimizer: Optional[torch.optim.Optimizer] = None,
                        trainer_state: Optional[Mapping[str, Any]] = None,
                        meta: Optional[Mapping[str, Any]] = None) -> Path:
        """Write the trainable weights, the setup and the normalisation (docs/checkpoint-format.md)."""
        normalizer = self.planner.require_normalizer()
        info = {"backbone_fingerprint": backbone_fingerprint(self.model.backbone),
                "trainable_parameters": self.model.num_trainable_parameters(), **dict(meta or {})}
        return save_checkpoint(path, self.model.trainable_state_dict(), kind=CHECKPOINT_KIND,
                               config=self.setup.to_dict(), normalization=normalizer.to_dict(), meta=info,
                               optimizer=optimizer, trainer_state=trainer_state)

    def load_weights(self, path: str | Path) -> None:
        """Load the trainable weights and normalisation of a checkpoint whose setup matches this agent's."""
        ckpt = load_checkpoint(path, expected_kind=CHECKPOINT_KIND)
        self.setup.check_checkpoint(ckpt.config, str(ckpt.path))
        self._load(ckpt)

    def _load(self, ckpt: Checkpoint) -> None:
        expected = self.model.trainable_state_dict()
        check_state_dict(expected, ckpt.tensors, str(ckpt.path / "model.safetensors"))
        check_backbone_fingerprint(ckpt, self.model.backbone, self.setup.backbone)
        self.model.load_trainable_state_dict({k: v.to(expected[k].dtype) for k, v in ckpt.tensors.items()})
        if ckpt.normalization is None:
            raise CheckpointError(f"{ckpt.path} has no normalization.json")
        self.planner.normalizer = PoseNormalizer.from_dict(ckpt.normalization, source=str(ckpt.path))
