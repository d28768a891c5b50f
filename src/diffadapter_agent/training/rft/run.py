"""`diffadapter-rft` end to end: SFT checkpoint + split -> feature and scoring caches -> DiffGRPO -> checkpoints.

Outputs in ``out``::

    checkpoints/step_NNNNNNN/, checkpoints/LATEST   agent checkpoints (docs/checkpoint-format.md); pdms-eval and
                                                     DiffAdapterAgent(checkpoint_path=...) load them unchanged
    rft_log.jsonl        one record per optimizer step (+ end-of-epoch evaluation records)
    rft_curves.png       reward, sub-scores, fractions, losses, timings
    rft_config.json      the run's settings
    summary.json         steps, final reward, mean time per step split into sampling / scoring / backward

The frozen SFT reference is taken from the weights loaded from ``sft_checkpoint`` before resuming, so a resumed
run regularises towards the same reference as the uninterrupted one.

Under ``torchrun`` every rank runs this function: each rank loads the SFT checkpoint on ``cuda:LOCAL_RANK``
(gloo on CPU when there is no GPU), the ranks build disjoint shares of the missing feature cache, rank 0 builds
the missing scoring caches (one file per log, so they are not split), and everyone waits at a barrier before
listing them. Only rank 0 writes the run's files (the other ranks only their shares of a missing feature
cache, which defaults to ``out/feature_cache`` without ``exp_root``); ``out`` must be on a filesystem every rank
sees (resume).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from navsim_bridge.cache.reader import check_serves_metric
from navsim_bridge.paths import resolve_paths
from navsim_bridge.scenes import load_split

from ...agent import DiffAdapterAgent
from ..data import feature_cache, feature_entries, scoring_scenes
from ..distributed import DistInfo, init_distributed, resolve_device, shutdown
from .model_policy import ModelPolicy
from .policy import FrozenReference
from .rewards import PDMSReward, RewardConfig
from .trainer import RFTConfig, RFTTrainer


@dataclass(frozen=True)
class RunConfig:
    """Where the data and the SFT checkpoint are, and how to train (see ``diffadapter-rft --help``)."""

    sft_checkpoint: str  # SFT checkpoint directory or SFT run directory (followed through checkpoints/LATEST)
    split: str = "navtrain"  # training split (project split name, NAVSIM scene filter, or YAML)
    out: str = "runs/rft"
    data_root: str | None = None  # OPENSCENE_DATA_ROOT
    maps_root: str | None = None  # NUPLAN_MAPS_ROOT
    exp_root: str | None = None  # NAVSIM_EXP_ROOT
    feature_cache: str | None = None  # default <exp_root or out>/feature_cache/<split>
    scoring_cache: str | None = None  # default <exp_root or .>/metric_cache/<split> (EPDMS: metric_cache_v2/), or
    # a NAVSIM metric-cache folder (v1.1; v2.2 for EPDMS), read as it is
    eval_split: str | None = None  # evaluated (deterministic sampling) at every epoch end; None = no evaluation
    eval_scoring_cache: str | None = None  # default <exp_root or .>/metric_cache/<eval_split> (EPDMS: metric_cache_v2/)
    max_scenes: int | None = None  # use only the first N scenes of the split
    eval_scenes: int | None = None  # evaluate only the first N scenes of eval_split
    device: str = "auto"  # "auto" = cuda:LOCAL_RANK if available, else cpu (distributed.resolve_device)
    cache_workers: int = 1  # processes for building missing scoring caches
    resume: bool = True  # continue from <out>/checkpoints/LATEST when it exists
    progress: bool | None = None  # tqdm bars (None = when stderr is a terminal)
    rft: RFTConfig = field(default_factory=RFTConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    checkpoint: Path | None
    steps: int
    summary: dict  # empty on ranks other than 0
    rank: int = 0  # the process's rank under torchrun (0 alone)


class AgentCheckpointer:
    """Saves and loads RFT weights in the agent's own checkpoint format (kind, setup, normalisation)."""

    def __init__(self, agent: Any, meta: Mapping[str, Any]) -> None:
        self.agent = agent
        self.meta = dict(meta)

    def save(self, path: Path, *, optimizer: torch.optim.Optimizer, trainer_state: Mapping[str, Any],
             meta: Mapping[str, Any]) -> Path:
        return self.agent.save_checkpoint(path, optimizer=optimizer, trainer_state=dict(trainer_state),
                                          meta={**self.meta, **dict(meta)})

    def load_weights(self, path: Path) -> None:
        self.agent.load_weights(path)


def split_data(agent: Any, split_name: str, paths: Any, feature_root: Path | None, scoring_root: Path | None,
                max_scenes: int | None, workers: int, progress: bool | None, out: Path,
                dist: DistInfo = DistInfo(), metric: str = "pdms"):
    """Feature cache entries and scoring scenes of one split; tokens without either are dropped (reported).

    Collective under torchrun (``dist``): the ranks share the missing features, rank 0 builds missing scoring
    caches, and every rank returns the same tokens.
    """
    split = load_split(split_name, paths.data_root, paths.devkit_root)
    fcache = feature_cache(agent, split, paths, feature_root, out)
    entries = feature_entries(fcache, agent, split, paths, max_scenes, progress, dist)
    scenes = scoring_scenes(entries, paths, split, scoring_root or paths.default_cache_dir(split.name, metric),
                            workers=workers, progress=progress, dist=dist, metric=metric)
    have = scenes.available()
    kept = [e for e in entries if e.token in have]
    if len(kept) < len(entries) and dist.is_main:
        print(f"scoring cache: {len(entries) - len(kept)} scene(s) of {split.name} have no scoring cache "
              f"and are left out")
    if not kept:
        raise ValueError(f"split {split.name!r} has no scene with both features and a scoring cache")
    check_serves_metric(scenes, kept[0].token, metric, kept[0].log_name)  # EPDMS: v2 scenes, one-line error
    by_token = {e.token: e for e in kept}

    def features(token: str) -> Any:
        item = {k: v for k, v in fcache.read(by_token[token]).items() if k != "target.trajectory"}
        return agent.condition_features(agent.collate([item]))

    return [e.token for e in kept], features, scenes


def run_rft(cfg: RunConfig) -> RunResult:
    """Run DiffGRPO as configured (resuming when ``cfg.resume`` and ``out`` holds a checkpoint); torchrun-aware."""
    info = init_distributed()
    try:
        return _run(cfg, info)
    finally:
        shutdown(info)


def _run(cfg: RunConfig, info: DistInfo) -> RunResult:
    out = Path(cfg.out)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "rft_config.json").write_text(json.dumps(asdict(cfg), indent=2, default=str) + "\n")
    torch.manual_seed(cfg.rft.seed)
    agent = DiffAdapterAgent(checkpoint_path=cfg.sft_checkpoint, device=str(resolve_device(cfg.device, info)))
    agent.initialize()  # SFT weights + normalisation; the reference is taken from these weights below
    paths = resolve_paths(cfg.data_root, cfg.maps_root, cfg.exp_root)
    tokens, features, scenes = split_data(
        agent, cfg.split, paths, Path(cfg.feature_cache) if cfg.feature_cache else None,
        Path(cfg.scoring_cache) if cfg.scoring_cache else None, cfg.max_scenes, cfg.cache_workers, cfg.progress, out,
        info, cfg.reward.metric)
    eval_tokens: Sequence[str] = ()
    eval_reward = None
    if cfg.eval_split:
        eval_tokens, eval_features, eval_scenes = split_data(
            agent, cfg.eval_split, paths, None,
            Path(cfg.eval_scoring_cache) if cfg.eval_scoring_cache else None, cfg.eval_scenes, cfg.cache_workers,
            cfg.progress, out, info, cfg.reward.metric)
        eval_reward = PDMSReward(eval_scenes, RewardConfig(metric=cfg.reward.metric))
        features = _chain_features(features, eval_features, set(tokens))

    policy = ModelPolicy(agent.model)
    reference = FrozenReference(policy)
    normalizer = agent.normalizer

    def denormalize(x: torch.Tensor) -> torch.Tensor:
        return normalizer.unnormalize(x.detach().double().cpu(), clip=True)

    checkpointer = AgentCheckpointer(agent, {"sft_checkpoint": str(cfg.sft_checkpoint), "split": cfg.split,
                                             "stage": "rft"})
    trainer = RFTTrainer(policy, agent.schedule, PDMSReward(scenes, cfg.reward), features, denormalize, tokens,
                         out, checkpointer, cfg.rft, reference=reference, eval_tokens=eval_tokens,
                         eval_reward=eval_reward, progress=bool(cfg.progress) if cfg.progress is not None else False,
                         dist=info)
    if cfg.resume and trainer.resume() and info.is_main:
        print(f"resuming RFT from step {trainer.step}/{trainer.total_steps}")
    records = trainer.fit()  # ends with a barrier: rank 0's last checkpoint is written
    summary: dict = {}
    if info.is_main:
        trainer.plot()
        summary = _summary(trainer)
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    latest = out / "checkpoints" / "LATEST"
    checkpoint = out / "checkpoints" / latest.read_text().strip() if latest.exists() else None
    return RunResult(out_dir=out, checkpoint=checkpoint, steps=len(records), summary=summary, rank=info.rank)


def _chain_features(train_features, eval_features, train_tokens: set[str]):
    def features(token: str) -> Any:
        return train_features(token) if token in train_tokens else eval_features(token)

    return features


def _summary(trainer: RFTTrainer) -> dict:
    steps, evals = trainer.log.read()
    if not steps:
        return {"steps": 0}
    mean = lambda name: float(np.mean([getattr(r, name) for r in steps]))  # noqa: E731
    total = mean("time_total")
    return {
        "steps": steps[-1].step,
        "scenes_per_step": trainer.config.scenes_per_step,  # per rank
        "ranks": trainer.dist.world_size,
        "global_scenes_per_step": trainer.global_scenes_per_step,
        "group_size": trainer.config.grpo.group_size,
        "reward_first_epoch": float(np.mean([r.reward_mean for r in steps if r.epoch == steps[0].epoch])),
        "reward_last_epoch": float(np.mean([r.reward_mean for r in steps if r.epoch == steps[-1].epoch])),
        "zero_variance_fraction": mean("zero_variance_fraction"),
        "time_per_step_s": {"sampling": mean("time_sampling"), "scoring": mean("time_scoring"),
                            "backward": mean("time_backward"), "total": total,
                            "scoring_cache_loading": mean("time_loading")},
        "time_share": {k: mean(f"time_{k}") / total for k in ("sampling", "scoring", "backward")},
        "evaluations": [asdict(e) for e in evals],
    }
