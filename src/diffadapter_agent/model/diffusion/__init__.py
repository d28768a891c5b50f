"""Trajectory diffusion: the DDPM schedule, reduced-step samplers and pose normalisation (network-agnostic)."""

from .normalization import NORMALIZER_FILENAME, PoseNormalizer, fit_pose_normalizer
from .samplers import (
    Chain,
    EpsFn,
    SampleResult,
    SamplerConfig,
    StochasticSamplerConfig,
    chain_log_prob,
    gaussian_log_density,
    sample,
    sample_chain,
    step_stds,
)
from .schedule import (
    CLEAN_TIMESTEP,
    NoiseSchedule,
    NoiseScheduleConfig,
    denoising_loss,
    sampling_timesteps,
)

__all__ = [
    "CLEAN_TIMESTEP",
    "Chain",
    "EpsFn",
    "NORMALIZER_FILENAME",
    "NoiseSchedule",
    "NoiseScheduleConfig",
    "PoseNormalizer",
    "SampleResult",
    "SamplerConfig",
    "StochasticSamplerConfig",
    "chain_log_prob",
    "denoising_loss",
    "fit_pose_normalizer",
    "gaussian_log_density",
    "sample",
    "sample_chain",
    "sampling_timesteps",
    "step_stds",
]
