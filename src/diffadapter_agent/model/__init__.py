"""The model layer: DiffAdapterVLA and everything it is built from, with no NAVSIM in sight.

    config.py      `DiffAdapterConfig` (what shapes the network) and dtype names
    vla.py         `DiffAdapterVLA` (frozen backbone + trainable heads): `encode_condition`, `predict_eps`;
                   `ConditionCache`, the per-scene-batch condition, with `stack` / `unbatch`
    planner.py     `DiffusionPlanner`: the network + noise schedule + sampler + pose normalisation, i.e.
                   batched sampling and the training loss on `ConditionFeatures`
    attention.py   the asymmetric joint mask
    checkpoint.py  the checkpoint directory format (docs/checkpoint-format.md), the backbone fingerprint
    params.py      parameter accounting (`python -m diffadapter_agent.model.params`)
    backbone/      the frozen Qwen3-VL (wrapper, tiny offline model, prompt -> `ConditionFeatures`)
    modules/       the trainable modules (trajectory embedding, history encoder, DiffAdapter, readout)
    diffusion/     noise schedule, samplers, pose normalisation

The main names are imported lazily, so `import diffadapter_agent.model.diffusion` does not pull in transformers.
"""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DiffAdapterConfig": "diffadapter_agent.model.config",
    "DiffAdapterVLA": "diffadapter_agent.model.vla",
    "ConditionCache": "diffadapter_agent.model.vla",
    "DiffusionPlanner": "diffadapter_agent.model.planner",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'diffadapter_agent.model' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
