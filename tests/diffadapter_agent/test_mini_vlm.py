"""The shipped pretrained mini driving-VLM: its checksum, the real loading path, the pretraining command's
reproducibility against the shipped run's logged losses, and the demo's agents reproducible from a seed."""
from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pytest
import torch

from diffadapter_agent.pretrain import SHIPPED_DIR, shipped_model_dir
from diffadapter_agent.model.checkpoint import directory_checksum
from world_fixtures import small_synth_world  # noqa: F401 (the shared fixture)

SHIPPED_LOSSES = SHIPPED_DIR.parent / "mini_vlm_losses.jsonl"
SHIPPED_SHA = SHIPPED_DIR.parent / "mini_vlm.sha256"
SHIPPED_CONFIG = SHIPPED_DIR.parent / "mini_vlm_pretrain_config.json"
REPLAYED_STEPS = 2


def test_shipped_model_matches_its_checksum_and_loads_like_cosmos():
    from diffadapter_agent.model.backbone import load_backbone

    directory = shipped_model_dir()
    assert directory_checksum(directory) == SHIPPED_SHA.read_text().split()[0]
    size = sum(p.stat().st_size for p in directory.rglob("*") if p.is_file())
    assert size < 20e6
    backbone = load_backbone(str(directory), dtype="float32", local_files_only=True)
    assert backbone.num_layers >= 6
    assert backbone.processor is not None and not any(p.requires_grad for p in backbone.parameters())


class _DrawnRecords(Sequence):
    """A record list of the shipped run's length that holds only the records its replayed steps drew: any
    other index raises KeyError, so the replay cannot silently train on something else."""

    def __init__(self, length: int, by_index: dict):
        self._length, self._by_index = length, by_index

    def __len__(self) -> int:
        return self._length

    def __getitem__(self, index):
        return self._by_index[int(index)]


@pytest.mark.slow
def test_pretraining_replays_the_shipped_runs_first_losses(tmp_path):
    """The shipped run's first steps come back from its seeds. Only the logs those steps drew are written
    (`WorldConfig.only_logs`: every log is planned, so a written log is byte for byte the whole world's), their
    QA records are rebuilt from the world's ground truth, and the trainer runs with the shipped settings over a
    record list of the shipped length: the batch draw must name the logged scenes, and the losses must match."""
    from navsim_bridge.synth import write_world

    from diffadapter_agent.pretrain.cli import pretrain_world_config
    from diffadapter_agent.pretrain.data import scene_records
    from diffadapter_agent.pretrain.model import MiniVLMConfig
    from diffadapter_agent.pretrain.trainer import PretrainConfig, batch_indices, pretrain

    shipped = json.loads(SHIPPED_CONFIG.read_text())
    rows = [json.loads(x) for x in SHIPPED_LOSSES.read_text().splitlines()][:REPLAYED_STEPS]
    settings = dict(shipped["pretrain"], steps=REPLAYED_STEPS, save_every=REPLAYED_STEPS)
    cfg = PretrainConfig(**settings)
    assert REPLAYED_STEPS <= cfg.warmup_steps  # warm-up learning rates do not depend on the step budget
    model_cfg = MiniVLMConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in shipped["model"].items()})
    world = shipped["world"]
    logs = sorted({scene.split("/")[0] for row in rows for scene in row["scenes"]})
    indices = sorted({int(name.split("-")[2]) for name in logs})  # synth-<seed>-<index>-<layout>
    root = tmp_path / "world"
    assert (world["signals"], model_cfg.questions) == ("clearance", "slots")  # the shipped run's world and QA
    manifest = write_world(root, pretrain_world_config(world["seed"], world["scenes"], workers=2,
                                                       only_logs=indices, signals=world["signals"]))
    assert sorted(entry["log_name"] for entry in manifest["logs"]) == logs
    records = {f"{rec['log_name']}/{rec['token']}": rec
               for rec in scene_records(str(root), "navtrain", model_cfg.questions)}
    by_index = {}
    for row in rows:
        drawn = batch_indices(cfg.seed, row["step"], shipped["records"], cfg.batch_size)
        for index, scene in zip(drawn, row["scenes"], strict=True):
            by_index[int(index)] = records[scene]
    pretrain(_DrawnRecords(shipped["records"], by_index), tmp_path / "train", cfg, model_cfg, progress=False)
    ours = [json.loads(x) for x in (tmp_path / "train" / "losses.jsonl").read_text().splitlines()]
    assert [r["step"] for r in ours] == [r["step"] for r in rows] == list(range(REPLAYED_STEPS))
    for a, b in zip(ours, rows):
        assert a["scenes"] == b["scenes"]
        assert a["lr"] == pytest.approx(b["lr"])
        assert a["loss"] == pytest.approx(b["loss"], abs=1e-4)


@pytest.mark.slow
def test_demo_agents_on_the_mini_vlm_are_reproducible_from_the_seed(small_synth_world, tmp_path):
    from safetensors.torch import load_file

    from diffadapter_agent.demo import DemoConfig, train_agent_stage

    cfg = DemoConfig(out=str(tmp_path), backbone="mini", train_steps=3, batch_size=4, warmup_steps=1, progress=False)
    runs = [train_agent_stage(cfg, small_synth_world, tmp_path / name / "runs" / "agent") for name in ("a", "b")]
    other = train_agent_stage(DemoConfig(out=str(tmp_path), backbone="mini", train_steps=3, batch_size=4,
                                         warmup_steps=1, seed=1,
                                         progress=False), small_synth_world, tmp_path / "c" / "runs" / "agent")

    def weights(run: Path) -> dict:
        files = sorted(run.rglob("*.safetensors"))
        assert files, f"no weights below {run}"
        return load_file(str(files[-1]))

    a, b, c = weights(runs[0]), weights(runs[1]), weights(other)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


@pytest.mark.slow
def test_demo_trains_the_agent_and_the_final_cache_baseline_side_by_side(small_synth_world, tmp_path):
    """On a pretrained backbone with two workers the demo trains both DiffAdapter runs in two processes; each
    lands in its own folder with its own interface, the scoring caches are built beside them, and a rerun finds
    them finished and keeps them."""
    from safetensors.torch import load_file

    from diffadapter_agent.demo import DemoConfig, train_agents_stage

    cfg = DemoConfig(out=str(tmp_path), backbone="mini", train_steps=2, batch_size=4, warmup_steps=1, workers=2,
                     progress=False)
    runs = train_agents_stage(cfg, small_synth_world, tmp_path)
    assert set(runs) == {"diffadapter", "final_cache"}
    interfaces = {name: json.loads(sorted(run.rglob("config.json"))[-1].read_text())["config"]["model"]["interface"]
                  for name, run in runs.items()}
    assert interfaces == {"diffadapter": "inside", "final_cache": "final_only"}
    for split in ("navtrain", "navtest"):  # built by the freed process, for DiffGRPO and the evaluation
        assert list((tmp_path / "metric_cache" / split).glob("*.jsonl.gz")), split

    def weights(run: Path) -> dict:
        return load_file(str(sorted(run.rglob("*.safetensors"))[-1]))

    before = {name: weights(run) for name, run in runs.items()}
    assert train_agents_stage(cfg, small_synth_world, tmp_path) == runs
    for name, run in runs.items():
        after = weights(run)
        assert after.keys() == before[name].keys() and all(torch.equal(after[k], before[name][k]) for k in after)


def test_a_failing_side_by_side_training_is_an_error_of_the_demo(small_synth_world, tmp_path):
    from diffadapter_agent.demo import DemoConfig, train_agents_stage

    cfg = DemoConfig(out=str(tmp_path), backbone=str(tmp_path / "no-such-model"), train_steps=2, batch_size=4,
                     workers=2, progress=False)
    with pytest.raises((OSError, ValueError)):
        train_agents_stage(cfg, small_synth_world, tmp_path)


@pytest.mark.slow
def test_demo_with_rft_fine_tunes_the_agent_and_scores_it_as_one_more_row(small_synth_world, tmp_path, capsys):
    """`diffadapter-demo`'s stage 3: DiffGRPO from the agent's SFT checkpoint with the study's recipe, the RFT agent
    evaluated and compared with the MLP like the SFT agent; a finished DiffGRPO run is kept, and DiffGRPO run again
    from the same SFT checkpoint gives the same weights."""
    import shutil

    from safetensors.torch import load_file

    from diffadapter_agent.demo import DemoConfig, DiffGRPORecipe, rft_stage, run_demo

    out = tmp_path / "demo"
    shutil.copytree(small_synth_world, out / "data")
    cfg = DemoConfig(out=str(out), backbone="mini", train_steps=2, batch_size=4, warmup_steps=1, mlp_epochs=2,
                     plots=0, progress=False, rft=DiffGRPORecipe(steps=2, scenes_per_step=2, group_size=2))
    summaries = run_demo(cfg)
    printed = capsys.readouterr().out
    assert "3/5 DiffGRPO" in printed and "5/5 pdms-eval" in printed
    assert "DiffAdapterVLA (SFT + DiffGRPO) - ego-status MLP: PDMS" in printed
    assert {"DiffAdapterVLA (trained)", "DiffAdapterVLA (SFT + DiffGRPO)"} <= set(summaries)
    rft = out / "runs" / "diffadapter-rft"
    config = json.loads((rft / "rft_config.json").read_text())
    assert config["sft_checkpoint"] == str(out / "runs" / "diffadapter") and config["rft"]["seed"] == cfg.seed
    assert config["rft"]["max_steps"] == 2 and config["rft"]["grpo"]["group_size"] == 2
    assert json.loads((out / "demo_summary.json").read_text())["rft"]["steps"] == 2

    def weights(run: Path) -> dict:
        return load_file(str(sorted(run.rglob("*.safetensors"))[-1]))

    sft, tuned = weights(out / "runs" / "diffadapter"), weights(rft)
    assert any(not torch.equal(sft[k], tuned[k]) for k in sft if k in tuned)  # DiffGRPO moved the weights
    finished = rft_stage(cfg, out / "data", out, out / "runs" / "diffadapter")  # a finished run is kept
    assert finished.parent.parent == rft and all(torch.equal(weights(rft)[k], tuned[k]) for k in tuned)
    shutil.move(rft, tmp_path / "first-rft")  # DiffGRPO again from the same SFT checkpoint: the same weights
    rft_stage(cfg, out / "data", out, out / "runs" / "diffadapter")
    again = weights(rft)
    assert again.keys() == tuned.keys() and all(torch.equal(again[k], tuned[k]) for k in tuned)
