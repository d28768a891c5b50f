"""`diffadapter-rft`: DiffGRPO reinforcement fine-tuning of an SFT checkpoint with PDMS (or EPDMS) rewards.

Thin wrapper over :func:`diffadapter_agent.training.rft.run.run_rft`; every option maps to one field of ``RunConfig``,
``RFTConfig``, ``GRPOConfig``, ``AnchorConfig`` or ``RewardConfig`` (docs/diffgrpo.md).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import torch

from ..model.diffusion.samplers import StochasticSamplerConfig
from .rft.grpo import GRPOConfig
from .rft.losses import AnchorConfig, LogProbConfig
from .rft.rewards import RewardConfig, parse_weights
from .rft.run import RunConfig, run_rft
from .rft.trainer import RFTConfig

EPILOG = """\
examples:
  # fine-tune the SFT run of the demo on the synthetic navtrain, evaluating on navtest after every epoch
  diffadapter-rft --sft-checkpoint runs/sft --split navtrain --eval-split navtest --out runs/rft

  # ReCogDrive's shaped reward (EP weight 10) and a stronger behaviour-cloning anchor
  diffadapter-rft --sft-checkpoint runs/sft --split navtrain --reward-weights 10,5,2 --bc-weight 1.0

  # NAVSIM v2.2's EPDMS as the reward, scored against a metric cache written by NAVSIM's run_metric_caching.py
  diffadapter-rft --sft-checkpoint runs/sft --split navtrain --metric epdms \\
      --scoring-cache $NAVSIM_EXP_ROOT/metric_cache_v2.2_navtrain --out runs/rft_epdms

  # the paper's 8 GPUs: 8 scenes per step on each rank = global batch 64 (rank 0 writes --out)
  torchrun --standalone --nproc_per_node 8 -m diffadapter_agent.training.rft_cli --sft-checkpoint runs/sft \\
      --split navtrain --scenes-per-step 8 --out runs/rft

Outputs: <out>/checkpoints/step_*/ (agent checkpoints; pdms-eval --checkpoint loads them), rft_log.jsonl,
rft_curves.png, summary.json (mean time per step split into sampling / scoring / backward).
A second run with the same --out resumes from <out>/checkpoints/LATEST (use --no-resume to refuse that).
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="diffadapter-rft", description="DiffGRPO: reinforcement fine-tuning of a DiffAdapterVLA SFT "
        "checkpoint with group-relative PDMS rewards (paper appendix, Training Protocol).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    d = p.add_argument_group("data")
    d.add_argument("--sft-checkpoint", required=True,
                   help="SFT checkpoint directory, or an SFT run directory (its checkpoints/LATEST is used); "
                        "its weights are both the starting point and the frozen reference")
    d.add_argument("--split", default="navtrain", help="training split: project split name, NAVSIM scene filter "
                   "or YAML path (default: navtrain)")
    d.add_argument("--out", default="runs/rft", help="run directory (default: runs/rft)")
    d.add_argument("--eval-split", help="split scored with deterministic sampling at the end of every epoch "
                   "(default: none)")
    d.add_argument("--eval-scenes", type=int, help="evaluate only the first N scenes of --eval-split")
    d.add_argument("--max-scenes", type=int, help="train on only the first N scenes of --split")
    d.add_argument("--data-root", help="dataset root (default: $OPENSCENE_DATA_ROOT)")
    d.add_argument("--maps-root", help="nuPlan maps root (default: $NUPLAN_MAPS_ROOT, else <data-root>/maps)")
    d.add_argument("--exp-root", help="experiment root for default cache locations (default: $NAVSIM_EXP_ROOT)")
    d.add_argument("--feature-cache", help="feature cache of --split (default: <exp-root or out>/feature_cache/"
                   "<split>; point it at the SFT run's cache to reuse it)")
    d.add_argument("--scoring-cache", help="scoring caches of --split (default: <exp-root or .>/metric_cache/"
                   "<split>, with --metric epdms metric_cache_v2/<split>; missing ones are built), or a folder "
                   "written by NAVSIM's run_metric_caching.py (v1.1, v2.2 for EPDMS), read as it is (tokens it "
                   "lacks are left out)")
    d.add_argument("--cache-workers", type=int, default=1, help="processes for building missing scoring caches")

    t = p.add_argument_group("optimisation (epochs, batch, lr, weight decay, clipping: the paper's RFT values)")
    t.add_argument("--epochs", type=int, default=10, help="passes over the training scenes (default: 10)")
    t.add_argument("--max-steps", type=int, help="stop after N optimizer steps (the LR cosine spans them)")
    t.add_argument("--scenes-per-step", type=int, default=8, help="scenes per optimizer step and rank; under "
                   "torchrun the global batch is this times the number of ranks (default: 8)")
    t.add_argument("--lr", type=float, default=1e-5, help="peak AdamW learning rate (default: 1e-5)")
    t.add_argument("--min-lr", type=float, default=1e-6, help="end of the cosine decay (default: 1e-6)")
    t.add_argument("--weight-decay", type=float, default=1e-4, help="AdamW weight decay (default: 1e-4)")
    t.add_argument("--grad-clip", type=float, default=1.0, help="max gradient norm, <= 0 disables (default: 1.0)")
    t.add_argument("--seed", type=int, default=0, help="seed of the rollout noise and scene order (default: 0)")
    t.add_argument("--device", default="auto",
                   help="cpu, cuda, cuda:N or auto: cuda:LOCAL_RANK when CUDA is available (cuda:0 alone), else "
                        "cpu; under torchrun a bare cuda is cuda:LOCAL_RANK too (default: auto)")
    t.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice; on a busy shared CPU "
                   "1 is often several times faster for the tiny model)")
    t.add_argument("--condition-cache-scenes", type=int, default=0,
                   help="keep the frozen VLM part of this many scenes' condition caches in memory across steps "
                        "(the VLM then runs once per scene per run; fine for the tiny backbone, hundreds of MB "
                        "per scene for an 8B one) (default: 0 = recompute every step)")
    t.add_argument("--checkpoint-every", type=int, default=0,
                   help="extra checkpoints every N steps; epoch ends are always saved (default: 0)")

    g = p.add_argument_group("DiffGRPO (defaults: ReCogDrive's DiffGRPO and the paper)")
    g.add_argument("--group-size", type=int, default=8, help="stochastic chains per scene, G (default: 8)")
    g.add_argument("--gamma", type=float, default=0.6, help="per-transition discount; the last transition "
                   "has weight 1 (default: 0.6)")
    g.add_argument("--zero-variance", choices=("exclude", "keep"), default="exclude",
                   help="groups with equal rewards get A = 0; 'exclude' also drops them from the PG mean, "
                        "'keep' counts them (ReCogDrive) (default: exclude)")
    g.add_argument("--clip-eps", type=float, help="PPO ratio clip (default: off, plain REINFORCE)")
    g.add_argument("--bc-weight", type=float, default=0.1, help="teacher-chain behaviour-cloning anchor "
                   "weight (default: 0.1)")
    g.add_argument("--ref-weight", type=float, default=0.05, help="SFT-reference regulariser weight "
                   "(default: 0.05)")
    g.add_argument("--ref-form", choices=("eps_mse", "k3"), default="eps_mse",
                   help="regulariser form: eps_mse = MSE of current vs SFT epsilon on the policy's chain "
                        "states; k3 = Schulman's KL estimate from transition log-probs (default: eps_mse)")
    g.add_argument("--chain-method", choices=("ddim", "x0_projection"), default="ddim",
                   help="mean of each chain transition: ddim (ReCogDrive's eta-DDIM step) or x0_projection (the "
                        "paper's deterministic update x' = sqrt(a') x0_hat, plus the noise); see docs/diffgrpo.md "
                        "(default: ddim)")
    g.add_argument("--eta", type=float, default=1.0, help="scale of the DDIM posterior std of each transition; "
                   "0 leaves only the --min-std floor (default: 1)")
    g.add_argument("--min-std", type=float, default=0.04, help="exploration-noise floor of the sampling "
                   "transitions, normalised units (default: 0.04)")
    g.add_argument("--logprob-std-floor", type=float, default=0.1, help="std floor of the log-density used "
                   "for the gradient (default: 0.1)")
    g.add_argument("--metric", choices=("pdms", "epdms"), default="pdms",
                   help="reward: pdms (NAVSIM v1.1 PDMS) or epdms (NAVSIM v2.2 EPDMS of each candidate, two-frame "
                        "extended comfort left out, human filter on; needs v2 scoring caches) (default: pdms)")
    g.add_argument("--reward-weights", default="5,5,2", help="PDMS aggregation weights EP,TTC,C of the "
                   "reward: 5,5,2 (NAVSIM, default) or 10,5,2 (ReCogDrive); logs always show 5:5:2 PDMS "
                   "(PDMS only)")
    p.add_argument("--no-resume", action="store_true", help="refuse to continue an existing run in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def config_from_args(args: argparse.Namespace):
    """The ``RunConfig`` an argument namespace describes (raises ValueError on bad values)."""
    ep, ttc, comfort = parse_weights(args.reward_weights)
    rft = RFTConfig(
        epochs=args.epochs, scenes_per_step=args.scenes_per_step, lr=args.lr, min_lr=args.min_lr,
        weight_decay=args.weight_decay, grad_clip=args.grad_clip, seed=args.seed, max_steps=args.max_steps,
        checkpoint_every=args.checkpoint_every, condition_cache_scenes=args.condition_cache_scenes,
        grpo=GRPOConfig(group_size=args.group_size, gamma=args.gamma, zero_variance=args.zero_variance,
                        clip_eps=args.clip_eps),
        anchors=AnchorConfig(bc_weight=args.bc_weight, ref_weight=args.ref_weight, ref_form=args.ref_form),
        logprob=LogProbConfig(std_floor=args.logprob_std_floor),
        sampler=replace(StochasticSamplerConfig(), min_std=args.min_std, eta=args.eta, method=args.chain_method))
    for name in ("max_scenes", "eval_scenes", "cache_workers"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    return RunConfig(
        sft_checkpoint=args.sft_checkpoint, split=args.split, out=args.out, data_root=args.data_root,
        maps_root=args.maps_root, exp_root=args.exp_root, feature_cache=args.feature_cache,
        scoring_cache=args.scoring_cache, eval_split=args.eval_split, max_scenes=args.max_scenes,
        eval_scenes=args.eval_scenes, device=args.device, cache_workers=args.cache_workers,
        resume=not args.no_resume, progress=False if args.no_progress else None, rft=rft,
        reward=RewardConfig(metric=args.metric, progress_weight=ep, ttc_weight=ttc, comfort_weight=comfort))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        if args.threads is not None:
            if args.threads < 1:
                raise ValueError(f"--threads must be >= 1, got {args.threads}")
            torch.set_num_threads(args.threads)
        if args.no_resume:
            if (Path(cfg.out) / "checkpoints" / "LATEST").exists():
                raise ValueError(f"{cfg.out} already holds an RFT run (checkpoints/LATEST) and --no-resume was "
                                 "given; choose another --out")
        result = run_rft(cfg)
    except (ValueError, OSError, KeyError) as err:  # CheckpointError, EvaluationError, ... are ValueErrors
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"diffadapter-rft: error: {message}", file=sys.stderr)
        return 2
    if result.rank != 0:  # under torchrun rank 0 reports for everyone
        return 0
    times = result.summary.get("time_per_step_s", {})
    print(f"diffadapter-rft: {result.summary.get('steps', 0)} steps in {result.out_dir}; "
          f"checkpoint {result.checkpoint}")
    if times:
        share = result.summary["time_share"]
        print("time per step: " + ", ".join(f"{k} {times[k]:.2f} s ({100 * share[k]:.0f} %)"
                                              for k in ("sampling", "scoring", "backward")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
