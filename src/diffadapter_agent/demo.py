"""`diffadapter-demo`: the whole pipeline on the embedded default, on a CPU, in minutes.

1. writes the synthetic world (OpenScene logs, rendered CAM_F0 JPEGs, nuPlan GPKG maps, navtrain / navtest);
2. trains DiffAdapterVLA on a frozen VLM (`--backbone`: by default `mini`, the shipped mini driving-VLM that
   `diffadapter-pretrain-vlm` pretrained on a synthetic world of its own seed, K = 3 of its 6 layers; `tiny`, the
   randomly initialised toy Qwen3-VL of the unit tests; or a model directory) on synthetic navtrain with
   `diffadapter-train`'s loop; on a pretrained VLM also the same model with the paper's final-cache interface
   (`interface="final_only"`: the adapters outside the VLM, all reading its final layer), side by side in a
   second process; and NAVSIM's ego-status MLP baseline, all on the same scenes;
3. fine-tunes the agent with DiffGRPO on navtrain (one epoch; `--no-rft` skips it), the VLM still frozen;
4. runs `pdms-eval` on synthetic navtest for the trained agents, constant velocity, the ego-status MLP, log replay
   and PDM-Closed (the scoring caches of navtest and navtrain are built during stage 2, in the process that the
   final-cache baseline frees, or else where they are first needed);
5. prints one PDMS table with each trained agent's margin over the MLP, the loss curve and the BEV pictures' paths.

Every stage keeps its output under `--out` and is skipped or resumed when the demo runs again. The demo's
training settings differ from the paper's on purpose (docs/demo.md): a tiny model trained for minutes needs
a learning rate of 2e-3 rather than 1e-5, a short warm-up, wider adapters than `DiffAdapterConfig.tiny()`
(bottleneck 128), the frozen condition kept in memory (`--memo-condition`), which is exact and makes an
epoch ~20x cheaper on a CPU, and the current ego status given to the history encoder as numbers
(`ego_status_input=True`, an extension beyond the paper, docs/model.md): neither the toy VLM nor the mini-VLM was
taught to read the speed from the prompt text. On a backbone with scene slots (the shipped mini-VLM) the history
encoder also reads what the frozen VLM states there, as numbers (`slot_readout=True`, an extension beyond the
paper, docs/model.md); both DiffAdapter runs get it. Like the MLP baseline, the agent trains on all navtrain
scenes (no logs held out for a validation loss).
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import torch

from navsim_bridge.cache.runner import build_split_cache
from navsim_bridge.compare import Margin, paired_log_bootstrap, read_scores, split_logs
from navsim_bridge.eval_workers import shared_pool
from navsim_bridge.evaluate import EvalConfig, evaluate, format_summary_table
from navsim_bridge.paths import resolve_paths
from navsim_bridge.scenes import load_split
from navsim_bridge.synth import FrameOptions, WorldConfig, write_world
from pdms.parallel import die_with_parent

from .agent.baselines import EgoStatusMLPAgent, ego_status_training_data, fit_ego_status_mlp
from .model.backbone.processor import load_processor
from .model.backbone.slots import has_scene_slots
from .pretrain import shipped_model_dir
from .training.sft import TrainConfig, train

# (run name, pdms-eval agent): the two DiffAdapter runs share the agent class, their checkpoints differ
AGENTS = (("diffadapter", "diffadapter"), ("diffadapter_rft", "diffadapter"), ("final_cache", "diffadapter"),
          ("constant_velocity", "constant_velocity"), ("ego_status_mlp", "ego_status_mlp"),
          ("log_replay", "log_replay"), ("pdm_closed", "pdm_closed"))
TRAINED = ("diffadapter", "diffadapter_rft", "final_cache")  # runs of this demo, evaluated when they exist
LABELS = {"diffadapter": "DiffAdapterVLA (trained)", "diffadapter_rft": "DiffAdapterVLA (SFT + DiffGRPO)",
          "final_cache": "final-cache, outside VLM (trained)",
          "constant_velocity": "constant velocity", "ego_status_mlp": "ego-status MLP (trained)",
          "log_replay": "log replay (privileged)", "pdm_closed": "PDM-Closed (privileged)"}
MINI = "mini"  # the shipped pretrained mini driving-VLM (diffadapter_agent/pretrain/mini_vlm)


def resolve_backbone(name: str) -> str:
    """"mini" -> the shipped model directory; "tiny" and paths are returned as given."""
    if name != MINI:
        return name
    return str(shipped_model_dir())


@dataclass(frozen=True)
class DiffGRPORecipe:
    """DiffGRPO after SFT (the demo's stage 3 with `epochs=1`, and the trend study's `diffgrpo` run with these
    defaults): the settings of scripts/rft_experiment.py (DDIM chains, eta 1, std floor 0.04, reward weights 5:5:2,
    BC 0.1, eps-MSE anchor 0.05), with the camera, the world's seed as the RFT seed and the frozen-VLM caches kept
    across steps. The runs of docs/mini-vlm.md ("SFT + DiffGRPO") were made with exactly these settings. The
    learning rate follows a cosine over the run's steps (epochs x navtrain / scenes_per_step, or `steps`)."""

    epochs: int = 2  # passes over navtrain
    steps: Optional[int] = None  # step cap (None: all epochs)
    scenes_per_step: int = 8
    group_size: int = 8  # G samples per scene
    lr: float = 1e-4
    min_lr: float = 1e-5

    def __post_init__(self) -> None:
        for name in ("epochs", "scenes_per_step", "group_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"--rft-{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.group_size < 2:
            raise ValueError(f"--rft-group-size must be >= 2 (GRPO normalises within a group), got {self.group_size}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"--rft-steps must be >= 1, got {self.steps}")

    def cli_flags(self, seed: int) -> List[str]:
        """The `diffadapter-rft` flags of this recipe (besides the paths)."""
        flags = ["--split", "navtrain", "--epochs", str(self.epochs), "--scenes-per-step", str(self.scenes_per_step),
                 "--group-size", str(self.group_size), "--lr", f"{self.lr!r}", "--min-lr", f"{self.min_lr!r}",
                 "--seed", str(seed), "--condition-cache-scenes", "100000", "--chain-method", "ddim", "--eta", "1",
                 "--min-std", "0.04", "--bc-weight", "0.1", "--ref-weight", "0.05", "--reward-weights", "5,5,2"]
        return flags + (["--max-steps", str(self.steps)] if self.steps is not None else [])

    def run_config(self, seed: int, sft: Path, data_root: Path, exp_root: Path, out: Path,
                   progress: Optional[bool] = None):
        """The `RunConfig` that `diffadapter-rft` builds from `cli_flags`: the documented command line and the
        run are one config."""
        from .training.rft_cli import build_parser, config_from_args

        argv = ["--sft-checkpoint", str(sft), "--data-root", str(data_root), "--exp-root", str(exp_root),
                "--out", str(out), *self.cli_flags(seed)]
        return replace(config_from_args(build_parser().parse_args(argv)), progress=progress)


@dataclass(frozen=True)
class DemoConfig:
    out: str = "diffadapter-demo"
    scenes: int = 700  # scenes of the synthetic world (navtrain + navtest)
    frames_per_log: int = 20  # 2 Hz frames per log: short logs give many different situations
    seed: int = 0
    image_width: int = 640  # [px] CAM_F0
    image_height: int = 360  # [px]
    # "mini" (the shipped mini driving-VLM, pretrained by this project on a world of its own; docs/mini-vlm.md),
    # "tiny" (the randomly initialised toy VLM of the unit tests) or a model directory
    backbone: str = "mini"
    train_steps: int = 1500  # optimizer steps of each DiffAdapter agent
    batch_size: int = 32
    lr: float = 2e-3
    min_lr: float = 1e-4
    warmup_steps: int = 50
    adapter_dim: int = 128  # DiffAdapter bottleneck of the tiny agent (DiffAdapterConfig.tiny() has 32)
    history_mlp_ratio: float = 2.0  # history-encoder MLP width, x the VLM hidden size (64)
    num_late_layers: int = 3  # K
    history_scale: float = 0.1  # history x, y in units of 10 m for the history encoder (see DiffAdapterAgent)
    ego_status_input: bool = True  # current velocity/acceleration/command as numbers into g_t (not in the paper)
    # what the frozen VLM states at its scene slots, as numbers into g_t (not in the paper; docs/model.md); None: on
    # when the backbone's tokenizer has the slots (the shipped mini-VLM), off otherwise
    slot_readout: Optional[bool] = None
    # share of navtrain logs held out for a validation loss; 0: the agent trains on all navtrain scenes, as the MLP
    val_fraction: float = 0.0
    mlp_epochs: int = 200
    # Adam lr of the ego-status MLP: 3e-4 trained it better than 1e-3 on both the demo's navtest and a fresh
    # world's (docs/mini-vlm.md, "Is the MLP trained well?"); NAVSIM's own default is 1e-4 for 100 epochs
    mlp_lr: float = 3e-4
    # processes: world writing, pdms-eval workers, and the two DiffAdapter trainings side by side (one torch thread
    # each) on a pretrained backbone
    workers: int = 2
    plots: int = 2  # BEV pictures of the K best and K worst navtest scenes of the trained agent
    progress: Optional[bool] = None
    # DiffGRPO after the agent's SFT, evaluated as one more row: one epoch of the study's recipe (66 steps on the
    # demo's navtrain; docs/demo.md); None: SFT only (`--no-rft`)
    rft: Optional[DiffGRPORecipe] = DiffGRPORecipe(epochs=1)

    def __post_init__(self) -> None:  # bad values fail here, not after minutes of world writing and training
        for name in ("scenes", "train_steps", "batch_size", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.plots < 0:
            raise ValueError(f"--plots must be >= 0, got {self.plots}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"--lr must be a positive number, got {self.lr}")


def _stage(name: str) -> float:
    print(f"\n== {name}", flush=True)
    return time.monotonic()


def _done(start: float) -> None:
    print(f"   ({time.monotonic() - start:.0f} s)", flush=True)


def write_world_stage(cfg: DemoConfig, data_root: Path) -> None:
    if (data_root / "world.json").exists():
        manifest = json.loads((data_root / "world.json").read_text())
        print(f"   reusing {data_root}: navtrain {manifest['scenes']['navtrain']} scenes, "
              f"navtest {manifest['scenes']['navtest']} scenes")
        return
    manifest = write_world(data_root, WorldConfig(n_scenes=cfg.scenes, seed=cfg.seed,
                                                  frames_per_log=cfg.frames_per_log, workers=cfg.workers,
                                                  frames=FrameOptions(cfg.image_width, cfg.image_height)))
    print(f"   wrote {manifest['n_logs']} logs to {data_root}: navtrain {manifest['scenes']['navtrain']} scenes, "
          f"navtest {manifest['scenes']['navtest']} scenes")


def agent_settings(cfg: DemoConfig, interface: str = "inside", model: Optional[Mapping[str, Any]] = None) -> dict:
    """`DiffAdapterAgent` keyword arguments of the demo's agents; `model` overrides `DiffAdapterConfig` fields (the
    paper's ablation switches, scripts of the studies: `diffadapter_agent.paper_trends`)."""
    backbone = resolve_backbone(cfg.backbone)
    slots = cfg.slot_readout if cfg.slot_readout is not None else backbone_has_slots(backbone)
    model = {"adapter_dim": cfg.adapter_dim, "history_mlp_ratio": cfg.history_mlp_ratio,
             "num_late_layers": cfg.num_late_layers, "ego_status_input": cfg.ego_status_input,
             "slot_readout": slots, "interface": interface, **dict(model or {})}
    settings = {"seed": cfg.seed, "history_scale": cfg.history_scale, "model": model}
    if cfg.backbone != "tiny":
        model.update(adapter_heads=4, timestep_embed_dim=32)  # DiffAdapterConfig.tiny()'s, not the 8B paper's
        settings["backbone"] = backbone
    return settings


def backbone_has_slots(backbone: str) -> bool:
    """Whether a backbone ("tiny" or a local model directory) has the scene-slot tokens in its tokenizer."""
    if backbone == "tiny" or not Path(backbone).is_dir():
        return False
    return has_scene_slots(load_processor(backbone, local_files_only=True).tokenizer)


def train_agent_stage(cfg: DemoConfig, data_root: Path, run_dir: Path, interface: str = "inside",
                      exp_root: Optional[Path] = None, model: Optional[Mapping[str, Any]] = None) -> Path:
    """Train one DiffAdapter agent with the demo's recipe into `run_dir` (resumes there); the feature cache lives
    below `exp_root` (default: two levels above `run_dir`, the demo's `--out`)."""
    result = train(TrainConfig(
        split="navtrain", data_root=str(data_root),
        exp_root=str(exp_root if exp_root is not None else run_dir.parent.parent), out=str(run_dir),
        val_fraction=cfg.val_fraction,
        max_steps=cfg.train_steps, batch_size=cfg.batch_size,
        global_batch=cfg.batch_size, lr=cfg.lr, min_lr=cfg.min_lr, warmup_steps=cfg.warmup_steps,
        val_every=max(cfg.train_steps // 5, 1), pdms_every=-1, save_every=max(cfg.train_steps // 3, 1),
        log_every=25, memo_condition=True, seed=cfg.seed, progress=cfg.progress,
        agent=agent_settings(cfg, interface, model)))
    last = result.history[-1] if result.history else {}
    print(f"   {result.steps} steps, train loss {last.get('train_loss', float('nan')):.3f}, "
          + (f"val loss {last['val_loss']:.3f}" if "val_loss" in last else "no held-out logs")
          + f"; curve {result.curve}")
    if result.checkpoint is None:
        raise RuntimeError("training wrote no checkpoint")
    return run_dir


def _training_process(parent_pid: int) -> None:
    die_with_parent(parent_pid)  # a killed demo leaves no training behind
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C: the demo ends the pool, a rerun resumes the runs
    torch.set_num_threads(1)


def scoring_caches_stage(data_root: Path, exp_root: Path, splits: Sequence[str], workers: int = 1) -> None:
    """The PDMS scoring caches of `splits` below `exp_root`, built in this process or `workers` forked ones
    (resumable): what DiffGRPO and `pdms-eval` would otherwise build first. A cache does not depend on the
    process that builds it."""
    paths = resolve_paths(str(data_root), None, str(exp_root))
    for name in splits:
        split = load_split(name, paths.data_root, paths.devkit_root)
        build_split_cache(split, paths.log_dir(split.data_split), paths.require_maps_root(),
                          paths.default_cache_dir(split.name), workers=workers, progress=False)


def train_agents_stage(cfg: DemoConfig, data_root: Path, out: Path) -> Dict[str, Path]:
    """The DiffAdapter agent and, on a pretrained backbone, the final-cache baseline (the same recipe, the adapters
    outside the VLM). With `workers` >= 2 the two train side by side in two processes of one torch thread each:
    on two cores that finishes both sooner than one after the other with two threads each (docs/demo.md). The
    baseline's steps are cheaper, so its process then builds the scoring caches of navtrain (for DiffGRPO) and
    navtest while the agent finishes. A failed or interrupted run ends the other; each is reproducible from its seed
    and resumes in its folder."""
    runs = {"diffadapter": ("inside", out / "runs" / "diffadapter")}
    if cfg.backbone != "tiny":  # reading a random VLM from outside says nothing about interfaces
        runs["final_cache"] = ("final_only", out / "runs" / "final-cache")
    if len(runs) == 1 or cfg.workers < 2:
        return {name: train_agent_stage(cfg, data_root, run, interface=interface)
                for name, (interface, run) in runs.items()}
    print("   training the DiffAdapter agent and the final-cache baseline side by side (progress: the agent's); then "
          "the baseline's process builds the scoring caches", flush=True)
    quiet = replace(cfg, progress=False)
    pool = mp.get_context("spawn").Pool(len(runs), initializer=_training_process, initargs=(os.getpid(),))
    try:
        pending = {name: pool.apply_async(train_agent_stage, (cfg if name == "diffadapter" else quiet, data_root, run,
                                                              interface)) for name, (interface, run) in runs.items()}
        splits = (["navtrain"] if cfg.rft is not None else []) + ["navtest"]
        caches = pool.apply_async(scoring_caches_stage, (data_root, out, splits))  # runs once a training is done
        done = {name: result.get() for name, result in pending.items()}
        caches.get()
    except BaseException:  # Ctrl-C or a failed run: end the other training now (a rerun resumes both)
        pool.terminate()
        raise
    finally:
        pool.close()
        pool.join()
    return done


def rft_stage(cfg: DemoConfig, data_root: Path, out: Path, sft: Path) -> Path:
    """DiffGRPO (`cfg.rft`) from the agent's SFT run `sft` into `runs/diffadapter-rft` (resumes there, a finished
    run is kept) with `workers` torch threads; returns its checkpoint. The scoring caches of navtrain are built
    below `out` on first use, in `workers` processes."""
    from .training.rft.run import run_rft

    if cfg.rft is None:
        raise ValueError("rft_stage needs a DiffGRPO recipe (cfg.rft)")
    run = replace(cfg.rft.run_config(cfg.seed, sft, data_root, out, out / "runs" / "diffadapter-rft", cfg.progress),
                  cache_workers=cfg.workers)  # the scoring caches do not depend on how many processes build them
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.workers)  # the result depends on --workers, not on the machine's cores
    try:
        result = run_rft(run)
    finally:
        torch.set_num_threads(threads)
    if result.checkpoint is None:
        raise RuntimeError("DiffGRPO wrote no checkpoint")
    summary = result.summary or {}
    first, last = summary.get("reward_first_epoch"), summary.get("reward_last_epoch")
    print(f"   {summary.get('steps', result.steps)} DiffGRPO steps of {cfg.rft.scenes_per_step} scenes x "
          f"G = {cfg.rft.group_size}" + (f", navtrain reward {first:.3f} (first epoch) -> {last:.3f} (last)"
                                          if first is not None and last is not None else ""))
    return Path(result.checkpoint)


def train_mlp_stage(cfg: DemoConfig, data_root: Path, ckpt: Path) -> Path:
    if (ckpt / "model.safetensors").exists():
        print(f"   reusing {ckpt}")
        return ckpt
    torch.manual_seed(cfg.seed)
    x, y = ego_status_training_data("navtrain", str(data_root))
    agent = EgoStatusMLPAgent(lr=cfg.mlp_lr)
    losses = fit_ego_status_mlp(agent, x, y, epochs=cfg.mlp_epochs, batch_size=64, seed=cfg.seed)
    agent.save(str(ckpt), meta={"split": "navtrain", "scenes": len(x), "epochs": cfg.mlp_epochs,
                                  "lr": cfg.mlp_lr})
    print(f"   {len(x)} scenes, {cfg.mlp_epochs} epochs, lr {cfg.mlp_lr:g}, L1 {losses[0]:.3f} -> {losses[-1]:.3f}")
    return ckpt


def evaluate_stage(cfg: DemoConfig, data_root: Path, exp_root: Path, checkpoints: Dict[str, Path]) -> tuple:
    """pdms-eval on navtest of every agent; with `workers` >= 2 one pool of that many processes runs them all, one
    agent after the other (each process starts and imports torch once, not once per agent)."""
    summaries, pictures, csvs = {}, [], {}
    with shared_pool(cfg.workers) as pool:
        for name, agent in AGENTS:
            if name in TRAINED and name not in checkpoints:
                continue
            result = evaluate(EvalConfig(
                split="navtest", agent=agent, checkpoint=str(checkpoints[name]) if name in checkpoints else None,
                data_root=str(data_root), exp_root=str(exp_root), workers=cfg.workers,
                out=str(exp_root / "pdms_eval" / f"{name}-navtest"),  # the two DiffAdapter runs share a class
                plots=cfg.plots if name == "diffadapter" else 0, progress=cfg.progress), pool=pool)
            summaries[LABELS[name]] = result.summary
            csvs[name] = result.csv_path
            pictures.extend(result.plots)
            print(f"   {LABELS[name]}: PDMS {100 * result.summary['PDMS']:.1f} ({result.csv_path})", flush=True)
    return summaries, pictures, csvs


def margins_over_mlp(data_root: Path, csvs: Dict[str, Path], seed: int = 0) -> Dict[str, Margin]:
    """PDMS margin of each trained DiffAdapter run over the ego-status MLP on the same navtest scenes, with a
    log-level bootstrap 95 % interval (navsim_bridge.compare)."""
    logs = split_logs(data_root, "navtest")
    mlp = read_scores(csvs["ego_status_mlp"])
    return {name: paired_log_bootstrap(read_scores(csvs[name]), mlp, logs, seed=seed)
            for name in TRAINED if name in csvs}


def run_demo(cfg: DemoConfig) -> Dict[str, dict]:
    started = time.monotonic()
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    data_root = out / "data"
    of = 5 if cfg.rft is not None else 4  # stages
    stages = iter(range(1, of + 1))
    t = _stage(f"{next(stages)}/{of} synthetic world -> {data_root}")
    write_world_stage(cfg, data_root)
    _done(t)
    t = _stage(f"{next(stages)}/{of} training DiffAdapterVLA on the frozen {cfg.backbone} VLM on synthetic navtrain"
               + ("" if cfg.backbone == "tiny" else ", and the final-cache baseline (adapters outside the same VLM)"))
    checkpoints = train_agents_stage(cfg, data_root, out)
    agent_run = checkpoints["diffadapter"]
    _done(t)
    if cfg.rft is not None:
        t = _stage(f"{next(stages)}/{of} DiffGRPO on synthetic navtrain from the agent's SFT checkpoint")
        checkpoints["diffadapter_rft"] = rft_stage(cfg, data_root, out, agent_run)
        _done(t)
    t = _stage(f"{next(stages)}/{of} training the ego-status MLP baseline on synthetic navtrain")
    mlp = train_mlp_stage(cfg, data_root, out / "runs" / "ego-status-mlp")
    _done(t)
    t = _stage(f"{next(stages)}/{of} pdms-eval --split navtest for the trained agents and the baselines")
    checkpoints["ego_status_mlp"] = mlp
    summaries, pictures, csvs = evaluate_stage(cfg, data_root, out, checkpoints)
    margins = margins_over_mlp(data_root, csvs, cfg.seed)
    _done(t)
    print("\nPDMS on synthetic navtest (percent):\n")
    print(format_summary_table(summaries))
    print()
    for name, margin in margins.items():
        print(f"{LABELS[name]} - ego-status MLP: PDMS {margin.format()}")
    print(f"\nloss curve: {agent_run / 'loss_curve.png'}")
    for path in pictures:
        print(f"picture: {path}")
    total = time.monotonic() - started
    print(f"\ndemo finished in {total / 60:.1f} min; outputs in {out}")
    (out / "demo_summary.json").write_text(json.dumps({"minutes": total / 60, "seed": cfg.seed,
                                                       "backbone": cfg.backbone,
                                                       "rft": asdict(cfg.rft) if cfg.rft is not None else None,
                                                       "summaries": summaries,
                                                       "margins_over_mlp": {k: asdict(m) for k, m in margins.items()},
                                                       "pictures": [str(p) for p in pictures]}, indent=2) + "\n")
    return summaries


def build_parser() -> argparse.ArgumentParser:
    d = DemoConfig()
    p = argparse.ArgumentParser(prog="diffadapter-demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=d.out, help="output folder; re-running resumes (default: %(default)s)")
    p.add_argument("--scenes", type=int, default=d.scenes, help="scenes of the synthetic world (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="world and training seed (default: %(default)s)")
    p.add_argument("--backbone", default=d.backbone,
                   help="frozen VLM: 'mini' (the shipped mini driving-VLM, pretrained on a world of its own), 'tiny' "
                        "(the randomly initialised toy VLM; no final-cache baseline) or a Hugging Face model directory "
                        "(default: %(default)s)")
    p.add_argument("--train-steps", type=int, default=d.train_steps,
                   help="optimizer steps of each DiffAdapter agent (default: %(default)s)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="scenes per step (default: %(default)s)")
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate of the tiny agent (default: %(default)s)")
    p.add_argument("--workers", type=int, default=d.workers,
                   help="processes for the world, the evaluation and, on a pretrained backbone, the two trainings side "
                        "by side; torch threads of DiffGRPO (default: %(default)s)")
    p.add_argument("--plots", type=int, default=d.plots, help="BEV pictures of the K best/worst scenes (default: 2)")
    p.add_argument("--no-slot-readout", action="store_true",
                   help="do not read the VLM's scene-slot answers into g_t (default: read them when it has slots)")
    p.add_argument("--no-rft", action="store_true",
                   help="SFT only: no DiffGRPO stage and no 'SFT + DiffGRPO' row (default: after SFT, DiffGRPO "
                        "fine-tunes the agent on navtrain, 8 scenes x G = 8 per step, and is evaluated as one more "
                        "row)")
    p.add_argument("--rft-epochs", type=int, default=None,
                   help=f"passes of DiffGRPO over navtrain (default: {d.rft.epochs if d.rft else 1}; the trend "
                        f"study's DiffGRPO run makes {DiffGRPORecipe().epochs})")
    p.add_argument("--rft-steps", type=int, default=None,
                   help="stop DiffGRPO after this many steps; its learning-rate schedule spans them (default: all "
                        "its epochs)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.no_rft and (args.rft_steps is not None or args.rft_epochs is not None):
            raise ValueError("--rft-epochs and --rft-steps set DiffGRPO, which --no-rft turns off")
        recipe = DemoConfig.rft if args.rft_epochs is None else replace(DemoConfig.rft, epochs=args.rft_epochs)
        cfg = DemoConfig(out=args.out, scenes=args.scenes, seed=args.seed, backbone=args.backbone,
                         train_steps=args.train_steps, batch_size=args.batch_size, lr=args.lr,
                         workers=args.workers, plots=args.plots, progress=False if args.no_progress else None,
                         slot_readout=False if args.no_slot_readout else None,
                         rft=None if args.no_rft else replace(recipe, steps=args.rft_steps))
        run_demo(cfg)
    except KeyboardInterrupt:
        print("diffadapter-demo: interrupted; run it again to continue where it stopped", file=sys.stderr)
        return 130
    except (ValueError, KeyError, OSError, RuntimeError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"diffadapter-demo: error: {message}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
