"""The shipped pretrained mini driving-VLM: its checksum, the real loading path, the pretraining command's
reproducibility against the shipped run's logged losses, and the demo's agents reproducible from a seed."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from diffadapter_agent.pretrain import SHIPPED_DIR, shipped_model_dir
from diffadapter_agent.pretrain.cli import directory_checksum

SHIPPED_LOSSES = SHIPPED_DIR.parent / "mini_vlm_losses.jsonl"
SHIPPED_SHA = SHIPPED_DIR.parent / "mini_vlm.sha256"


def test_shipped_model_matches_its_checksum_and_loads_like_cosmos():
    from diffadapter_agent.model.backbone import load_backbone

    directory = shipped_model_dir()
    assert directory_checksum(directory) == SHIPPED_SHA.read_text().split()[0]
    size = sum(p.stat().st_size for p in directory.rglob("*") if p.is_file())
    assert size < 20e6
    backbone = load_backbone(str(directory), dtype="float32", local_files_only=True)
    assert backbone.num_layers >= 6
    assert backbone.processor is not None and not any(p.requires_grad for p in backbone.parameters())


@pytest.mark.slow
def test_pretraining_command_reproduces_the_shipped_runs_first_losses(tmp_path):
    """The documented command (defaults: world seed 1000, seed 0), stopped after 2 steps, logs the shipped run's
    first two losses (the warm-up learning rate does not depend on the step budget). Writes the pretraining
    world (a few minutes)."""
    from diffadapter_agent.pretrain.cli import main

    assert main(["--out", str(tmp_path / "run"), "--steps", "2", "--no-progress", "--workers", "2"]) == 0
    ours = [json.loads(x) for x in (tmp_path / "run" / "train" / "losses.jsonl").read_text().splitlines()]
    shipped = [json.loads(x) for x in SHIPPED_LOSSES.read_text().splitlines()][:2]
    assert [r["step"] for r in ours] == [r["step"] for r in shipped] == [0, 1]
    for a, b in zip(ours, shipped):
        assert a["lr"] == pytest.approx(b["lr"])
        assert a["loss"] == pytest.approx(b["loss"], abs=1e-4)


@pytest.fixture(scope="module")
def demo_world(tmp_path_factory):
    from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

    root = tmp_path_factory.mktemp("demo_world")
    write_world(root, WorldConfig(n_scenes=14, seed=4, frames_per_log=20, frames=FrameOptions(160, 90)))
    return root


@pytest.mark.slow
def test_demo_agents_on_the_mini_vlm_are_reproducible_from_the_seed(demo_world, tmp_path):
    from safetensors.torch import load_file

    from diffadapter_agent.demo import DemoConfig, train_agent_stage

    cfg = DemoConfig(out=str(tmp_path), backbone="mini", train_steps=3, batch_size=4, warmup_steps=1, progress=False)
    runs = [train_agent_stage(cfg, demo_world, tmp_path / name / "runs" / "agent") for name in ("a", "b")]
    other = train_agent_stage(DemoConfig(out=str(tmp_path), backbone="mini", train_steps=3, batch_size=4,
                                         warmup_steps=1, seed=1,
                                         progress=False), demo_world, tmp_path / "c" / "runs" / "agent")

    def weights(run: Path) -> dict:
        files = sorted(run.rglob("*.safetensors"))
        assert files, f"no weights below {run}"
        return load_file(str(files[-1]))

    a, b, c = weights(runs[0]), weights(runs[1]), weights(other)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)
