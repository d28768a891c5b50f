"""DiffAdapterVLA: trajectory diffusion inside the frozen late layers of a driving VLM (Qwen3-VL).

The main names are imported lazily, so `import diffadapter_agent.model.diffusion` does not pull in transformers:

    from diffadapter_agent import DiffAdapterConfig, DiffAdapterVLA, load_backbone, build_features
"""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DiffAdapterConfig": "diffadapter_agent.model.config",
    "DiffAdapterVLA": "diffadapter_agent.model.vla",
    "ConditionCache": "diffadapter_agent.model.vla",
    "AdapterDiagnostics": "diffadapter_agent.diagnostics",
    "QwenVLBackbone": "diffadapter_agent.model.backbone.wrapper",
    "load_backbone": "diffadapter_agent.model.backbone.wrapper",
    "ConditionFeatures": "diffadapter_agent.model.backbone.prompt",
    "PlanningSample": "diffadapter_agent.model.backbone.prompt",
    "build_features": "diffadapter_agent.model.backbone.prompt",
    "sample_from_agent_input": "diffadapter_agent.model.backbone.prompt",
    "build_tiny_backbone": "diffadapter_agent.model.backbone.tiny",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'diffadapter_agent' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
