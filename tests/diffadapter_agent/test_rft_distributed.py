"""DiffGRPO under torchrun: two real gloo ranks on CPU against one process over the union of their rollouts.

The test starts this file twice per launch as a worker (``python test_rft_distributed.py WORKDIR PHASE`` with
torchrun's environment variables: RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT). Launch "first"
trains 2 of 3 steps and stops (as an interruption would); launch "resume" continues from the checkpoint. Each
worker records the chains it drew per (step, token), its final trainable weights and its step records.

The single-process replay then runs the same 3 steps with ``scenes_per_step`` doubled, fed the chains the two
ranks drew (the rollout noise of a 2-rank run cannot be that of one process: rank 1 draws from its own seed),
and must reach the same weights, step records and evaluations. Toy policy and reward: rft_fixtures.py.

Layout of WORKDIR: ``rank0/`` and ``rank1/`` are the two ranks' run directories, deliberately separate so that
"only rank 0 writes" can be checked; before the resume launch the test copies rank 0's checkpoints into
``rank1/`` (what a shared filesystem shows every rank). ``records/`` holds what the workers report.

A second, slower test runs ``diffadapter-rft`` itself the same way on the tiny rendered world (the run
module's collective cache building, rank-0 reporting and files, gathered evaluation).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest
import torch
from torch import nn

from diffadapter_agent.model.diffusion.schedule import NoiseSchedule
from diffadapter_agent.training.distributed import DistInfo, init_distributed, shutdown
from diffadapter_agent.training.rft.grpo import GRPOConfig
from diffadapter_agent.training.rft.history import RFTLog
from diffadapter_agent.training.rft.trainer import CheckpointSpec, ModuleCheckpointer, RFTConfig, RFTTrainer
from rft_fixtures import FEATURES, TOKENS, ToyPolicy, ToyReward  # the worker script finds it beside itself

WORLD = 2
SCENES_PER_RANK = 2
RUN_TOKENS = TOKENS[:5]  # global batch 4: steps of 4, 1 (rank 1 has no scene), 4 scenes
MAX_STEPS = 3
TIMEOUT_S = 120  # [s] per launch: a hung collective fails the test instead of blocking CI


def _trainer(out_dir: Path, scenes_per_step: int, dist: DistInfo) -> tuple[RFTTrainer, ToyPolicy]:
    policy = ToyPolicy()  # the same seeded "SFT" weights on every rank and in the replay
    policy.module["unused"] = nn.Linear(2, 2)  # trainable, never in the graph: AdamW must leave it alone
    config = RFTConfig(epochs=2, scenes_per_step=scenes_per_step, max_steps=MAX_STEPS, lr=1e-3, min_lr=1e-4,
                       grpo=GRPOConfig(group_size=4))
    checkpointer = ModuleCheckpointer(policy.module, CheckpointSpec(kind="toy", config={"toy": True}))
    trainer = RFTTrainer(policy, NoiseSchedule(), ToyReward(), FEATURES.__getitem__, lambda x: x, RUN_TOKENS,
                         out_dir, checkpointer, config, eval_tokens=TOKENS[:3], eval_reward=ToyReward(), dist=dist)
    return trainer, policy


def _trainable(policy: ToyPolicy) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in policy.module.named_parameters() if p.requires_grad}


# ------------------------------------------------------------------------------------------------- worker
def worker(workdir: Path, phase: str) -> None:
    torch.set_num_threads(1)
    info = init_distributed()
    assert info.world_size == WORLD, info
    trainer, policy = _trainer(workdir / f"rank{info.rank}", SCENES_PER_RANK, info)
    drawn: dict[tuple[int, str], dict] = {}
    rollout = trainer._rollout

    def recording_rollout(token, generator):
        roll = rollout(token, generator)
        drawn[(trainer.step, token)] = {"chains": roll.chains, "teacher": roll.teacher}
        return roll

    trainer._rollout = recording_rollout
    resumed = trainer.resume()
    assert resumed == (phase == "resume"), (phase, resumed)
    records = trainer.fit(stop_at=2 if phase == "first" else None)
    torch.save({"drawn": drawn, "weights": _trainable(policy), "records": [asdict(r) for r in records],
                "step": trainer.step}, workdir / "records" / f"{phase}_rank{info.rank}.pt")
    shutdown(info)


# ------------------------------------------------------------------------------------------------- launcher
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(workdir: Path, phase: str, command: list[str] | None = None) -> list[str]:
    """Start WORLD processes as torchrun would, wait for all of them (killed after TIMEOUT_S); their outputs.

    ``command`` defaults to this file as the worker of ``phase``.
    """
    command = command or [sys.executable, __file__, str(workdir), phase]
    port = _free_port()
    procs = []
    for rank in range(WORLD):
        env = {**os.environ, "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(WORLD),
               "LOCAL_WORLD_SIZE": str(WORLD), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port),
               "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
        log = open(workdir / f"{phase}_rank{rank}.log", "w")
        procs.append((subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT), log))
    deadline = time.monotonic() + TIMEOUT_S
    try:
        for proc, _ in procs:
            proc.wait(timeout=max(deadline - time.monotonic(), 1.0))
    except subprocess.TimeoutExpired:
        pass
    finally:
        for proc, log in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.close()
    outputs = [(workdir / f"{phase}_rank{rank}.log").read_text() for rank in range(WORLD)]
    for rank, ((proc, _), output) in enumerate(zip(procs, outputs)):
        assert proc.returncode == 0, f"{phase} rank {rank} exited with {proc.returncode}:\n{output[-3000:]}"
    return outputs


def _files(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


def _replay(workdir: Path, drawn: dict) -> tuple[RFTTrainer, ToyPolicy]:
    """One process, twice the scenes per step, fed the chains the ranks drew."""
    trainer, policy = _trainer(workdir / "single", WORLD * SCENES_PER_RANK, DistInfo())
    rollout = trainer._rollout

    def replayed_rollout(token, generator):
        roll = rollout(token, generator)  # the caches (with their graph) are the trainer's own
        roll.chains, roll.teacher = drawn[(trainer.step, token)]["chains"], drawn[(trainer.step, token)]["teacher"]
        return roll

    trainer._rollout = replayed_rollout
    trainer.fit()
    return trainer, policy


def _close(a: float, b: float, tol: float = 1e-6) -> bool:
    return abs(a - b) <= tol * max(1.0, abs(a), abs(b))


def test_two_gloo_ranks_equal_one_process_over_the_union_of_their_rollouts(tmp_path):
    (tmp_path / "records").mkdir()
    _launch(tmp_path, "first")
    assert not (tmp_path / "rank1").exists()  # (c) rank 1 wrote nothing
    shutil.copytree(tmp_path / "rank0" / "checkpoints", tmp_path / "rank1" / "checkpoints")
    copied = _files(tmp_path / "rank1")
    _launch(tmp_path, "resume")
    assert _files(tmp_path / "rank1") == copied  # (c) nor when resuming from the shared checkpoint

    runs = {(phase, r): torch.load(tmp_path / "records" / f"{phase}_rank{r}.pt", weights_only=False)
            for phase in ("first", "resume") for r in range(WORLD)}
    # (a) the weights are identical on both ranks, after the interruption and at the end
    for phase in ("first", "resume"):
        w0, w1 = runs[(phase, 0)]["weights"], runs[(phase, 1)]["weights"]
        assert all(torch.equal(w0[k], w1[k]) for k in w0), phase
        assert runs[(phase, 0)]["records"] == runs[(phase, 1)]["records"]  # every rank logs the global batch
    assert runs[("first", 0)]["step"] == 2 and runs[("resume", 0)]["step"] == MAX_STEPS
    start = _trainable(_trainer(tmp_path / "unused", 1, DistInfo())[1])
    for name in ("unused.weight", "unused.bias"):  # no gradient on any rank -> grad None -> no weight decay
        assert torch.equal(runs[("resume", 0)]["weights"][name], start[name]), name
    # the ranks drew their own noise: the first chain of each rank's first scene starts differently
    x0 = [next(iter(runs[("first", r)]["drawn"].values()))["chains"].states[0, 0] for r in range(WORLD)]
    assert not torch.allclose(x0[0], x0[1])
    # disjoint shards of one global order: together the ranks drew every scene of every step once
    drawn = {}
    for run in runs.values():
        assert not set(run["drawn"]) & set(drawn)
        drawn.update(run["drawn"])
    assert sorted({k[0] for k in drawn}) == [0, 1, 2] and len(drawn) == 4 + 1 + 4

    # (b) one process with 2x the scenes per step, fed the same chains: same weights, records, evaluations
    single, policy = _replay(tmp_path, drawn)
    w_single, w_dist = _trainable(policy), runs[("resume", 0)]["weights"]
    for name in w_single:
        torch.testing.assert_close(w_dist[name], w_single[name], rtol=1e-6, atol=1e-6, msg=name)
    steps_d, evals_d = RFTLog(tmp_path / "rank0").read()
    steps_s, evals_s = RFTLog(tmp_path / "single").read()
    assert [r.step for r in steps_d] == [1, 2, 3]
    for d, s in zip(steps_d, steps_s, strict=True):
        for field, value in asdict(s).items():
            if not field.startswith("time"):
                assert _close(getattr(d, field), value), (d.step, field, getattr(d, field), value)
    assert [(e.step, e.scenes) for e in evals_d] == [(e.step, e.scenes) for e in evals_s] == [(0, 3), (2, 3), (3, 3)]
    for d, s in zip(evals_d, evals_s):
        assert _close(d.score, s.score), (d, s)
    # (c) what rank 0 wrote: the same artifacts as the single process
    assert {p for p in _files(tmp_path / "rank0")} == {p for p in _files(tmp_path / "single")}
    assert json.loads((tmp_path / "rank0" / "checkpoints" / "step_0000003" / "config.json").read_text())[
        "meta"]["rft"]["step"] == 3


@pytest.mark.slow
def test_diffadapter_rft_under_two_ranks_on_the_tiny_world(tmp_path):
    """The CLI end to end under torchrun's environment: caches shared by the ranks, one report, rank-0 files."""
    from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

    from diffadapter_agent.agent import DiffAdapterAgent
    from diffadapter_agent.model.diffusion import fit_pose_normalizer

    write_world(tmp_path / "world", WorldConfig(n_scenes=4, seed=0, frames_per_log=15, frames=FrameOptions(160, 90)))
    torch.manual_seed(0)
    agent = DiffAdapterAgent()
    targets = torch.cumsum(torch.tensor([[2.0, 0.0, 0.0]]).repeat(8, 1), dim=0)[None].repeat(16, 1, 1)
    agent.set_normalizer(fit_pose_normalizer(targets + 0.5 * torch.randn(16, 8, 3)))
    sft = agent.save_checkpoint(tmp_path / "sft")
    out = tmp_path / "rft"
    outputs = _launch(tmp_path, "cli", [
        sys.executable, "-m", "diffadapter_agent.training.rft_cli", "--sft-checkpoint", str(sft), "--data-root",
        str(tmp_path / "world"), "--exp-root", str(tmp_path / "exp"), "--out", str(out), "--scenes-per-step", "1",
        "--group-size", "3", "--epochs", "1", "--lr", "1e-3", "--eval-split", "navtest", "--threads", "1",
        "--no-progress"])
    assert "diffadapter-rft: 1 steps" in outputs[0] and "diffadapter-rft:" not in outputs[1]  # rank 0 reports
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["ranks"], summary["global_scenes_per_step"]) == (2, 2)
    steps, evals = RFTLog(out).read()
    assert [r.step for r in steps] == [1] and [e.step for e in evals] == [0, 1]
    assert all(e.scenes == 2 for e in evals)  # this world's navtest: 2 scenes, one per rank, gathered on rank 0
    assert (out / "rft_curves.png").exists() and (out / "checkpoints" / "LATEST").read_text().strip() == \
        "step_0000001"


if __name__ == "__main__":
    worker(Path(sys.argv[1]), sys.argv[2])
