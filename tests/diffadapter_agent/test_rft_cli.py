"""`diffadapter-rft` on the tiny synthetic world: a short run changes only trainable weights; options; errors."""

from __future__ import annotations

import json

import pytest
import torch

from diffadapter_agent.training.rft_cli import build_parser, config_from_args, main


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny rendered world (small camera images) and an untrained agent checkpoint standing in for SFT."""
    from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

    from diffadapter_agent.agent import DiffAdapterAgent
    from diffadapter_agent.model.diffusion import fit_pose_normalizer

    root = tmp_path_factory.mktemp("rft-world")
    write_world(root / "world", WorldConfig(n_scenes=4, seed=0, frames_per_log=15, frames=FrameOptions(160, 90)))
    torch.manual_seed(0)
    agent = DiffAdapterAgent()
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # off the near-identity init so that every trainable branch carries gradient
        for p in agent.trainable_parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))
    targets = torch.cumsum(torch.tensor([[2.0, 0.0, 0.0]]).repeat(8, 1), dim=0)[None].repeat(16, 1, 1)
    agent.set_normalizer(fit_pose_normalizer(targets + 0.5 * torch.randn(16, 8, 3, generator=gen)))
    sft = agent.save_checkpoint(root / "sft")
    return root, sft, agent


def test_short_run_on_the_tiny_world_changes_only_trainable_weights(world, capsys):
    from safetensors.torch import load_file

    from diffadapter_agent.agent import DiffAdapterAgent

    root, sft, sft_agent = world
    out = root / "rft"
    rc = main(["--sft-checkpoint", str(sft), "--data-root", str(root / "world"), "--exp-root", str(root / "exp"),
               "--out", str(out), "--max-scenes", "2", "--scenes-per-step", "2", "--group-size", "3",
               "--max-steps", "1", "--lr", "1e-3", "--threads", "1", "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    assert "time per step: sampling" in capsys.readouterr().out

    ckpt = out / "checkpoints" / (out / "checkpoints" / "LATEST").read_text().strip()
    before = load_file(str(sft / "model.safetensors"))
    after = load_file(str(ckpt / "model.safetensors"))
    assert set(before) == set(after) and not any(k.startswith("backbone.") for k in after)
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and any(k.startswith("history_encoder.") for k in changed)  # g_t's graph reached backward
    header = json.loads((ckpt / "config.json").read_text())
    assert header["kind"] == json.loads((sft / "config.json").read_text())["kind"]
    assert header["meta"]["rft"]["step"] == 1 and header["meta"]["sft_checkpoint"] == str(sft)

    rft_agent = DiffAdapterAgent(checkpoint_path=str(ckpt))  # the agent loads RFT weights as-is (strictly)
    rft_agent.initialize()
    for (name, p), q in zip(rft_agent.model.backbone.named_parameters(), sft_agent.model.backbone.parameters()):
        assert torch.equal(p, q), name  # the frozen backbone is untouched (same seeded tiny VLM)
    steps = [json.loads(line) for line in (out / "rft_log.jsonl").read_text().splitlines()]
    assert len(steps) == 1 and steps[0]["kind"] == "step" and 0.0 <= steps[0]["reward_mean"] <= 1.0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["time_share"]) == {"sampling", "scoring", "backward"}
    assert (out / "rft_curves.png").exists()


def test_options_map_onto_the_configs():
    args = build_parser().parse_args(["--sft-checkpoint", "x", "--reward-weights", "10,5,2", "--bc-weight", "1.0",
                                      "--zero-variance", "keep", "--ref-form", "k3", "--group-size", "4",
                                      "--min-std", "0.05", "--epochs", "2"])
    cfg = config_from_args(args)
    assert cfg.reward.weights == (10.0, 5.0, 2.0)
    assert cfg.rft.anchors.bc_weight == 1.0 and cfg.rft.anchors.ref_form == "k3"
    assert cfg.rft.grpo.zero_variance == "keep" and cfg.rft.grpo.group_size == 4
    assert cfg.rft.sampler.min_std == 0.05 and cfg.rft.sampler.eta == 1.0 and cfg.rft.epochs == 2
    defaults = config_from_args(build_parser().parse_args(["--sft-checkpoint", "x"]))
    assert (defaults.rft.lr, defaults.rft.min_lr, defaults.rft.weight_decay) == (1e-5, 1e-6, 1e-4)
    assert defaults.rft.betas == (0.9, 0.95) and defaults.rft.grad_clip == 1.0 and defaults.rft.epochs == 10
    assert (defaults.rft.anchors.bc_weight, defaults.rft.anchors.ref_weight) == (0.1, 0.05)
    assert defaults.reward.weights == (5.0, 5.0, 2.0) and defaults.rft.grpo.group_size == 8
    assert defaults.reward.metric == "pdms"
    epdms = config_from_args(build_parser().parse_args(["--sft-checkpoint", "x", "--metric", "epdms"]))
    assert epdms.reward.metric == "epdms" and type(epdms.reward.scorer_config()).__name__ == "EPDMSConfig"


@pytest.mark.parametrize("argv, message", [
    (["--sft-checkpoint", "/does/not/exist"], "checkpoint not found"),
    (["--sft-checkpoint", "x", "--reward-weights", "5,5"], "reward weights"),
    (["--sft-checkpoint", "x", "--group-size", "1"], "group_size"),
    (["--sft-checkpoint", "x", "--metric", "epdms", "--reward-weights", "10,5,2"], "apply to PDMS only"),
])
def test_errors_are_one_line(argv, message, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("diffadapter-rft: error:") and message in err and "\n" not in err
