"""`DiffusionPlanner`: DiffAdapterVLA with its noise schedule, sampler and pose normalisation.

What turns the network's eps prediction into trajectories and into a training signal, on `ConditionFeatures`
(the agent layer's processor builds them from NAVSIM inputs):

    planner = DiffusionPlanner(model, NoiseSchedule(NoiseScheduleConfig()), SamplerConfig(), normalizer)
    poses = planner.sample(features, noise)                       # (B, 8, 3) float64 poses, CPU
    loss = planner.loss(model.encode_condition(features), poses)  # the paper's L_denoise (MSE of eps)
    parts = planner.frozen_condition(features)                    # per-scene VLM condition, reusable

Poses are in the current rear-axle frame (x [m], y [m], heading [rad]); the network works on poses normalised
to [-1, 1] by `normalizer`, which the planner applies on the way in (loss) and out (sampling, clipped).
"""
from __future__ import annotations

from typing import List, Optional

import torch

from diffadapter_agent.model.backbone.prompt import ConditionFeatures
from diffadapter_agent.model.diffusion import NoiseSchedule, PoseNormalizer, SamplerConfig, denoising_loss, sample
from diffadapter_agent.model.vla import ConditionCache, DiffAdapterVLA


class DiffusionPlanner:
    """Batched sampling and the DDPM loss of one `DiffAdapterVLA` (see the module docstring).

    `normalizer` may be set later (a fresh model fits it on the training split); sampling and the loss need it.
    """

    def __init__(self, model: DiffAdapterVLA, schedule: NoiseSchedule, sampler: SamplerConfig,
                 normalizer: Optional[PoseNormalizer] = None) -> None:
        self.model = model
        self.schedule = schedule
        self.sampler = sampler
        self.normalizer = normalizer

    @property
    def device(self) -> torch.device:
        return self.model.backbone.text_model.embed_tokens.weight.device

    def require_normalizer(self) -> PoseNormalizer:
        if self.normalizer is None:
            raise ValueError("the agent has no pose normalisation: load a checkpoint (checkpoint_path=...) or call "
                             "set_normalizer() with statistics fitted on the training split")
        return self.normalizer

    @torch.no_grad()
    def sample(self, features: ConditionFeatures, noise: torch.Tensor) -> torch.Tensor:
        """Denoise `noise` (B, 8, 3) (the initial x_S, float64) for a batch; returns (B, 8, 3) poses on the CPU."""
        normalizer = self.require_normalizer()
        cache = self.model.prepare_adapter_memory(self.model.encode_condition(features))
        x_t = noise.to(self.device, self.model.config.trainable_torch_dtype)

        def eps_fn(x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            return self.model.predict_eps(cache, x, s).to(x.dtype)

        result = sample(eps_fn, self.schedule, x_t, self.sampler)
        return normalizer.unnormalize(result.trajectory.double().cpu(), clip=True)

    def loss(self, condition: ConditionCache, target: torch.Tensor,
             generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """The paper's L_denoise for a batch: target (B, 8, 3) poses -> MSE of the predicted noise.

        `condition`: `model.encode_condition(features)`, or `model.stack_condition(parts, features)` from
        `frozen_condition` parts (same value, no VLM forward). (t, eps) are drawn with `generator`.
        """
        normalizer = self.require_normalizer()
        dtype = self.model.config.trainable_torch_dtype
        x0 = normalizer.normalize(target.to(device=self.device, dtype=torch.float64)).to(dtype)
        x_t, t, eps = self.schedule.training_pair(x0, generator)
        return denoising_loss(self.model.predict_eps(condition, x_t, t).to(dtype), eps)

    @torch.no_grad()
    def frozen_condition(self, features: ConditionFeatures) -> List[ConditionCache]:
        """The frozen part of the condition (VLM keys/values/states) per scene, trimmed to its valid tokens, CPU.

        Deterministic (the VLM is frozen and in eval mode), so a trainer may compute it once per scene and reuse
        it every epoch (`diffadapter-train --memo-condition`) through `model.stack_condition`.
        """
        return self.model.encode_condition(features).unbatch()
