"""SFT on a tiny synthetic navtrain: the loss falls, only trainable weights move, resume is exact."""
import json
import shutil

import pytest
import torch

from diffadapter_agent.model.checkpoint import load_checkpoint, write_latest
from diffadapter_agent.training.sft import TrainConfig, hold_out_logs, schedule_length, train, DistInfo
from diffadapter_agent.agent.feature_cache import CacheEntry
from diffadapter_agent.training.sft_cli import main as train_main


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    """The tiny synthetic world with small CAM_F0 images (160 x 90)."""
    from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

    root = tmp_path_factory.getbasetemp() / "synth-tiny-160x90"
    if not (root / "world.json").exists():
        write_world(root, WorldConfig(n_scenes=24, seed=0, frames=FrameOptions(160, 90)))
    return root


def _cfg(world, out, **kw):
    base = dict(split="navtrain", data_root=str(world), exp_root=str(out.parent), out=str(out), max_steps=8,
                batch_size=4, global_batch=8, lr=3e-3, warmup_steps=2, val_every=4, pdms_every=-1, save_every=4,
                log_every=2, memo_condition=True, progress=False)
    base.update(kw)
    return TrainConfig(**base)


def test_schedule_and_log_hold_out():
    cfg = TrainConfig(batch_size=16, global_batch=128, epochs=2)
    assert schedule_length(cfg, 1000, DistInfo(0, 8, 0)) == (1, 2 * 8)  # 8 GPUs x 16 = 128: no accumulation
    assert schedule_length(cfg, 1000, DistInfo()) == (8, 2 * 8)  # one process: 8 micro-batches per step
    entries = [CacheEntry(f"log{i % 5}", f"t{i}") for i in range(50)]
    train_part, val_part = hold_out_logs(entries, 0.2, seed=0)
    assert len({e.log_name for e in val_part}) == 1 and not {e.log_name for e in val_part} & {e.log_name for e in train_part}
    with pytest.raises(ValueError, match="multiple of batch_size"):
        TrainConfig(batch_size=16, global_batch=100)


def test_training_lowers_the_loss_moves_only_trainable_weights_and_resumes_exactly(world, tmp_path):
    run = tmp_path / "run"
    result = train(_cfg(world, run, pdms_every=0, pdms_scenes=2))
    assert result.steps == 8 and result.checkpoint.name == "step_000008"
    train_losses = [r["train_loss"] for r in result.history]
    assert train_losses[-1] < train_losses[0]
    assert "val_loss" in result.history[-1] and 0.0 <= result.history[-1]["val_pdms"] <= 1.0
    assert result.curve.exists()
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [2, 4, 6, 8]
    ckpt = load_checkpoint(result.checkpoint, expected_kind="diffadapter")
    assert not any(k.startswith("backbone.") for k in ckpt.tensors)
    from diffadapter_agent.agent import DiffAdapterAgent

    fresh = DiffAdapterAgent()  # same seeds -> the initial weights of the run
    trained = DiffAdapterAgent(checkpoint_path=str(result.checkpoint))
    trained.initialize()
    frozen_same = all(torch.equal(a, b) for a, b in zip(fresh.model.backbone.parameters(),
                                                        trained.model.backbone.parameters()))
    moved = [not torch.equal(a, b) for a, b in zip(fresh.trainable_parameters(), trained.trainable_parameters())]
    assert frozen_same and sum(moved) > 0.9 * len(moved)

    # Interrupted after the step-4 checkpoint: the resumed run ends with the same weights.
    part = tmp_path / "part"
    shutil.copytree(run, part)
    shutil.rmtree(part / "checkpoints" / "step_000008")
    write_latest(part / "checkpoints", "step_000004")
    resumed = train(_cfg(world, part, pdms_every=0, pdms_scenes=2))
    assert resumed.steps == 8
    b = load_checkpoint(resumed.checkpoint).tensors
    assert ckpt.tensors.keys() == b.keys()
    assert all(torch.allclose(ckpt.tensors[k], b[k], atol=1e-6) for k in b)
    resumed_lines = [json.loads(x) for x in (part / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in resumed_lines] == [2, 4, 6, 8]


def test_cli_errors_are_one_line(world, tmp_path, capsys):
    code = train_main(["--split", "nosuch", "--data-root", str(world), "--out", str(tmp_path / "r")])
    assert code == 1 and "unknown split 'nosuch'" in capsys.readouterr().err
    path = tmp_path / "norm.json"
    assert train_main(["--data-root", str(world), "--write-normalization", str(path)]) == 0
    assert json.loads(path.read_text())["low"]


def _agent_inputs(n):
    """`n` NAVSIM-like agent inputs (random CAM_F0, straight history at different speeds)."""
    import numpy as np
    from types import SimpleNamespace as NS

    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        speed = 2.0 + 3.0 * k
        statuses = [NS(ego_pose=np.array([-speed * 0.5 * (3 - i), 0.0, 0.0], np.float32),
                       ego_velocity=np.array([speed, 0.0], np.float32), ego_acceleration=np.zeros(2, np.float32),
                       driving_command=np.eye(4)[k % 4]) for i in range(4)]
        image = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
        out.append(NS(ego_statuses=statuses, cameras=[NS(cam_f0=NS(image=None))] * 3 + [NS(cam_f0=NS(image=image))],
                      lidars=[]))
    return out


def _moved_share(trainable_dtype, steps=3):
    """Share of trainable entries that change in `steps` SFT optimizer steps at lr 1e-5 over a bf16 backbone."""
    from diffadapter_agent.agent import DiffAdapterAgent
    from diffadapter_agent.model.diffusion import fit_pose_normalizer
    from diffadapter_agent.training.optim import OptimConfig, build_optimizer

    torch.manual_seed(0)
    agent = DiffAdapterAgent(backbone_dtype="bfloat16", model={"trainable_dtype": trainable_dtype})
    params = agent.trainable_parameters()
    gen = torch.Generator().manual_seed(7)
    with torch.no_grad():  # off the zero-initialised gates, as after the first hundred steps (every branch live)
        for p in params:
            p.add_((0.02 * torch.randn(p.shape, generator=gen)).to(p.dtype))
    batch = agent.collate([agent.build_features(a) for a in _agent_inputs(4)])
    target = torch.zeros(4, 8, 3)
    target[..., 0] = torch.linspace(0.5, 4.0, 8) * torch.tensor([1.0, 2.0, 3.0, 4.0])[:, None]
    agent.set_normalizer(fit_pose_normalizer(target + 0.1 * torch.randn(4, 8, 3, generator=gen)))
    before = [p.detach().clone() for p in params]
    # what `train` does per optimizer step: the paper's lr, our AdamW defaults, clipping at 1
    ocfg = OptimConfig(lr=1e-5, min_lr=1e-5, warmup_steps=0, total_steps=steps)
    optimizer = build_optimizer(params, ocfg)
    agent.train()
    for step in range(steps):
        loss = agent.denoising_loss(batch, target, generator=torch.Generator().manual_seed(step))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, ocfg.grad_clip)
        optimizer.step()
    moved = sum(int((a != b).sum()) for a, b in zip(before, params))
    state_dtypes = {s["exp_avg"].dtype for s in optimizer.state.values()}
    return moved / sum(p.numel() for p in params), {p.dtype for p in params}, state_dtypes


def test_bf16_backbone_trains_float32_heads_so_nearly_every_entry_moves():
    """Issue 11: a bf16 backbone made the heads bf16, and AdamW steps of ~lr rounded away.

    Measured on this setup (3 steps, lr 1e-5): float32 heads 99.9 % of the entries change (the rest: attention key
    biases, which softmax ignores), bf16 heads (the old default, now only explicit) 7.8 %.
    """
    share, dtypes, moments = _moved_share(None)
    assert dtypes == {torch.float32} and moments == {torch.float32}
    assert share >= 0.99, f"only {100 * share:.2f} % of the trainable entries moved"
    old, old_dtypes, _ = _moved_share("bfloat16")
    assert old_dtypes == {torch.bfloat16} and old < 0.5  # the old behaviour under-trains: the test can tell
