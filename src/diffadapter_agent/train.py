"""Supervised fine-tuning (SFT) of the trainable modules with the DDPM noise-prediction objective.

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
    metrics.jsonl       one JSON object per logged step (train loss, lr, val loss, val PDMS)
    loss_curve.png      train / val loss and val PDMS
    train_config.json   the TrainConfig of the run
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from diffadapter_agent.model.checkpoint import LATEST_FILE, load_training_state, resolve_checkpoint, write_latest
from .distributed import (DistInfo, average_gradients, broadcast_parameters, init_distributed, resolve_device,
                          shutdown)
from .distributed import agree as _agree
from .distributed import barrier as _barrier
from diffadapter_agent.agent.feature_cache import (INDEX_KEY, CacheEntry, FeatureCache, FeatureDataset,
                                                   build_feature_cache, split_features_targets)
from .optim import OptimConfig, build_optimizer, build_scheduler, lr_at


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


def hold_out_logs(entries: Sequence[CacheEntry], fraction: float, seed: int) -> Tuple[List[CacheEntry], List[CacheEntry]]:
    """Split entries by log (never a log on both sides): (train, val) with ~`fraction` of the logs in val."""
    logs = sorted({e.log_name for e in entries})
    if fraction <= 0 or len(logs) < 2:
        return list(entries), []
    rng = np.random.default_rng(seed)
    n_val = max(1, int(round(fraction * len(logs))))
    val_logs = set(rng.choice(logs, size=n_val, replace=False).tolist())
    return [e for e in entries if e.log_name not in val_logs], [e for e in entries if e.log_name in val_logs]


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


# ------------------------------------------------------------------------------------------------ the run


@dataclass
class TrainResult:
    out: Path
    checkpoint: Optional[Path]
    steps: int
    history: List[Dict[str, Any]]  # the metric lines
    curve: Optional[Path]
    seconds: float


class MetricLog:
    """metrics.jsonl (append, rank 0) plus in-memory history for the curve."""

    def __init__(self, path: Path, enabled: bool):
        self.path, self.enabled = path, enabled
        self.history: List[Dict[str, Any]] = []
        if enabled and path.exists():
            self.history = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

    def add(self, record: Dict[str, Any]) -> None:
        self.history.append(record)
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")

    def truncate_after(self, step: int) -> None:
        """Drop lines of steps after `step` (written after the checkpoint a resumed run starts from)."""
        self.history = [r for r in self.history if r.get("step", 0) <= step]
        if self.enabled:
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text("".join(json.dumps(r) + "\n" for r in self.history))
            os.replace(tmp, self.path)


def plot_history(history: Sequence[Mapping[str, Any]], path: Path) -> Optional[Path]:
    from .plots import plot_curves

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


def _autocast(device: torch.device):
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    import contextlib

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
        from navsim_bridge.cache.reader import ScoringCache
        from navsim_bridge.cache.runner import build_caches

        picked = [entries[i] for i in np.linspace(0, len(entries) - 1, num=min(n, len(entries))).round().astype(int)]
        picked = list(dict.fromkeys(picked))
        per_log: Dict[str, List[str]] = {}
        for e in picked:
            per_log.setdefault(e.log_name, []).append(e.token)
        missing = ScoringCache(cache_dir).missing(per_log)
        if missing:
            build_caches(paths, split, cache_dir, missing, workers=1)
        reader, scenes, kept = ScoringCache(cache_dir, log_capacity=1), [], []
        for log_name, tokens in per_log.items():
            for token in tokens:
                if token in reader.log(log_name):
                    scenes.append(reader.scene(token, log_name))
                    kept.append(CacheEntry(log_name, token))
        return cls(FeatureDataset(cache, kept, in_memory=True), scenes)

    @torch.no_grad()
    def __call__(self, agent: Any, batch_size: int) -> float:
        from pdms import score

        agent.eval()
        values = []
        for start in range(0, len(self.dataset), batch_size):
            items = [self.dataset[i] for i in range(start, min(start + batch_size, len(self.dataset)))]
            features, _ = split_features_targets(agent.collate(items))
            poses = agent.sample_batch(features).double().cpu().numpy()  # (b, 8, 3)
            for j, p in enumerate(poses):
                values.append(float(score(self.scenes[start + j], p[None]).score[0]))
        return float(np.mean(values)) if values else math.nan


def _prune_checkpoints(folder: Path, keep: int) -> None:
    steps = sorted(p for p in folder.glob("step_*") if p.is_dir())
    for old in steps[:-keep]:
        import shutil

        shutil.rmtree(old, ignore_errors=True)


def train(cfg: TrainConfig) -> TrainResult:
    """Run SFT as configured; resumes from `<out>/checkpoints/LATEST` when `cfg.resume` and it exists."""
    from tqdm import tqdm

    from navsim_bridge.paths import resolve_paths
    from navsim_bridge.scenes import load_split

    from diffadapter_agent.agent import DiffAdapterAgent
    from diffadapter_agent.model.diffusion import fit_pose_normalizer

    started = time.monotonic()
    info = init_distributed()
    device = resolve_device(cfg.device, info)
    torch.manual_seed(cfg.seed + 1000 * info.rank)
    paths = resolve_paths(cfg.data_root, cfg.maps_root, cfg.exp_root)
    split = load_split(cfg.split, paths.data_root, paths.devkit_root)
    out = Path(cfg.out)
    ckpt_dir = out / "checkpoints"
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2, default=str) + "\n")

    agent = DiffAdapterAgent(**dict(cfg.agent), device=str(device))
    agent.initialize()
    base = paths.exp_root if paths.exp_root is not None else out
    feature_root = Path(cfg.feature_cache) if cfg.feature_cache else base / "feature_cache" / split.name
    cache = FeatureCache(feature_root, agent.feature_fingerprint(), agent.feature_info())
    cams, frames = agent.camera_request()

    def cached_entries(which: Any, shard: Tuple[int, int] = (0, 1)) -> List[CacheEntry]:
        entries, failures = build_feature_cache(cache, which, paths, agent.build_features, cams, frames,
                                                max_scenes=cfg.max_scenes, shard=shard,
                                                progress=cfg.progress if info.is_main else False)
        if failures and info.is_main:
            print(f"feature cache: {len(failures)} scenes failed, e.g. {failures[0][0]}: {failures[0][1]}")
        return entries

    def all_entries(which: Any) -> List[CacheEntry]:
        if info.world_size > 1:  # every rank builds its share of the missing features, then all list them
            cached_entries(which, shard=(info.rank, info.world_size))
            _barrier(info)
        return cached_entries(which)

    entries = all_entries(split)
    if cfg.val_split:
        val_split = load_split(cfg.val_split, paths.data_root, paths.devkit_root)
        train_entries, val_entries = entries, all_entries(val_split)
    else:
        val_split = split
        train_entries, val_entries = hold_out_logs(entries, cfg.val_fraction, cfg.seed)
    if not train_entries:
        raise ValueError(f"split {split.name!r} gave no training scenes")
    train_set = FeatureDataset(cache, train_entries)
    val_set = FeatureDataset(cache, val_entries)

    accumulation, total_steps = schedule_length(cfg, len(train_set), info)
    ocfg = OptimConfig(lr=cfg.lr, min_lr=cfg.min_lr, warmup_steps=min(cfg.warmup_steps, max(total_steps - 1, 0)),
                       total_steps=total_steps, weight_decay=cfg.weight_decay, grad_clip=cfg.grad_clip)
    params = agent.trainable_parameters()
    optimizer = build_optimizer(params, ocfg)
    scheduler = build_scheduler(optimizer, ocfg)
    metrics = MetricLog(out / "metrics.jsonl", info.is_main)

    step, epoch, skip = 0, 0, 0
    if cfg.resume and (ckpt_dir / LATEST_FILE).exists():
        resumed = resolve_checkpoint(ckpt_dir)
        agent.load_weights(resumed)
        state = load_training_state(resumed, optimizer)
        step, epoch, skip = int(state["step"]), int(state["epoch"]), int(state.get("batches_in_epoch", 0))
        scheduler.last_epoch = step  # the next scheduler.step() sets lr_at(step + 1)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, ocfg)
        metrics.truncate_after(step)
        if info.is_main:
            print(f"resuming from {resumed} (step {step}/{total_steps})")
    elif agent.normalizer is None:  # a fresh run; an --init-checkpoint keeps the statistics it was trained with
        targets = torch.stack([cache.read(e)["target.trajectory"] for e in train_entries])
        agent.set_normalizer(fit_pose_normalizer(targets))
    broadcast_parameters(params, info)

    probe = None
    if cfg.pdms_every >= 0 and val_entries and info.is_main:
        scoring_dir = Path(cfg.scoring_cache) if cfg.scoring_cache else paths.default_cache_dir(val_split.name)
        try:
            probe = PDMSProbe.build(cache, val_entries, cfg.pdms_scenes, paths, val_split, scoring_dir)
        except Exception as err:  # the probe is a convenience; training goes on without it
            print(f"validation PDMS disabled: {type(err).__name__}: {err}")

    def save(batches_in_epoch: int) -> Path:
        name = f"step_{step:06d}"
        path = agent.save_checkpoint(ckpt_dir / name, optimizer=optimizer,
                                     trainer_state={"step": step, "epoch": epoch,
                                                    "batches_in_epoch": batches_in_epoch},
                                     meta={"split": split.name, "step": step, "total_steps": total_steps})
        write_latest(ckpt_dir, name)
        _prune_checkpoints(ckpt_dir, cfg.keep_last)
        return path

    def evaluate_now(record: Dict[str, Any], final: bool) -> None:
        if val_entries and (final or (cfg.val_every and step % cfg.val_every == 0)):
            record["val_loss"] = validation_loss(agent, val_set, cfg.batch_size, device)
        if probe is not None and (final or (cfg.pdms_every > 0 and step % cfg.pdms_every == 0)):
            record["val_pdms"] = probe(agent, cfg.batch_size)
        agent.train()

    bar = tqdm(total=total_steps, initial=step, unit="step", desc="diffadapter-train",
               disable=(None if cfg.progress is None else not cfg.progress) if info.is_main else True,
               dynamic_ncols=True)
    last_ckpt: Optional[Path] = None
    running, running_n, micro = 0.0, 0, 0
    memo: Optional[Dict[int, Any]] = {} if cfg.memo_condition else None
    stop = step >= total_steps
    agent.train()
    optimizer.zero_grad(set_to_none=True)
    while not stop:
        batches_in_epoch = 0
        for batch in _batches(train_set, agent.collate, cfg, info, epoch):
            batches_in_epoch += 1
            if batches_in_epoch <= skip:
                continue
            features, target = split_features_targets(batch)
            frozen = None
            if memo is not None:
                indices = [int(i) for i in batch[INDEX_KEY]]
                if any(i not in memo for i in indices):
                    memo.update(zip(indices, agent.frozen_condition(features)))
                frozen = [memo[i] for i in indices]
            with _autocast(device):
                loss = agent.denoising_loss(features, target, frozen=frozen)
            (loss / accumulation).backward()
            running += float(loss.detach())
            running_n += 1
            micro += 1
            if micro % accumulation:
                continue
            average_gradients(params, info)
            if ocfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, ocfg.grad_clip)
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            step += 1
            bar.update(1)
            out_of_time = cfg.max_minutes is not None and (time.monotonic() - started) / 60 > cfg.max_minutes
            final = step >= total_steps or _agree(out_of_time, info)
            if info.is_main and (step % cfg.log_every == 0 or final or (cfg.val_every and step % cfg.val_every == 0)):
                record = {"step": step, "epoch": epoch, "lr": optimizer.param_groups[0]["lr"],
                          "train_loss": running / max(running_n, 1),
                          "elapsed_s": round(time.monotonic() - started, 1)}
                running, running_n = 0.0, 0
                evaluate_now(record, final)
                metrics.add(record)
                bar.set_postfix({k: f"{v:.4g}" for k, v in record.items() if k in ("train_loss", "val_loss", "val_pdms")})
            if info.is_main and (final or step % cfg.save_every == 0):
                last_ckpt = save(batches_in_epoch)
            if final:
                _barrier(info)
                stop = True
                break
        skip = 0
        epoch += 1
    bar.close()
    curve = plot_history(metrics.history, out / "loss_curve.png") if info.is_main else None
    shutdown(info)
    if last_ckpt is None and info.is_main and (ckpt_dir / LATEST_FILE).exists():
        last_ckpt = resolve_checkpoint(ckpt_dir)
    return TrainResult(out, last_ckpt, step, metrics.history, curve, time.monotonic() - started)


def write_normalization(split_name: str, path: str, data_root: Optional[str] = None,
                        max_scenes: Optional[int] = None) -> Path:
    """Fit the pose normalisation on the logged future poses of a split (no images needed) and save it as JSON."""
    from navsim_bridge.paths import resolve_paths
    from navsim_bridge.scenes import SceneLoader

    from diffadapter_agent.model.diffusion import fit_pose_normalizer

    loader = SceneLoader.for_split_name(split_name, resolve_paths(data_root), max_scenes)
    poses = np.stack([loader.get_scene(t).get_future_trajectory(8) for t in loader.tokens])
    return fit_pose_normalizer(poses).save(path)
