"""`diffadapter-paper-trends`: the paper's studies on the synthetic world with the frozen pretrained mini-VLM.

It first writes, for each seed, a synthetic world of that seed (as `diffadapter-demo --seed S` does) and its
scoring caches. For each seed it then trains the demo's DiffAdapter agent (the reference, "full") and the
studies' variants on its navtrain with the demo's recipe, evaluates every run on its navtest with `pdms-eval`
(one pool of `--workers` processes for all the evaluations), and writes a report (Markdown, PNG plots beside it
and a JSON summary) with the paper's numbers beside ours:

  baseline    the agent, the final-cache baseline (and DiffGRPO) against NAVSIM's ego-status MLP trained on the
              same navtrain: not a paper table, the embedded default's goal (>= 5 PDMS above it, interval > 0)
  ablation    no DiffAdapter + no history encoder vs the full model            (paper 58.2 -> 86.9)
  interfaces  final-cache < late-layer conditions outside < inside the VLM     (paper 80.2 < 85.2 < 86.9)
  k_sweep     K late layers (reference: the demo's K = 3 of the mini-VLM's 6 layers; the paper's best is
              K = 12 of 36)
  denoising   1 / 5 / 10 deterministic steps on the full model's checkpoint    (paper 1.92 / 87.00 / 87.07)
  diffgrpo    DiffGRPO from the full model (SFT), with the camera              (paper 88.3 -> 90.3)

Differences to each study's reference are paired log-level bootstrap 95 % intervals (navsim_bridge.compare),
pooled over the seeds' worlds; a trend "reproduces" when its interval excludes 0 in the paper's direction, and the
goal over the MLP is "met" when the pooled margin is at least GOAL_MARGIN with its interval above 0.

Every run is a step budget and reproducible from its seed. Each (seed, run) works in
`<out>/seed-S/runs/<run>.partial/` and becomes `<out>/seed-S/runs/<run>/` by one rename when its evaluation is
written, so a rerun skips finished runs, resumes the unfinished one (training and evaluation resume) and a kill
loses at most the run in progress. A run shared by several studies (the full model is every study's
reference) is trained once.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from pdms.atomic_files import atomic_path, atomic_write_text

from navsim_bridge.compare import pooled, read_scores, split_logs
from navsim_bridge.eval_workers import shared_pool

from .demo import (DemoConfig, DiffGRPORecipe, resolve_backbone, scoring_caches_stage, train_agent_stage,
                   train_mlp_stage, write_world_stage)
from .model.checkpoint import directory_checksum

STUDIES = ("baseline", "ablation", "interfaces", "k_sweep", "denoising", "diffgrpo")
MLP = "ego_status_mlp"  # the baseline study's reference run
REFERENCE = "full"  # the demo's agent: inside the VLM, K late layers, DiffAdapters + history encoder, 5 steps

# verdicts of one comparison (see `verdict`)
REPRODUCES, OPPOSITE, UNRESOLVED, CONSISTENT, DIFFERS = ("reproduces", "opposite", "unresolved", "consistent",
                                                         "differs")


# ------------------------------------------------------------------------------------------------ the studies


@dataclass(frozen=True)
class Run:
    """One trained or evaluated variant (per seed). kind: "sft" (train + evaluate), "eval" (evaluate `source`'s
    checkpoint with another sampler), "rft" (DiffGRPO from `source`'s checkpoint, then evaluate), "mlp" (NAVSIM's
    ego-status MLP with the demo's recipe, then evaluate)."""

    name: str
    kind: str = "sft"
    model: Mapping[str, Any] = field(default_factory=dict)  # DiffAdapterConfig overrides of the demo's agent
    sampler_steps: Optional[int] = None  # deterministic denoising steps at evaluation (None: the agent's 5)
    source: Optional[str] = None  # run whose checkpoint an "eval" / "rft" run starts from


@dataclass(frozen=True)
class Row:
    run: str  # Run.name
    label: str
    paper: Optional[float]  # the paper's PDMS of this row (percent), None when the paper has no such row


@dataclass(frozen=True)
class Comparison:
    run: str  # compared run
    reference: str  # run it is compared to (paired, same scenes)
    expected: str  # the paper's direction of run - reference: "<", ">" or "=" (no difference)
    paper_delta: Optional[float]  # the paper's PDMS difference (points); None where the paper has no figure


@dataclass(frozen=True)
class Study:
    name: str
    title: str
    paper_source: str  # where the paper's numbers are
    rows: Tuple[Row, ...]
    comparisons: Tuple[Comparison, ...]
    note: str = ""
    goal: bool = False  # comparisons against a baseline judged by `goal_verdict`, not a paper trend


PAPER_K = {4: 73.0, 8: 84.1, 12: 86.9, 16: 82.1, 20: 81.1}  # the paper's late-layer span table (of 36 layers)
PAPER_DEPTH = 36


def paper_k_pdms(share: float) -> Optional[float]:
    """The paper's PDMS at K = `share` x 36 layers, linearly interpolated in its K table; None outside 4..20."""
    k = share * PAPER_DEPTH
    ks = sorted(PAPER_K)
    if not ks[0] - 1e-9 <= k <= ks[-1] + 1e-9:
        return None
    for lo, hi in zip(ks, ks[1:]):
        if k <= hi + 1e-9:
            return PAPER_K[lo] + (PAPER_K[hi] - PAPER_K[lo]) * (k - lo) / (hi - lo)
    return PAPER_K[ks[-1]]


def paper_k_direction(k: int, reference_k: int, depth: int) -> str:
    """The paper's direction of PDMS(K = k) - PDMS(K = reference_k) at the same shares of the depth: from its K
    table where both shares are in it; outside it (below 4 or beyond 20 of 36) the paper's rise to K = 12 and its
    decline after it are taken to go on, so the share farther from 12 of 36 is expected lower."""
    ours, ref = paper_k_pdms(k / depth), paper_k_pdms(reference_k / depth)
    if ours is None or ref is None:
        ours, ref = -abs(k / depth - 12 / PAPER_DEPTH), -abs(reference_k / depth - 12 / PAPER_DEPTH)
    return ">" if ours > ref else "<" if ours < ref else "="


def k_run(k: int, reference_k: int) -> str:
    return REFERENCE if k == reference_k else f"k{k}"


def studies(k_values: Sequence[int], reference_k: int, depth: int, names: Sequence[str] = STUDIES
            ) -> Dict[str, Study]:
    """The six studies; the K sweep over `k_values` with the reference K (`reference_k` of `depth` layers). The
    baseline study holds the DiffGRPO run when `names` (the studies run) has it."""
    k_rows = tuple(Row(k_run(k, reference_k), f"K = {k} ({k / depth:.2f} of depth)", paper_k_pdms(k / depth))
                   for k in sorted(set(k_values) | {reference_k}))
    ref_paper = paper_k_pdms(reference_k / depth)

    def paper_delta(k: int) -> Optional[float]:
        value = paper_k_pdms(k / depth)
        return None if value is None or ref_paper is None else value - ref_paper

    k_cmp = tuple(Comparison(k_run(k, reference_k), REFERENCE, paper_k_direction(k, reference_k, depth),
                             paper_delta(k))
                  for k in sorted(set(k_values)) if k != reference_k)
    baseline_rows = (Row("final_cache", "final-cache condition only (outside)", None),
                     Row(REFERENCE, "DiffAdapterVLA, inside the late layers (full)", None))
    if "diffgrpo" in names:
        baseline_rows += (Row("diffgrpo", "DiffAdapterVLA, SFT + DiffGRPO", None),)
    return {
        "baseline": Study(
            "baseline", "Against the ego-status MLP (the embedded default's goal, not a paper table)",
            "none (the paper has no ego-status MLP; its rows are in the other studies)",
            (Row(MLP, "ego-status MLP (NAVSIM's baseline)", None),) + baseline_rows,
            tuple(Comparison(row.run, MLP, ">", None) for row in baseline_rows),
            note=f"The goal (issue 12): at least {GOAL_MARGIN:g} PDMS above NAVSIM's ego-status MLP, pooled over "
                 "the worlds, with the interval above 0. The MLP reads only the ego velocity, acceleration and "
                 "driving command; in each seed's world it trains on the same navtrain as the DiffAdapter runs, "
                 "with the demo's MLP recipe (`DemoConfig.mlp_epochs`, `mlp_lr`) and the seed's seed.",
            goal=True),
        "ablation": Study(
            "ablation", "No DiffAdapter and no history encoder vs the full model",
            "component ablation table, rows 1 and 4",
            (Row("no_adapter_history", "no DiffAdapter, no history encoder", 58.2),
             Row(REFERENCE, "full (DiffAdapters + history encoder)", 86.9)),
            (Comparison("no_adapter_history", REFERENCE, "<", 58.2 - 86.9),),
            note="Without the history encoder there is no g_t, so the ego-status numbers (`ego_status_input`, an "
                 "extension of ours, docs/model.md) leave with it; the ablated agent reads the ego status only as "
                 "prompt text, as the paper's does."),
        "interfaces": Study(
            "interfaces", "Interfaces: final-cache < late-layer conditions outside < inside the VLM",
            "interface comparison table",
            (Row("final_cache", "final-cache condition only (outside)", 80.2),
             Row("outside_late", "late-layer conditions, trajectory outside", 85.2),
             Row(REFERENCE, "inside the late layers (full)", 86.9)),
            (Comparison("final_cache", REFERENCE, "<", 80.2 - 86.9),
             Comparison("outside_late", REFERENCE, "<", 85.2 - 86.9),
             Comparison("final_cache", "outside_late", "<", 80.2 - 85.2))),
        "k_sweep": Study(
            "k_sweep", f"Number of late layers K (reference K = {reference_k} of {depth})", "late-layer span table",
            k_rows, k_cmp,
            note=f"The paper's best K is 12 of 36 layers, a third of the depth; here K = {reference_k} of {depth}. "
                 "Its table: " + ", ".join(f"K = {k} {v}" for k, v in PAPER_K.items()) + ". The paper column "
                 "interpolates it linearly at the same share of the depth (K = 36 k / L); a share beyond 20 of 36 "
                 "has no paper value. The expected direction of each K against the reference follows the paper's "
                 "values at the two shares; beyond its table the paper's decline after K = 12 is taken to go on."),
        "denoising": Study(
            "denoising", "Deterministic denoising steps on the same checkpoint", "denoising-step table",
            (Row("steps1", "1 step", 1.92), Row(REFERENCE, "5 steps (full)", 87.00),
             Row("steps10", "10 steps", 87.07)),
            (Comparison("steps1", REFERENCE, "<", 1.92 - 87.00),
             Comparison("steps10", REFERENCE, "=", 87.07 - 87.00))),
        "diffgrpo": Study(
            "diffgrpo", "DiffGRPO after SFT, with the camera", "main table, DiffAdapterVLA-SFT / -RFT",
            (Row(REFERENCE, "SFT (full)", 88.3), Row("diffgrpo", "SFT + DiffGRPO", 90.3)),
            (Comparison("diffgrpo", REFERENCE, ">", 90.3 - 88.3),)),
    }


def runs_of(names: Sequence[str], k_values: Sequence[int], reference_k: int) -> Dict[str, Run]:
    """The runs the chosen studies need, in the order they are made (sources first)."""
    runs = {REFERENCE: Run(REFERENCE)}
    if "baseline" in names:
        runs[MLP] = Run(MLP, kind="mlp")
    if "denoising" in names:  # evaluations only: cheapest first
        runs["steps1"] = Run("steps1", kind="eval", sampler_steps=1, source=REFERENCE)
        runs["steps10"] = Run("steps10", kind="eval", sampler_steps=10, source=REFERENCE)
    if "interfaces" in names or "baseline" in names:
        runs["final_cache"] = Run("final_cache", model={"interface": "final_only"})
    if "interfaces" in names:
        runs["outside_late"] = Run("outside_late", model={"interface": "outside_late"})
    if "ablation" in names:
        runs["no_adapter_history"] = Run("no_adapter_history", model={
            "use_adapters": False, "use_history_encoder": False, "ego_status_input": False, "slot_readout": False})
    if "diffgrpo" in names:
        runs["diffgrpo"] = Run("diffgrpo", kind="rft", source=REFERENCE)
    if "k_sweep" in names:
        for k in sorted(set(k_values)):
            if k != reference_k:
                runs[f"k{k}"] = Run(f"k{k}", model={"num_late_layers": k})
    return runs


# ------------------------------------------------------------------------------------------------ the verdict


GOAL_MARGIN = 5.0  # [PDMS points] the goal over the ego-status MLP (issue 12)
GOAL_MET, GOAL_SHORT, GOAL_NOT_ABOVE = "goal met", "above, short of the goal", "not above"
MIN_LOGS = 2  # a bootstrap over fewer logs has no spread: no verdict beyond UNRESOLVED


def verdict(low: float, high: float, expected: str, logs: int) -> str:
    """The verdict of one comparison from its 95 % interval [low, high] of run - reference over `logs` logs.

    "<" / ">": REPRODUCES when the interval excludes 0 on the paper's side, OPPOSITE when it excludes 0 on the
    other side, else UNRESOLVED (within noise). "=" (the paper saw no difference): CONSISTENT when the interval
    holds 0, else DIFFERS. Fewer than MIN_LOGS logs: UNRESOLVED whatever the interval (one log cannot be
    resampled, so its interval is a point)."""
    if not (math.isfinite(low) and math.isfinite(high)) or low > high:
        raise ValueError(f"not an interval: [{low}, {high}]")
    if expected not in ("<", ">", "="):
        raise ValueError(f"expected must be '<', '>' or '=', got {expected!r}")
    if logs < MIN_LOGS:
        return UNRESOLVED
    if expected == "=":
        return CONSISTENT if low <= 0.0 <= high else DIFFERS
    sign = -1.0 if expected == "<" else 1.0
    if sign * low > 0.0 and sign * high > 0.0:
        return REPRODUCES
    if sign * low < 0.0 and sign * high < 0.0:
        return OPPOSITE
    return UNRESOLVED


def goal_verdict(mean: float, low: float, high: float, logs: int) -> str:
    """The goal over a baseline from the pooled margin `mean` [low, high] (score units): GOAL_MET when the mean is
    at least GOAL_MARGIN points and the interval lies above 0, GOAL_SHORT when only the interval does, else
    GOAL_NOT_ABOVE (also with fewer than MIN_LOGS logs: no interval)."""
    if not (math.isfinite(low) and math.isfinite(high) and math.isfinite(mean)) or not low <= mean <= high:
        raise ValueError(f"not a margin: {mean} [{low}, {high}]")
    if logs < MIN_LOGS or low <= 0.0:
        return GOAL_NOT_ABOVE
    return GOAL_MET if 100 * mean >= GOAL_MARGIN - 1e-9 else GOAL_SHORT


def goal_sentence(label: str, reference: str, margin: Mapping[str, float], result: str) -> str:
    interval = f"{100 * margin['mean']:+.1f} PDMS [{100 * margin['low']:+.1f}, {100 * margin['high']:+.1f}]"
    if result == GOAL_MET:
        return f"**goal met**: {label} is at least {GOAL_MARGIN:g} above {reference}, beyond noise ({interval})."
    if result == GOAL_SHORT:
        return (f"**above, short of the goal**: {label} is above {reference} beyond noise, by less than "
                f"{GOAL_MARGIN:g} ({interval}).")
    return f"**not above**: {label} is not above {reference} beyond noise; the interval holds 0 or less ({interval})."


def verdict_sentence(label: str, reference: str, expected: str, margin: Mapping[str, float], result: str) -> str:
    """One plain sentence about one comparison (margins in score units, printed as PDMS points)."""
    interval = f"{100 * margin['mean']:+.1f} PDMS [{100 * margin['low']:+.1f}, {100 * margin['high']:+.1f}]"
    direction = {"<": "below", ">": "above", "=": "level with"}[expected]
    if result == REPRODUCES:
        return f"**reproduces**: {label} is {direction} {reference} beyond noise ({interval})."
    if result == OPPOSITE:
        return (f"**does not reproduce, opposite**: the paper has {label} {direction} {reference}; here the "
                f"interval lies on the other side of 0 ({interval}).")
    if result == UNRESOLVED and margin["logs"] < MIN_LOGS:
        return (f"**not resolved**: the paper has {label} {direction} {reference}; {margin['logs']} navtest log "
                f"cannot give an interval ({interval}).")
    if result == UNRESOLVED:
        return (f"**not resolved**: the paper has {label} {direction} {reference}; here the interval holds 0 "
                f"({interval}).")
    if result == CONSISTENT:
        return f"**consistent**: as in the paper, no difference between {label} and {reference} ({interval})."
    return (f"**does not reproduce**: the paper has {label} level with {reference}; here they differ "
            f"({interval}).")


# ------------------------------------------------------------------------------------------------ the runner


@dataclass(frozen=True)
class TrendsConfig:
    out: str = "paper-trends"  # work folder (worlds, runs, evaluations); a rerun resumes
    report: str = "docs/paper-trends.md"  # Markdown report; PNGs and the JSON summary are written beside it
    seeds: Tuple[int, ...] = (0, 1, 2)  # each seed: its own world and its own training seed
    studies: Tuple[str, ...] = STUDIES
    k_values: Tuple[int, ...] = (1, 2, 3, 4, 5)  # K sweep (the mini-VLM has 6 text layers, DeepStack after 0)
    demo: DemoConfig = DemoConfig(backbone="mini")  # world size, SFT recipe and step budget (`train_steps`)
    # the `diffgrpo` run's DiffGRPO (`DiffGRPORecipe`: two epochs, the demo's `--rft-epochs 2`); fields of their own
    # so that the saved summaries keep their keys
    rft_epochs: int = DiffGRPORecipe.epochs
    rft_steps: Optional[int] = DiffGRPORecipe.steps
    rft_scenes_per_step: int = DiffGRPORecipe.scenes_per_step
    rft_group_size: int = DiffGRPORecipe.group_size
    rft_lr: float = DiffGRPORecipe.lr
    rft_min_lr: float = DiffGRPORecipe.min_lr
    threads: Optional[int] = None  # torch threads (None: torch's default)
    command: str = ""  # the command line, for the report

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("--seeds needs at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"--seeds must be distinct, got {list(self.seeds)}")
        unknown = sorted(set(self.studies) - set(STUDIES))
        if unknown or not self.studies:
            raise ValueError(f"--studies must name some of {', '.join(STUDIES)}; got {', '.join(unknown) or 'none'}")
        if any(k < 1 for k in self.k_values):
            raise ValueError(f"--k-values must be >= 1, got {list(self.k_values)}")
        self.rft  # builds the DiffGRPORecipe, so bad DiffGRPO settings fail here

    @property
    def rft(self) -> DiffGRPORecipe:
        return DiffGRPORecipe(epochs=self.rft_epochs, steps=self.rft_steps, scenes_per_step=self.rft_scenes_per_step,
                              group_size=self.rft_group_size, lr=self.rft_lr, min_lr=self.rft_min_lr)

    @property
    def reference_k(self) -> int:
        return self.demo.num_late_layers


def run_settings(cfg: TrendsConfig, run: Run, seed: int) -> dict:
    """What determines a run's result: a finished run made with other settings is an error, not reused."""
    d = cfg.demo
    world = {"scenes": d.scenes, "frames_per_log": d.frames_per_log, "image": [d.image_width, d.image_height]}
    if run.kind == "mlp":  # the ego-status MLP reads neither the backbone nor the SFT recipe
        return {"seed": seed, "kind": run.kind, **world, "mlp": {"epochs": d.mlp_epochs, "lr": d.mlp_lr}}
    settings = {"seed": seed, "kind": run.kind, "model": dict(run.model), "sampler_steps": run.sampler_steps,
                "source": run.source, "backbone": d.backbone, "backbone_sha256": backbone_checksum(d.backbone),
                "slot_readout": d.slot_readout, **world,
                "sft": {"steps": d.train_steps, "batch_size": d.batch_size, "lr": d.lr, "min_lr": d.min_lr,
                        "warmup_steps": d.warmup_steps, "adapter_dim": d.adapter_dim, "K": d.num_late_layers,
                        "history_mlp_ratio": d.history_mlp_ratio, "history_scale": d.history_scale,
                        "ego_status_input": d.ego_status_input, "val_fraction": d.val_fraction}}
    if run.kind == "rft":
        settings["rft"] = {"epochs": cfg.rft_epochs, "steps": cfg.rft_steps, "scenes_per_step": cfg.rft_scenes_per_step,
                           "group_size": cfg.rft_group_size, "lr": cfg.rft_lr, "min_lr": cfg.rft_min_lr}
    return settings


@functools.lru_cache(maxsize=None)
def backbone_checksum(backbone: str) -> str:
    """Which weights a run read: "tiny" (built from its config and seed), else the sha256 of the model directory's
    files (`diffadapter-pretrain-vlm`'s checksum), so a study never reuses runs made over another pretrained VLM."""
    if backbone == "tiny":
        return "tiny"
    return directory_checksum(Path(resolve_backbone(backbone)))


def _write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")


def _evaluate(cfg: TrendsConfig, checkpoint: Path, data_root: Path, exp_root: Path, out: Path,
              sampler_steps: Optional[int], agent: str = "diffadapter", pool: Any = None) -> dict:
    from navsim_bridge.evaluate import EvalConfig, evaluate

    kwargs = {"sampler": {"num_steps": sampler_steps}} if sampler_steps is not None else {}
    result = evaluate(EvalConfig(split="navtest", agent=agent, checkpoint=str(checkpoint),
                                 agent_kwargs=kwargs, data_root=str(data_root), exp_root=str(exp_root),
                                 workers=cfg.demo.workers, out=str(out), progress=cfg.demo.progress), pool=pool)
    return {k: float(v) for k, v in result.summary.items() if isinstance(v, (int, float))}


def _rft(cfg: TrendsConfig, seed: int, sft: Path, data_root: Path, exp_root: Path, out: Path) -> Path:
    """Run the `diffgrpo` run (`DiffGRPORecipe.run_config`); resumes in `out`."""
    from .training.rft.run import run_rft

    result = run_rft(cfg.rft.run_config(seed, sft, data_root, exp_root, out, cfg.demo.progress))
    if result.checkpoint is None:
        raise RuntimeError("DiffGRPO wrote no checkpoint")
    return Path(result.checkpoint)


def finished(run_dir: Path, settings: dict) -> Optional[dict]:
    """The result of a finished run made with `settings`, None when the run is not finished."""
    result_file = run_dir / "result.json"
    if not result_file.is_file():
        return None
    try:
        result = json.loads(result_file.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{result_file} is not valid JSON ({err.msg}); remove {run_dir} to redo the run") from None
    if result.get("settings") != settings:
        raise ValueError(f"{run_dir} was made with other settings (another --steps, world size or recipe): use "
                         f"another --out, or remove {run_dir}")
    return result


def make_run(cfg: TrendsConfig, run: Run, seed: int, seed_dir: Path, pool: Any = None) -> dict:
    """Make one (seed, run) in `<run>.partial/`, resuming what is there, and rename it into place when done;
    `pool`: the study's evaluation workers (`navsim_bridge.eval_workers.LocalPool`), None: the run's own."""
    runs_dir = seed_dir / "runs"
    final, partial = runs_dir / run.name, runs_dir / f"{run.name}.partial"
    settings = run_settings(cfg, run, seed)
    done = finished(final, settings)
    if done is not None:
        return done
    if final.exists():  # a folder without result.json is not ours to reuse
        raise ValueError(f"{final} exists but holds no result.json; remove it to redo the run")
    if partial.exists():
        try:
            same = json.loads((partial / "settings.json").read_text()) == settings
        except (OSError, json.JSONDecodeError):
            same = False
        if not same:  # another budget was in progress: start this run over
            shutil.rmtree(partial)
    partial.mkdir(parents=True, exist_ok=True)
    _write_json(partial / "settings.json", settings)
    data_root = seed_dir / "data"
    demo = replace(cfg.demo, seed=seed)
    if run.kind == "sft":
        model = dict(run.model)
        interface = model.pop("interface", "inside")
        if "num_late_layers" in model:
            demo = replace(demo, num_late_layers=model.pop("num_late_layers"))
        train_agent_stage(demo, data_root, partial / "train", interface=interface, exp_root=seed_dir, model=model)
        checkpoint = partial / "train"
    elif run.kind == "mlp":
        checkpoint = train_mlp_stage(demo, data_root, partial / "train")
    elif run.kind == "eval":
        checkpoint = runs_dir / str(run.source) / "train"
    else:
        checkpoint = _rft(cfg, seed, runs_dir / str(run.source) / "train", data_root, seed_dir, partial / "rft")
    summary = _evaluate(cfg, checkpoint, data_root, seed_dir, partial / "eval", run.sampler_steps,
                        agent="ego_status_mlp" if run.kind == "mlp" else "diffadapter", pool=pool)
    result = {"run": run.name, "seed": seed, "settings": settings, "summary": summary,
              "checkpoint": os.path.relpath(checkpoint, partial) if run.kind != "eval" else
              os.path.relpath(checkpoint, runs_dir), "scores": "eval/scores.csv"}
    _write_json(partial / "result.json", result)
    os.replace(partial, final)  # one rename: a run is either finished or absent below runs/
    return result


def run_trends(cfg: TrendsConfig) -> dict:
    """Make every missing run, then write the report, its plots and the JSON summary; returns the summary."""
    import torch

    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    depth = backbone_depth(cfg.demo.backbone)
    deepstack = backbone_deepstack_layers(cfg.demo.backbone)
    too_deep = [k for k in (*cfg.k_values, cfg.reference_k) if k > depth - deepstack]
    if "k_sweep" in cfg.studies and too_deep:
        raise ValueError(f"--k-values {too_deep} too large: the backbone has {depth} text layers, {deepstack} of "
                         f"them take DeepStack features, so K <= {depth - deepstack}")
    runs = runs_of(cfg.studies, cfg.k_values, cfg.reference_k)
    started = time.monotonic()
    total, index = len(runs) * len(cfg.seeds), 0
    results: Dict[int, Dict[str, dict]] = {}
    # the worlds and their scoring caches first: their forked writers never see the evaluation pool's threads
    splits = ["navtest"] + (["navtrain"] if any(run.kind == "rft" for run in runs.values()) else [])
    for seed in cfg.seeds:
        write_world_stage(replace(cfg.demo, seed=seed), out / f"seed-{seed}" / "data")
        scoring_caches_stage(out / f"seed-{seed}" / "data", out / f"seed-{seed}", splits, workers=cfg.demo.workers)
    with shared_pool(cfg.demo.workers) as pool:  # one pool evaluates every run (its processes start once)
        for seed in cfg.seeds:
            seed_dir = out / f"seed-{seed}"
            results[seed] = {}
            for run in runs.values():
                index += 1
                t0 = time.monotonic()
                print(f"[{index}/{total}] seed {seed} {run.name} ({run.kind}) ...", flush=True)
                results[seed][run.name] = make_run(cfg, run, seed, seed_dir, pool)
                pdms = 100 * results[seed][run.name]["summary"]["PDMS"]
                print(f"[{index}/{total}] seed {seed} {run.name}: PDMS {pdms:.1f} ({time.monotonic() - t0:.0f} s; "
                      f"{(time.monotonic() - started) / 60:.1f} min in all)", flush=True)
    summary = summarize(cfg, results, depth)
    write_report(cfg, summary)
    return summary


def backbone_depth(backbone: str) -> int:
    """Text layers of the frozen VLM named by `backbone` ("tiny", "mini" or a directory)."""
    config = _config_json(backbone)
    return int(config.get("text_config", config)["num_hidden_layers"])


def backbone_deepstack_layers(backbone: str) -> int:
    """Text layers that take DeepStack features (K must leave them before the split)."""
    return len(_config_json(backbone).get("vision_config", {}).get("deepstack_visual_indexes") or [])


def _config_json(backbone: str) -> dict:
    if backbone == "tiny":
        from .model.backbone.tiny import build_tiny_tokenizer, tiny_qwen3vl_config

        return tiny_qwen3vl_config(build_tiny_tokenizer()).to_dict()
    path = Path(resolve_backbone(backbone)) / "config.json"
    if not path.is_file():
        raise ValueError(f"--backbone {backbone}: no config.json at {path}")
    return json.loads(path.read_text())


# ------------------------------------------------------------------------------------------------ the summary


def summarize(cfg: TrendsConfig, results: Mapping[int, Mapping[str, dict]], depth: int) -> dict:
    """Per study: each row's PDMS per seed, each comparison's pooled log-level margin and its verdict."""
    out = Path(cfg.out)
    logs = {seed: split_logs(out / f"seed-{seed}" / "data", "navtest") for seed in cfg.seeds}
    scores = {seed: {name: read_scores(out / f"seed-{seed}" / "runs" / name / r["scores"])
                     for name, r in runs.items()} for seed, runs in results.items()}
    all_studies = studies(cfg.k_values, cfg.reference_k, depth, cfg.studies)
    report: Dict[str, Any] = {"config": _config_dict(cfg), "depth": depth,
                              "backbone_sha256": backbone_checksum(cfg.demo.backbone), "studies": {}}
    for name in cfg.studies:
        study = all_studies[name]
        rows = [{"run": row.run, "label": row.label, "paper": row.paper,
                 "pdms": [100 * results[s][row.run]["summary"]["PDMS"] for s in cfg.seeds],
                 "metrics": {m: sum(100 * results[s][row.run]["summary"][m] for s in cfg.seeds) / len(cfg.seeds)
                             for m in ("NC", "DAC", "TTC", "C", "EP", "PDMS")}}
                for row in study.rows]
        comparisons = []
        for c in study.comparisons:
            margin = pooled([(scores[s][c.run], scores[s][c.reference], logs[s]) for s in cfg.seeds])
            per_seed = [100 * (results[s][c.run]["summary"]["PDMS"] - results[s][c.reference]["summary"]["PDMS"])
                        for s in cfg.seeds]
            judged = (goal_verdict(margin.mean, margin.low, margin.high, margin.logs) if study.goal
                      else verdict(margin.low, margin.high, c.expected, margin.logs))
            comparisons.append({"run": c.run, "reference": c.reference, "expected": c.expected,
                                "paper_delta": c.paper_delta, "margin": asdict(margin), "per_seed_delta": per_seed,
                                "verdict": judged})
        report["studies"][name] = {"title": study.title, "paper_source": study.paper_source, "note": study.note,
                                   "goal": study.goal, "rows": rows, "comparisons": comparisons}
    return report


def _config_dict(cfg: TrendsConfig) -> dict:
    d = asdict(cfg)
    d["demo"] = asdict(cfg.demo)
    return d


def budget_deviations(cfg: TrendsConfig) -> List[str]:
    """How `cfg` falls short of the documented full study (the defaults), one phrase each; empty = full study."""
    full, d, fd = TrendsConfig(), cfg.demo, TrendsConfig().demo
    out = []
    if cfg.seeds != full.seeds:
        out.append(f"seeds {', '.join(map(str, cfg.seeds))} (full: 0, 1, 2)")
    if cfg.studies != full.studies:
        out.append(f"studies {', '.join(cfg.studies)} only")
    if cfg.k_values != full.k_values:
        out.append(f"K values {', '.join(map(str, cfg.k_values))} (full: 1-5)")
    if d.train_steps != fd.train_steps:
        out.append(f"{d.train_steps} SFT steps per run (full: {fd.train_steps})")
    if d.scenes != fd.scenes:
        out.append(f"worlds of {d.scenes} scenes (full: {fd.scenes})")
    if (d.image_width, d.image_height, d.batch_size) != (fd.image_width, fd.image_height, fd.batch_size):
        out.append(f"{d.image_width}x{d.image_height} frames, batch {d.batch_size} (full: "
                   f"{fd.image_width}x{fd.image_height}, batch {fd.batch_size})")
    if d.backbone != fd.backbone:
        out.append(f"backbone {d.backbone} (full: {fd.backbone})")
    if (cfg.rft_epochs, cfg.rft_steps) != (full.rft_epochs, full.rft_steps):
        out.append(f"DiffGRPO {cfg.rft_epochs} epoch(s)" + (f" capped at {cfg.rft_steps} steps" if cfg.rft_steps
                                                           else "") + f" (full: {full.rft_epochs} epochs)")
    if (cfg.rft_scenes_per_step, cfg.rft_group_size) != (full.rft_scenes_per_step, full.rft_group_size):
        out.append(f"DiffGRPO {cfg.rft_scenes_per_step} scenes x G = {cfg.rft_group_size} per step (full: "
                   f"{full.rft_scenes_per_step} x {full.rft_group_size})")
    rest = replace(d, train_steps=fd.train_steps, scenes=fd.scenes, image_width=fd.image_width,
                   image_height=fd.image_height, batch_size=fd.batch_size, backbone=fd.backbone, out=fd.out,
                   workers=fd.workers, progress=fd.progress, plots=fd.plots, seed=fd.seed)
    if rest != fd:
        out.append("other SFT settings than the demo's")
    return out


def is_full_budget(cfg: TrendsConfig) -> bool:
    """Whether `cfg` is the documented full study (every default), not a reduced budget."""
    return not budget_deviations(cfg)


# ------------------------------------------------------------------------------------------------ the report


def write_report(cfg: TrendsConfig, summary: dict) -> Path:
    report = Path(cfg.report)
    report.parent.mkdir(parents=True, exist_ok=True)
    stem = report.with_suffix("")
    for name, study in summary["studies"].items():
        plot_study(study, report.parent / f"{stem.name}-{name}.png")
    text = render_report(cfg, summary, stem.name)
    atomic_write_text(report, text)
    _write_json(report.with_suffix(".json"), summary)
    print(f"report: {report} (summary {report.with_suffix('.json')})", flush=True)
    return report


def _label(study: dict, run: str) -> str:
    return next(r["label"] for r in study["rows"] if r["run"] == run)


def _checksum_note(summary: dict) -> str:
    checksum = summary["backbone_sha256"]  # "tiny" for the toy VLM built from its config
    return "" if checksum == "tiny" else f"; its files' sha256 {checksum[:12]}..."


def render_report(cfg: TrendsConfig, summary: dict, stem: str) -> str:
    d = cfg.demo
    n = len(cfg.seeds)
    full = is_full_budget(cfg)
    lines = ["# The paper's trends on the synthetic world (frozen pretrained mini-VLM)", "",
             "Generated by `diffadapter-paper-trends` (`src/diffadapter_agent/paper_trends.py`); do not edit by hand.",
             ""]
    if full:
        lines += ["**Budget: the full study** (the command's defaults).", ""]
    else:
        lines += ["**Budget: REDUCED, not the full study:** " + "; ".join(budget_deviations(cfg)) + ". Read the "
                  "figures as a run of the protocol at this budget, not as the study's result; the full study is "
                  "`diffadapter-paper-trends` with its defaults (docs/mini-vlm.md).", ""]
    lines += ["```bash", cfg.command or "diffadapter-paper-trends", "```", "",
              f"Backbone `{d.backbone}` ({summary['depth']} text layers{_checksum_note(summary)}), frozen. "
              f"Seeds {', '.join(map(str, cfg.seeds))}: "
              f"seed S writes its own synthetic world (seed S, {d.scenes} scenes) and trains every run with seed S. "
              f"SFT: the demo's recipe (docs/demo.md), {d.train_steps} steps of {d.batch_size} scenes, lr {d.lr:g} -> "
              f"{d.min_lr:g}, K = {d.num_late_layers}, bottleneck {d.adapter_dim}, ego status as numbers into g_t. "
              + ((f"DiffGRPO: {cfg.rft_epochs} epoch(s)"
                  + (f" (at most {cfg.rft_steps} steps)" if cfg.rft_steps else "")
                  + f" of {cfg.rft_scenes_per_step} scenes x G = {cfg.rft_group_size}, lr {cfg.rft_lr:g} -> "
                  f"{cfg.rft_min_lr:g}, DDIM chains eta 1 (scripts/rft_experiment.py's settings), with the camera. ")
                 if "diffgrpo" in cfg.studies else "")
              + "Evaluation: `pdms-eval` on each world's navtest, deterministic 5-step x0 projection unless the row "
              "says otherwise.", "",
              "Δ is a run's PDMS minus its reference's on the same navtest scenes, pooled over the seeds' worlds, "
              "with a paired log-level bootstrap 95 % interval (`navsim_bridge.compare.pooled`; logs of different "
              "worlds are different logs). A trend **reproduces** when the interval excludes 0 in the paper's "
              "direction; for the paper's \"no difference\" (10 vs 5 steps) it is **consistent** when the interval "
              "holds 0. "
              + (f"Against the ego-status MLP (not a paper table) the goal is **met** when the pooled margin is at "
                 f"least +{GOAL_MARGIN:g} with its interval above 0. " if "baseline" in cfg.studies else "")
              + "The interval resamples navtest logs with each seed's trained runs fixed; "
              + ("with one seed it holds no training-seed variation at all, so it understates the noise."
                 if n == 1 else f"the per-seed Δ column shows the spread over the {n} training seeds."),
              "", "The paper's figures are NAVSIM navtest PDMS of the 8B backbone; ours are synthetic navtest PDMS "
              "of a 1.2 M-parameter backbone. Compare directions and orderings, not levels.", "",
              "## Verdicts", ""]
    for name, study in summary["studies"].items():
        for c in study["comparisons"]:
            label, reference = _label(study, c["run"]), _label(study, c["reference"])
            lines.append(f"* {study['title'].split(':')[0].split(' (')[0]}: "
                         + (goal_sentence(label, reference, c["margin"], c["verdict"]) if study.get("goal") else
                            verdict_sentence(label, reference, c["expected"], c["margin"], c["verdict"])))
    counts = {}
    for study in summary["studies"].values():
        if study.get("goal"):  # a goal, not one of the paper's trends
            continue
        for c in study["comparisons"]:
            counts[c["verdict"]] = counts.get(c["verdict"], 0) + 1
    if counts:
        lines += ["", "The paper's trends, in all: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
                  + f" of {sum(counts.values())} comparisons."]
    lines += [""]
    for name, study in summary["studies"].items():
        lines += [f"## {study['title']}", "", f"Paper: {study['paper_source']}.", ""]
        lines += ["| run | paper PDMS | PDMS (mean) | per seed | NC | DAC | TTC | C | EP |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in study["rows"]:
            m = r["metrics"]
            paper = "—" if r["paper"] is None else f"{r['paper']:g}"
            lines.append(f"| {r['label']} | {paper} | {m['PDMS']:.1f} | "
                         f"{', '.join(f'{x:.1f}' for x in r['pdms'])} | {m['NC']:.1f} | {m['DAC']:.1f} | "
                         f"{m['TTC']:.1f} | {m['C']:.1f} | {m['EP']:.1f} |")
        lines += ["", "| comparison | paper Δ | Δ pooled [95 %] | per-seed Δ | logs / scenes | verdict |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for c in study["comparisons"]:
            mg = c["margin"]
            paper = "—" if c["paper_delta"] is None else f"{c['paper_delta']:+.2f}"
            lines.append(f"| {_label(study, c['run'])} − {_label(study, c['reference'])} | {paper} | "
                         f"{100 * mg['mean']:+.1f} [{100 * mg['low']:+.1f}, {100 * mg['high']:+.1f}] | "
                         f"{', '.join(f'{x:+.1f}' for x in c['per_seed_delta'])} | {mg['logs']} / {mg['scenes']} | "
                         f"{c['verdict']} |")
        lines += [""]
        if study["note"]:
            lines += [study["note"], ""]
        lines += [f"![{name}]({stem}-{name}.png)", ""]
    return "\n".join(lines)


PLOT_FLOOR = 40.0  # [PDMS points] paper differences below -PLOT_FLOOR are drawn at it, with their value written


def plot_study(study: dict, path: Path) -> Path:
    """Δ to the reference per comparison: ours (pooled 95 % interval, per-seed points) and the paper's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    comps = study["comparisons"]
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(comps), 3.4))
    xs = list(range(len(comps)))
    for x, c in zip(xs, comps):
        mg = c["margin"]
        ax.errorbar([x - 0.1], [100 * mg["mean"]], yerr=[[100 * (mg["mean"] - mg["low"])],
                                                        [100 * (mg["high"] - mg["mean"])]],
                    fmt="o", color="tab:blue", capsize=4, label="ours (pooled, 95 %)" if x == 0 else None)
        ax.plot([x - 0.1] * len(c["per_seed_delta"]), c["per_seed_delta"], ".", color="tab:blue", alpha=0.4,
                label="ours, per seed" if x == 0 else None)
        if c["paper_delta"] is not None:
            shown = max(c["paper_delta"], -PLOT_FLOOR)  # 1 step's -85 would flatten every other point
            ax.plot([x + 0.1], [shown], "D", color="tab:red", label="paper" if x == 0 else None)
            if shown != c["paper_delta"]:
                ax.annotate(f"paper {c['paper_delta']:+.1f}", (x + 0.1, shown), fontsize=7, color="tab:red",
                            xytext=(4, 4), textcoords="offset points")
    ax.axhline(0.0, color="grey", lw=0.8)
    if study.get("goal"):
        ax.axhline(GOAL_MARGIN, color="tab:green", lw=0.8, ls="--", label=f"goal (+{GOAL_MARGIN:g})")
    ax.set_xticks(xs)
    ax.set_xticklabels([f"{_label(study, c['run'])}\n− {_label(study, c['reference'])}" for c in comps], fontsize=7)
    ax.set_ylabel("Δ PDMS (points)")
    ax.set_title(study["title"], fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------------ the command


def build_parser() -> argparse.ArgumentParser:
    t, d = TrendsConfig(), TrendsConfig().demo
    p = argparse.ArgumentParser(prog="diffadapter-paper-trends", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=t.out, help="work folder; re-running resumes (default: %(default)s)")
    p.add_argument("--report", default=t.report, help="Markdown report; plots (PNG) and the JSON summary go beside "
                   "it (default: %(default)s)")
    p.add_argument("--seeds", type=int, nargs="+", default=list(t.seeds), help="seeds: each its own world and "
                   "training seed (default: 0 1 2)")
    p.add_argument("--studies", nargs="+", default=list(t.studies), choices=STUDIES, metavar="STUDY",
                   help=f"studies to run, of {', '.join(STUDIES)} (default: all)")
    p.add_argument("--k-values", type=int, nargs="+", default=list(t.k_values), help="K of the K sweep "
                   "(default: 1 2 3 4 5)")
    p.add_argument("--backbone", default=d.backbone, help="frozen VLM: 'mini' (the shipped pretrained mini-VLM), "
                   "'tiny' (random toy VLM, tests) or a model directory (default: %(default)s)")
    p.add_argument("--steps", type=int, default=d.train_steps,
                   help="SFT optimizer steps per run (default: %(default)s)")
    p.add_argument("--scenes", type=int, default=d.scenes, help="scenes of each seed's world (default: %(default)s)")
    p.add_argument("--image-size", default=f"{d.image_width}x{d.image_height}", metavar="WxH",
                   help="CAM_F0 size of the worlds (default: %(default)s)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="SFT scenes per step (default: %(default)s)")
    p.add_argument("--rft-epochs", type=int, default=t.rft_epochs, help="DiffGRPO epochs (default: %(default)s)")
    p.add_argument("--rft-steps", type=int, default=t.rft_steps, help="DiffGRPO step cap (default: none)")
    p.add_argument("--rft-scenes-per-step", type=int, default=t.rft_scenes_per_step,
                   help="DiffGRPO scenes per step (default: %(default)s)")
    p.add_argument("--rft-group-size", type=int, default=t.rft_group_size,
                   help="DiffGRPO rollouts per scene (default: %(default)s)")
    p.add_argument("--workers", type=int, default=d.workers,
                   help="world-writing and pdms-eval worker processes (default: %(default)s)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def config_from_args(args: argparse.Namespace, command: str) -> TrendsConfig:
    try:
        width, height = (int(v) for v in args.image_size.lower().split("x"))
    except ValueError:
        raise ValueError(f"--image-size must be WxH (e.g. 640x360), got {args.image_size!r}") from None
    if width < 16 or height < 16:
        raise ValueError(f"--image-size must be at least 16x16, got {args.image_size}")
    demo = replace(TrendsConfig().demo, backbone=args.backbone, train_steps=args.steps, scenes=args.scenes,
                   image_width=width, image_height=height, batch_size=args.batch_size, workers=args.workers,
                   plots=0, progress=False if args.no_progress else None)
    return TrendsConfig(out=args.out, report=args.report, seeds=tuple(args.seeds), studies=tuple(args.studies),
                        k_values=tuple(args.k_values), demo=demo, rft_epochs=args.rft_epochs,
                        rft_steps=args.rft_steps, rft_scenes_per_step=args.rft_scenes_per_step,
                        rft_group_size=args.rft_group_size, threads=args.threads, command=command)


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args, " ".join(["diffadapter-paper-trends", *argv]))
        run_trends(cfg)
    except KeyboardInterrupt:
        print("diffadapter-paper-trends: interrupted; run it again to continue where it stopped", file=sys.stderr)
        return 130
    except (ValueError, KeyError, OSError, RuntimeError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"diffadapter-paper-trends: error: {message}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
