"""The agent layer: DiffAdapterVLA and the reference agents behind NAVSIM's agent interface.

    diffadapter.py    `DiffAdapterAgent`, the NAVSIM adapter (interface methods, checkpoints) over the model layer
    setup.py          `AgentSetup`: the validated setup of an agent (backbone, model config, prompt/pixel bounds,
                      schedule, sampler), as constructor arguments and as a checkpoint's `config`
    processor.py      `FeatureProcessor`: AgentInput -> per-scene feature tensors -> `ConditionFeatures`
                      (prompt, padding, collate, uint8 pixel codec, feature fingerprint, per-scene noise seeds)
    feature_cache.py  the on-disk feature cache training reads
    targets.py        `TrajectoryTargetBuilder`, the one NAVSIM target builder (logged future poses)
    baselines.py      constant velocity, ego-status MLP, log replay, PDM-Closed
    navsim_compat.py  NAVSIM's base classes, or stand-ins when NAVSIM is not installed

`diffadapter_agent.agent:DiffAdapterAgent` (and the Hydra `_target_` `diffadapter_agent.agent.DiffAdapterAgent`)
resolve here. The agent is imported on first use: the baselines need neither transformers nor the model layer.
"""
from __future__ import annotations

from typing import Any

__all__ = ["DiffAdapterAgent"]


def __getattr__(name: str) -> Any:
    if name == "DiffAdapterAgent":  # lazily: transformers (the `model` extra) is needed only from here
        from diffadapter_agent.agent.diffadapter import DiffAdapterAgent

        return DiffAdapterAgent
    raise AttributeError(f"module 'diffadapter_agent.agent' has no attribute {name!r}")
