"""The frozen Qwen3-VL backbone: wrapper and loading, the tiny offline model, prompts and condition features."""
from diffadapter_agent.model.backbone.prompt import (ConditionFeatures, EgoStatusSample, PlanningSample, build_features,
                                                     prompt_text, sample_from_agent_input)
from diffadapter_agent.model.backbone.wrapper import ConditionStream, QwenVLBackbone, load_backbone

__all__ = ["ConditionFeatures", "ConditionStream", "EgoStatusSample", "PlanningSample", "QwenVLBackbone",
           "build_features", "load_backbone", "prompt_text", "sample_from_agent_input"]
