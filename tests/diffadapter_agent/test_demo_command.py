"""docs/demo.md's `diffadapter-train` command line is the demo's own training config (it had drifted once: the
docs still said K = 2 after the demo moved to K = 3 and the slot readout)."""
from __future__ import annotations

import shlex
from dataclasses import asdict
from pathlib import Path

from diffadapter_agent import demo
from diffadapter_agent.model.config import DiffAdapterConfig
from diffadapter_agent.pretrain import shipped_model_dir
from diffadapter_agent.training import sft_cli

DOC = Path(__file__).resolve().parents[2] / "docs" / "demo.md"


def _documented_argv() -> list:
    text = DOC.read_text()
    start = text.index("diffadapter-train --data-root")
    command = text[start:text.index("\n```", start)].split("\npdms-eval")[0]
    return shlex.split(command.replace("\\\n", " ").replace('"$MINI"', str(shipped_model_dir())))[1:]


def _normalised(cfg) -> dict:
    fields = asdict(cfg)
    agent = dict(fields.pop("agent"))
    agent["model"] = asdict(DiffAdapterConfig(**agent["model"]))  # defaults spelled out or not: the same model
    return {**fields, "agent": agent}


def test_the_documented_training_command_is_the_demos_config(monkeypatch):
    made = {}

    class Result:
        history, steps, checkpoint, curve, seconds = [], 0, "checkpoint", None, 0.0

    def capture(name):
        def train(cfg):
            made[name] = cfg
            return Result()
        return train

    monkeypatch.setattr(sft_cli, "train", capture("command"))
    monkeypatch.setattr(demo, "train", capture("demo"))
    assert sft_cli.main(_documented_argv()) == 0
    run = Path("diffadapter-demo/runs/diffadapter")
    demo.train_agent_stage(demo.DemoConfig(), Path("diffadapter-demo/data"), run)
    documented, ours = _normalised(made["command"]), _normalised(made["demo"])
    assert documented == ours


def test_the_demo_runs_one_epoch_of_diffgrpo_unless_told_otherwise(monkeypatch):
    made = []
    monkeypatch.setattr(demo, "run_demo", made.append)
    for argv in ([], ["--no-rft"], ["--rft-epochs", "2"], ["--rft-steps", "7"]):
        assert demo.main(["--out", "unused", *argv]) == 0
    default, off, two, capped = (cfg.rft for cfg in made)
    assert default == demo.DiffGRPORecipe(epochs=1) and off is None
    assert two == demo.DiffGRPORecipe(epochs=2)  # the trend study's DiffGRPO run (its class defaults)
    assert capped == demo.DiffGRPORecipe(epochs=1, steps=7)
    flags = default.cli_flags(seed=0)
    assert flags[flags.index("--epochs") + 1] == "1" and "--max-steps" not in flags
