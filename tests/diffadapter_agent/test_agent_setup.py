"""AgentSetup: the agent's validated setup, the checkpoint's `config` (its keys are the on-disk contract)."""
import dataclasses

import pytest

from diffadapter_agent.agent.setup import AgentSetup
from diffadapter_agent.model.checkpoint import CheckpointError
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.model.diffusion import NoiseScheduleConfig, SamplerConfig

STORED_KEYS = {"backbone", "backbone_config", "backbone_dtype", "model", "history_scale", "max_prompt_tokens",
               "min_pixels", "max_pixels", "backbone_seed", "backbone_layers", "schedule", "sampler"}


def test_defaults_depend_on_the_backbone():
    tiny = AgentSetup.create()
    assert tiny.model == DiffAdapterConfig.tiny() and tiny.max_prompt_tokens == 512 and tiny.history_scale == 1.0
    big = AgentSetup.create("/models/Cosmos-Reason2-8B", backbone_dtype="bfloat16")
    assert big.model == DiffAdapterConfig(dtype="bfloat16") and big.max_prompt_tokens == 4096
    assert big.backbone_dtype == "bfloat16" and not big.tiny
    assert AgentSetup.create(model={"dtype": "float64"}).backbone_dtype == "float64"
    assert AgentSetup.create(sampler={"num_steps": 3}).sampler == SamplerConfig(num_steps=3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        tiny.max_prompt_tokens = 4


def test_to_dict_writes_the_checkpoint_keys_and_reads_back():
    setup = AgentSetup.create(model={"num_late_layers": 1}, history_scale=0.1, max_pixels=60000,
                              sampler={"method": "ddim"})
    stored = setup.to_dict()
    assert set(stored) == STORED_KEYS
    assert stored["schedule"] == {"num_train_steps": 100, "kind": "cosine"}
    assert stored["sampler"] == {"method": "ddim", "num_steps": 5, "spacing": "leading", "clip_x0": 1.0}
    assert stored["model"] == setup.model.to_dict() and stored["backbone_dtype"] == "float32"
    assert AgentSetup.from_checkpoint(stored) == setup
    linear = dataclasses.replace(setup, schedule=NoiseScheduleConfig(kind="linear", linear_beta_end=0.03))
    assert linear.to_dict()["schedule"] == {"num_train_steps": 100, "kind": "linear", "linear_beta_end": 0.03}
    assert AgentSetup.from_checkpoint(linear.to_dict()) == linear


def test_an_old_checkpoint_config_reads_with_defaults_and_an_unknown_key_is_refused():
    model = DiffAdapterConfig.tiny().to_dict()
    del model["ego_status_input"]  # a field added after the checkpoint was written
    old = {"backbone": "tiny", "backbone_dtype": "float32", "model": model, "max_prompt_tokens": 512,
           "min_pixels": None, "max_pixels": None}
    setup = AgentSetup.from_checkpoint(old, "runs/old")
    assert setup == AgentSetup.create()
    with pytest.raises(CheckpointError, match=r"runs/old: unknown setup key\(s\) \['nosuch'\]"):
        AgentSetup.from_checkpoint({**old, "nosuch": 1}, "runs/old")
    with pytest.raises(CheckpointError, match="runs/old: invalid setup.*max_prompt_tokens"):
        AgentSetup.from_checkpoint({**old, "max_prompt_tokens": -1}, "runs/old")


def test_values_given_beside_a_checkpoint_must_agree_with_it():
    stored = AgentSetup.create(history_scale=0.1).to_dict()
    assert AgentSetup.resolve(stored, "ckpt", history_scale=0.1, backbone_dtype="float64").backbone_dtype == "float64"
    assert AgentSetup.resolve(stored, "ckpt", backbone_config="/cfg").backbone_config == "/cfg"
    assert AgentSetup.resolve(stored, "ckpt", sampler={"num_steps": 2}).sampler.num_steps == 2
    with pytest.raises(CheckpointError, match="ckpt: history_scale=0.5 contradicts the checkpoint's 0.1"):
        AgentSetup.resolve(stored, "ckpt", history_scale=0.5)
    with pytest.raises(CheckpointError, match=r"model settings \{'adapter_dim': \(8, 32\)\}"):
        AgentSetup.resolve(stored, "ckpt", model={"adapter_dim": 8})
    with pytest.raises(CheckpointError, match="trained on the tiny backbone, not '/models/x'"):
        AgentSetup.resolve(stored, "ckpt", backbone="/models/x")
    setup = AgentSetup.from_checkpoint(stored)
    setup.check_checkpoint(stored, "ckpt")
    with pytest.raises(CheckpointError, match="history_scale=1.0 contradicts"):
        AgentSetup.create().check_checkpoint(stored, "ckpt")


@pytest.mark.parametrize("kwargs, message", [
    (dict(max_prompt_tokens=0), "max_prompt_tokens must be an integer >= 1"),
    (dict(max_prompt_tokens=12.5), "max_prompt_tokens must be an integer"),
    (dict(history_scale=-1.0), "history_scale must be a positive number"),
    (dict(history_scale=float("nan")), "history_scale must be a positive number"),
    (dict(min_pixels=100, max_pixels=10), "min_pixels=100 exceeds max_pixels=10"),
    (dict(backbone=""), "backbone must be"),
    (dict(model={"nosuch": 1}), r"unknown DiffAdapterConfig field\(s\): \['nosuch'\]"),
])
def test_bad_values_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AgentSetup.create(**kwargs)
