"""Supervised fine-tuning (SFT) of the trainable modules with the DDPM noise-prediction objective.

:func:`train` is the run (`diffadapter-train`): split -> agent -> feature cache (:mod:`.data`) -> `SFTTrainer`
-> checkpoints. :class:`SFTTrainer` is the loop, the sibling of RFT's `RFTTrainer` (same shape: `resume`, `fit`,
`save`, `evaluate`, `plot`); both share the run log (:mod:`.runlog`), the optimiser (:mod:`.optim`) and the
collectives (:mod:`.distributed`).

One optimizer step = `accumulation` micro-batches of `batch_size` scenes on each of `world_size` ranks, so the
global batch is `batch_size * accumulation * world_size` (paper: 16 per GPU, 8 GPUs, global 128). Only the
trainable modules (trajectory embedding, DiffAdapters, history encoder, readout) are in the optimizer; the frozen
VLM encodes the condition under `torch.no_grad()` and gradients flow through the trajectory tokens only.

Distributed: under `torchrun` (RANK / WORLD_SIZE / LOCAL_RANK in the environment) each rank holds the full frozen
backbone and reads its shard of the data (`DistributedSampler`); trainable gradients are averaged with one
all-reduce per optimizer step (flat buffer), so no `DistributedDataParallel` wrapper has to understand the
model's two-stage forward. Only rank 0 writes checkpoints, metrics and plots.

Precision: the trainable weights and AdamW state are float32 whatever the backbone dtype; the loss runs under
bf16 autocast on CUDA, without autocast on CPU (docs/model.md, "Precision"). Outputs in `out`:

    checkpoints/step_NNNNNN/, checkpoints/LATEST   (docs/checkpoint-format.md)
    metrics.jsonl       the run log: one JSON object per logged step (train loss, lr, val loss, val PDMS)
    loss_curve.png      train / val loss and val PDMS
    train_config.json   the TrainConfig of the run
"""
from __future__ import annotations

import contextlib
import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from tqdm import tqdm

from navsim_bridge.paths import resolve_paths
from navsim_bridge.scenes import SceneLoader, load_split
from pdms import score

from ..agent import DiffAdapterAgent
from ..analysis.plots import plot_curves
from ..model.checkpoint import LATEST_FILE, load_training_state, resolve_checkpoint, write_latest
from ..model.diffusion import fit_pose_normalizer
from ..agent.feature_cache import INDEX_KEY, CacheEntry, FeatureCache, FeatureDataset, entries_by_log, split_features_targets
from .data import feature_cache, feature_entries, hold_out_logs, scoring_scenes
from .distributed import (DistInfo, agree, average_gradients, barrier, broadcast_parameters, init_distributed,
                          resolve_device, shutdown)
from .optim import OptimConfig, build_optimizer, build_scheduler, lr_at
from .runlog import RunLog

__all__ = ["PDMSProbe", "SFTTrainer", "TrainConfig", "TrainResult", "hold_out_logs", "schedule_length", "train",
           "validation_loss", "write_normalization"]


@dataclass(frozen=True)
class TrainConfig:
    # --- data ------------------------------------------------------------------------------------------------
    split: str = "navtrain"  # split name or YAML (project splits, then NAVSIM's scene filters)
    data_root: Optional[str] = None  # OPENSCENE_DATA_ROOT
    maps_root: Optional[str] = None  # NUPLAN_MAPS_ROOT
    exp_root: Optional[str] = None  # NAVSIM_EXP_ROOT (default home of caches)
    val_split: Optional[str] = None  # None: hold out `val_fraction` of the split's logs
    val_fraction: float = 0.1  # share of logs held out for validation when val_split is None
    max_scenes: Optional[int] = None  # use only the first N scenes of the split
    feature_cache: Optional[str] = None  # default <exp_root or out>/feature_cache/<split>
    scoring_cache: Optional[str] = None  # scoring caches for the periodic PDMS; default <exp_root>/metric_cache/<split>
    out: str = "runs/sft"
    # --- model -----------------------------------------------------------------------------------------------
    agent: Mapping[str, Any] = field(default_factory=dict)  # DiffAdapterAgent keyword arguments (backbone, ...)
    # --- optimisation (paper defaults) -----------------------------------------------------------------------
    epochs: int = 80
    max_steps: Optional[int] = None  # optimizer steps; overrides epochs for the schedule length
    max_minutes: Optional[float] = None  # wall-clock budget: stop (and save) after this many minutes
    batch_size: int = 16  # scenes per micro-batch and rank
    global_batch: int = 128  # scenes per optimizer step over all ranks (gradient accumulation fills the gap)
    lr: float = 1e-5
    min_lr: float = 1e-6
    warmup_steps: int = 500
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    # --- monitoring ------------------------------------------------------------------------------------------
    log_every: int = 10  # optimizer steps between metric lines
    val_every: int = 200  # optimizer steps between validation losses (0 = only at the end)
    pdms_every: int = 0  # optimizer steps between validation PDMS (0 = only at the end; <0 = never)
    pdms_scenes: int = 64  # validation scenes scored for the PDMS
    save_every: int = 500  # optimizer steps between checkpoints (the last step is always saved)
    keep_last: int = 3  # checkpoints kept (older step_* directories are deleted)
    seed: int = 0
    device: str = "auto"  # "auto" = cuda:LOCAL_RANK if available, else cpu
    num_workers: int = 0  # DataLoader workers
    memo_condition: bool = False  # keep each scene's frozen VLM condition in memory after its first use (small
    #                               backbones only: ~0.35 MB per scene for the tiny model, ~300 MB for the 8B one)
    resume: bool = True  # continue from <out>/checkpoints/LATEST when it exists
    progress: Optional[bool] = None  # tqdm bar (None = when stderr is a terminal)

    def __post_init__(self) -> None:
        for name in ("batch_size", "global_batch", "epochs", "log_every", "keep_last"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.global_batch % self.batch_size:
            raise ValueError(f"global_batch ({self.global_batch}) must be a multiple of batch_size ({self.batch_size})")


# ------------------------------------------------------------------------------------------------ data


def schedule_length(cfg: TrainConfig, n_train: int, info: DistInfo) -> Tuple[int, int]:
    """(accumulation micro-steps per optimizer step, total optimizer steps)."""
    accumulation = max(1, cfg.global_batch // (cfg.batch_size * info.world_size))
    steps_per_epoch = max(1, math.ceil(n_train / (cfg.batch_size * info.world_size * accumulation)))
    total = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * steps_per_epoch
    return accumulation, total


def _batches(dataset: FeatureDataset, collate, cfg: TrainConfig, info: DistInfo, epoch: int) -> Iterator[dict]:
    sampler = None
    if info.world_size > 1:
        sampler = torch.utils.data.distributed.DistributedSampler(dataset, num_replicas=info.world_size,
                                                                  rank=info.rank, shuffle=True, seed=cfg.seed,
                                                                  drop_last=True)
        sampler.set_epoch(epoch)
    generator = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, shuffle=sampler is None,
                                         sampler=sampler, collate_fn=collate, num_workers=cfg.num_workers,
                                         drop_last=len(dataset) >= cfg.batch_size, generator=generator)
    yield from loader


# ------------------------------------------------------------------------------------------------ validation


def _autocast(device: torch.device):
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


@torch.no_grad()
def validation_loss(agent: Any, dataset: FeatureDataset, batch_size: int, device: torch.device,
                    max_scenes: int = 256, seed: int = 12345) -> float:
    """Mean DDPM loss over (at most `max_scenes`) validation scenes with fixed noise and timesteps."""
    generator = torch.Generator().manual_seed(seed)
    n = min(len(dataset), max_scenes)
    total, count = 0.0, 0
    agent.eval()
    for start in range(0, n, batch_size):
        batch = agent.collate([dataset[i] for i in range(start, min(start + batch_size, n))])
        features, target = split_features_targets(batch)
        with _autocast(device):
            loss = agent.denoising_loss(features, target, generator=generator)
        total += float(loss) * target.shape[0]
        count += target.shape[0]
    return total / max(count, 1)


class PDMSProbe:
    """Scores the agent's sampled trajectories on a fixed subset of validation scenes with `pdms`."""

    def __init__(self, dataset: FeatureDataset, scenes: Sequence[Any]):
        self.dataset, self.scenes = dataset, list(scenes)

    @classmethod
    def build(cls, cache: FeatureCache, entries: Sequence[CacheEntry], n: int, paths: Any, split: Any,
              cache_dir: Path) -> "PDMSProbe":
        """`n` evenly spaced entries that have (or get) a scoring cache in `cache_dir` (one process: rank 0)."""
        picked = [entries[i] for i in np.linspace(0, len(entries) - 1, num=min(n, len(entries))).round().astype(int)]
        picked = list(dict.fromkeys(picked))
        reader = scoring_scenes(picked, paths, split, cache_dir)
        have = reader.available()
        kept = [e for group in entries_by_log(picked).values() for e in group if e.token in have]
        return cls(FeatureDataset(cache, kept, in_memory=True), [reader(e.token) for e in kept])

    @torch.no_grad()
    def __call__(self, agent: Any, batch_size: int) -> float:
        agent.eval()
        values = []
        for start in range(0, len(self.dataset), batch_size):
            items = [self.dataset[i] for i in range(start, min(start + batch_size, len(self.dataset)))]
            features, _ = split_features_targets(agent.collate(items))
            poses = agent.sample_batch(features).double().cpu().numpy()  # (b, 8, 3)
            for j, p in enumerate(poses):
                values.append(float(score(self.scenes[start + j], p[None]).score[0]))
        return float(np.mean(values)) if values else math.nan


# ------------------------------------------------------------------------------------------------ the trainer


@dataclass
class TrainResult:
    out: Path
    checkpoint: Optional[Path]
    steps: int
    history: List[Dict[str, Any]]  # the metric lines
    curve: Optional[Path]
    seconds: float


CHECKPOINT_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "loss_curve.png"


class SFTTrainer:
    """The SFT loop of one agent on cached features: DDPM loss, accumulation, checkpoints, exact resume.

    The sibling of :class:`~diffadapter_agent.training.rft.trainer.RFTTrainer`, with the same shape: construct
    it on its data, :meth:`resume` (optional), :meth:`fit`, :meth:`plot`; :meth:`save` writes a checkpoint.

    Args:
        agent: the DiffAdapterAgent (its ``trainable_parameters()`` are trained, its normaliser must be set
            before :meth:`fit`).
        cache / train_entries / val_entries: the feature cache and the scenes of each side.
        out_dir: run directory (``metrics.jsonl``, ``loss_curve.png``, ``checkpoints/``).
        config: the run's settings (:class:`TrainConfig`).
        device: where the agent runs (bf16 autocast on CUDA).
        probe: optional validation PDMS (rank 0).
        dist: this process's place in a torchrun job; every rank constructs its trainer with the same arguments
            and :meth:`fit` is then collective.
        started: ``time.monotonic()`` at the start of the run, for ``max_minutes`` and ``elapsed_s``.
        meta: provenance written into every checkpoint's ``meta`` (the run writes the split's name).
    """

    def __init__(self, agent: Any, cache: FeatureCache, train_entries: Sequence[CacheEntry],
                 val_entries: Sequence[CacheEntry], out_dir: str | Path, config: TrainConfig, device: torch.device,
                 probe: Optional[PDMSProbe] = None, dist: Optional[DistInfo] = None,
                 started: Optional[float] = None, meta: Optional[Mapping[str, Any]] = None) -> None:
        self.agent = agent
        self.config = config
        self.device = device
        self.probe = probe
        self.dist = dist if dist is not None else DistInfo()
        self.started = time.monotonic() if started is None else started
        self.meta = dict(meta or {})
        self.out_dir = Path(out_dir)
        self.checkpoint_dir = self.out_dir / CHECKPOINT_DIR
        self.train_set = FeatureDataset(cache, train_entries)
        self.val_set = FeatureDataset(cache, val_entries)
        self.accumulation, self.total_steps = schedule_length(config, len(self.train_set), self.dist)
        self.optim_config = OptimConfig(lr=config.lr, min_lr=config.min_lr,
                                        warmup_steps=min(config.warmup_steps, max(self.total_steps - 1, 0)),
                                        total_steps=self.total_steps, weight_decay=config.weight_decay,
                                        grad_clip=config.grad_clip)
        self.params = agent.trainable_parameters()
        self.optimizer = build_optimizer(self.params, self.optim_config)
        self.scheduler = build_scheduler(self.optimizer, self.optim_config)
        self.log = RunLog(self.out_dir / METRICS_FILE, enabled=self.dist.is_main)
        self.step = 0  # optimizer steps done
        self.epoch = 0  # the epoch the next batch belongs to
        self.skip = 0  # batches of `epoch` already consumed (a resumed mid-epoch position)
        self.resumed_from: Optional[Path] = None

    # ------------------------------------------------------------------------------------ checkpoint/resume
    def resume(self) -> bool:
        """Continue from ``out_dir/checkpoints/LATEST`` if it exists (weights, AdamW, lr, loop position)."""
        if not (self.checkpoint_dir / LATEST_FILE).exists():
            return False
        path = resolve_checkpoint(self.checkpoint_dir)
        self.agent.load_weights(path)
        state = load_training_state(path, self.optimizer)
        self.step, self.epoch = int(state["step"]), int(state["epoch"])
        self.skip = int(state.get("batches_in_epoch", 0))
        self.scheduler.last_epoch = self.step  # the next scheduler.step() sets lr_at(step + 1)
        for group in self.optimizer.param_groups:
            group["lr"] = lr_at(self.step, self.optim_config)
        self.log.truncate_after(self.step)
        self.resumed_from = path
        return True

    def save(self, batches_in_epoch: int) -> Path:
        """Checkpoint the current step (rank 0), point ``LATEST`` at it, keep the last ``keep_last``."""
        name = f"step_{self.step:06d}"
        path = self.agent.save_checkpoint(self.checkpoint_dir / name, optimizer=self.optimizer,
                                          trainer_state={"step": self.step, "epoch": self.epoch,
                                                         "batches_in_epoch": batches_in_epoch},
                                          meta={**self.meta, "step": self.step, "total_steps": self.total_steps})
        write_latest(self.checkpoint_dir, name)
        _prune_checkpoints(self.checkpoint_dir, self.config.keep_last)
        return path

    # ------------------------------------------------------------------------------------------ evaluation
    def evaluate(self, record: Dict[str, Any], final: bool) -> None:
        """Add the validation loss / PDMS that are due at this step to ``record`` (rank 0)."""
        cfg = self.config
        if len(self.val_set) and (final or (cfg.val_every and self.step % cfg.val_every == 0)):
            record["val_loss"] = validation_loss(self.agent, self.val_set, cfg.batch_size, self.device)
        if self.probe is not None and (final or (cfg.pdms_every > 0 and self.step % cfg.pdms_every == 0)):
            record["val_pdms"] = self.probe(self.agent, cfg.batch_size)
        self.agent.train()

    # ----------------------------------------------------------------------------------------------- loop
    def fit(self) -> Optional[Path]:
        """Train until ``total_steps`` (or ``max_minutes``); resuming mid-epoch is exact.

        Returns the last checkpoint this call wrote (None when it wrote none, e.g. on ranks other than 0).
        """
        cfg, info, agent = self.config, self.dist, self.agent
        main = info.is_main
        broadcast_parameters(self.params, info)  # every rank starts from rank 0's weights (no-op alone)
        bar = tqdm(total=self.total_steps, initial=self.step, unit="step", desc="diffadapter-train",
                   disable=(None if cfg.progress is None else not cfg.progress) if main else True,
                   dynamic_ncols=True)
        last_ckpt: Optional[Path] = None
        running, running_n, micro = 0.0, 0, 0
        memo: Optional[Dict[int, Any]] = {} if cfg.memo_condition else None
        stop = self.step >= self.total_steps
        agent.train()
        self.optimizer.zero_grad(set_to_none=True)
        while not stop:
            batches_in_epoch = 0
            for batch in _batches(self.train_set, agent.collate, cfg, info, self.epoch):
                batches_in_epoch += 1
                if batches_in_epoch <= self.skip:
                    continue
                features, target = split_features_targets(batch)
                frozen = None
                if memo is not None:
                    indices = [int(i) for i in batch[INDEX_KEY]]
                    if any(i not in memo for i in indices):
                        memo.update(zip(indices, agent.frozen_condition(features)))
                    frozen = [memo[i] for i in indices]
                with _autocast(self.device):
                    loss = agent.denoising_loss(features, target, frozen=frozen)
                (loss / self.accumulation).backward()
                running += float(loss.detach())
                running_n += 1
                micro += 1
                if micro % self.accumulation:
                    continue
                average_gradients(self.params, info)
                if self.optim_config.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(self.params, self.optim_config.grad_clip)
                self.optimizer.step()
                self.scheduler.step()
                self.optimizer.zero_grad(set_to_none=True)
                self.step += 1
                bar.update(1)
                elapsed_min = (time.monotonic() - self.started) / 60
                out_of_time = cfg.max_minutes is not None and elapsed_min > cfg.max_minutes
                final = self.step >= self.total_steps or agree(out_of_time, info)
                if main and (self.step % cfg.log_every == 0 or final
                             or (cfg.val_every and self.step % cfg.val_every == 0)):
                    record = {"step": self.step, "epoch": self.epoch, "lr": self.optimizer.param_groups[0]["lr"],
                              "train_loss": running / max(running_n, 1),
                              "elapsed_s": round(time.monotonic() - self.started, 1)}
                    running, running_n = 0.0, 0
                    self.evaluate(record, final)
                    self.log.append(record)
                    bar.set_postfix({k: f"{v:.4g}" for k, v in record.items()
                                     if k in ("train_loss", "val_loss", "val_pdms")})
                if main and (final or self.step % cfg.save_every == 0):
                    last_ckpt = self.save(batches_in_epoch)
                if final:
                    barrier(info)
                    stop = True
                    break
            self.skip = 0
            self.epoch += 1
        bar.close()
        return last_ckpt

    def plot(self) -> Optional[Path]:
        """The loss curve PNG from the log (rank 0; None elsewhere or before any logged step)."""
        if not self.dist.is_main:
            return None
        return plot_history(self.log.records(), self.out_dir / CURVE_FILE)


def plot_history(history: Sequence[Mapping[str, Any]], path: Path) -> Optional[Path]:
    def series(key: str) -> Tuple[np.ndarray, np.ndarray]:
        pts = [(r["step"], r[key]) for r in history if key in r]
        return (np.array([p[0] for p in pts], dtype=float), np.array([p[1] for p in pts], dtype=float))

    curves = {name: s for name, s in (("train loss", series("train_loss")), ("val loss", series("val_loss")))
              if len(s[0])}
    pdms = series("val_pdms")
    if not curves:
        return None
    return plot_curves(curves, path, xlabel="optimizer step", ylabel="DDPM loss (eps MSE)", logy=True,
                       title="SFT", secondary={"val PDMS": pdms} if len(pdms[0]) else None,
                       secondary_ylabel="PDMS")


def _prune_checkpoints(folder: Path, keep: int) -> None:
    steps = sorted(p for p in folder.glob("step_*") if p.is_dir())
    for old in steps[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------------------------------------ the run


def train(cfg: TrainConfig) -> TrainResult:
    """Run SFT as configured; resumes from `<out>/checkpoints/LATEST` when `cfg.resume` and it exists."""
    started = time.monotonic()
    info = init_distributed()
    try:
        return _run(cfg, info, started)
    finally:
        shutdown(info)


def _run(cfg: TrainConfig, info: DistInfo, started: float) -> TrainResult:
    device = resolve_device(cfg.device, info)
    torch.manual_seed(cfg.seed + 1000 * info.rank)
    paths = resolve_paths(cfg.data_root, cfg.maps_root, cfg.exp_root)
    split = load_split(cfg.split, paths.data_root, paths.devkit_root)
    out = Path(cfg.out)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2, default=str) + "\n")

    agent = DiffAdapterAgent(**dict(cfg.agent), device=str(device))
    agent.initialize()
    cache = feature_cache(agent, split, paths, Path(cfg.feature_cache) if cfg.feature_cache else None, out)
    entries = feature_entries(cache, agent, split, paths, cfg.max_scenes, cfg.progress, info)
    if cfg.val_split:
        val_split = load_split(cfg.val_split, paths.data_root, paths.devkit_root)
        train_entries = entries
        val_entries = feature_entries(cache, agent, val_split, paths, cfg.max_scenes, cfg.progress, info)
    else:
        val_split = split
        train_entries, val_entries = hold_out_logs(entries, cfg.val_fraction, cfg.seed)
    if not train_entries:
        raise ValueError(f"split {split.name!r} gave no training scenes")

    trainer = SFTTrainer(agent, cache, train_entries, val_entries, out, cfg, device, dist=info, started=started,
                         meta={"split": split.name})
    if cfg.resume and trainer.resume():
        if info.is_main:
            print(f"resuming from {trainer.resumed_from} (step {trainer.step}/{trainer.total_steps})")
    elif agent.normalizer is None:  # a fresh run; an --init-checkpoint keeps the statistics it was trained with
        targets = torch.stack([cache.read(e)["target.trajectory"] for e in train_entries])
        agent.set_normalizer(fit_pose_normalizer(targets))

    if cfg.pdms_every >= 0 and val_entries and info.is_main:
        scoring_dir = Path(cfg.scoring_cache) if cfg.scoring_cache else paths.default_cache_dir(val_split.name)
        try:
            trainer.probe = PDMSProbe.build(cache, val_entries, cfg.pdms_scenes, paths, val_split, scoring_dir)
        except Exception as err:  # the probe is a convenience; training goes on without it
            print(f"validation PDMS disabled: {type(err).__name__}: {err}")

    last_ckpt = trainer.fit()
    curve = trainer.plot()
    if last_ckpt is None and info.is_main and (trainer.checkpoint_dir / LATEST_FILE).exists():
        last_ckpt = resolve_checkpoint(trainer.checkpoint_dir)
    return TrainResult(out, last_ckpt, trainer.step, trainer.log.records(), curve, time.monotonic() - started)


def write_normalization(split_name: str, path: str, data_root: Optional[str] = None,
                        max_scenes: Optional[int] = None) -> Path:
    """Fit the pose normalisation on the logged future poses of a split (no images needed) and save it as JSON."""
    loader = SceneLoader.for_split_name(split_name, resolve_paths(data_root), max_scenes)
    poses = np.stack([loader.get_scene(t).get_future_trajectory(8) for t in loader.tokens])
    return fit_pose_normalizer(poses).save(path)
