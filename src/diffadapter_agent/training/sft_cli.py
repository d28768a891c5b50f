"""`diffadapter-train`: supervised fine-tuning of DiffAdapterVLA's trainable modules (DDPM objective).

Examples:

    # the tiny offline agent on the synthetic navtrain, a few minutes on a CPU (the demo's settings)
    diffadapter-train --data-root data/synthetic --out runs/tiny --max-steps 400 --batch-size 16 \
        --global-batch 16 --lr 1e-3 --warmup-steps 20 --val-every 100

    # Cosmos-Reason2-8B on NAVSIM navtrain, 8 GPUs, the paper's schedule (global batch 128, 80 epochs)
    torchrun --nproc_per_node 8 -m diffadapter_agent.training.sft_cli --split navtrain \\
        --data-root $OPENSCENE_DATA_ROOT --maps-root $NUPLAN_MAPS_ROOT --backbone /models/Cosmos-Reason2-8B \\
        --backbone-dtype bfloat16 --num-late-layers 12 --batch-size 16 --global-batch 128 --out runs/sft-8b

Re-running the same command continues from <out>/checkpoints/LATEST (use --no-resume to start over in a
fresh --out). Where the paper gives an SFT setting it is the CLI default: lr 1e-5, 500 warm-up steps, cosine
decay to 1e-6, 80 epochs, 16 scenes per GPU, global batch 128. It gives no optimiser, weight decay or clipping
for SFT; ours are AdamW (betas 0.9, 0.999), weight decay 1e-4 and gradient clipping at 1 (the decay and clip
values the paper gives for RFT). The trainable weights and AdamW state are float32 whatever --backbone-dtype
(docs/model.md, "Precision").
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Optional, Sequence

from ..model.checkpoint import CheckpointError
from ..model.config import DiffAdapterConfig
from ..agent.feature_cache import FeatureCacheError
from .sft import TrainConfig, train, write_normalization


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffadapter-train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    data = p.add_argument_group("data")
    data.add_argument("--split", default="navtrain", help="training split name or YAML (default: %(default)s)")
    data.add_argument("--data-root", help="dataset root (default: $OPENSCENE_DATA_ROOT)")
    data.add_argument("--maps-root", help="nuPlan maps root, for the validation PDMS (default: $NUPLAN_MAPS_ROOT, "
                                          "else <data-root>/maps)")
    data.add_argument("--exp-root", help="home of the feature and scoring caches (default: $NAVSIM_EXP_ROOT, "
                                         "else --out)")
    data.add_argument("--val-split", help="validation split (default: hold out --val-fraction of the logs)")
    data.add_argument("--val-fraction", type=float, default=0.1, help="share of logs held out (default: %(default)s)")
    data.add_argument("--max-scenes", type=int, help="use only the first N scenes of the split")
    data.add_argument("--feature-cache", help="feature cache folder (default: <exp-root>/feature_cache/<split>)")
    data.add_argument("--scoring-cache", help="scoring caches for the validation PDMS "
                                              "(default: <exp-root>/metric_cache/<val split>)")
    model = p.add_argument_group("model")
    model.add_argument("--backbone", default="tiny",
                       help="'tiny' (offline toy Qwen3-VL) or a local Qwen3-VL / Alpamayo-1.5 checkpoint path")
    model.add_argument("--backbone-dtype", help="frozen VLM dtype: float32 (default) or bfloat16 (8B on GPU); the "
                                                "trainable weights stay float32")
    model.add_argument("--num-late-layers", type=int, help="K, late layers with DiffAdapters (default: 2 for "
                                                           "tiny, 12 otherwise)")
    model.add_argument("--model-arg", action="append", default=[], metavar="KEY=VALUE",
                       help="any other DiffAdapterConfig field (JSON value), e.g. use_history_encoder=false")
    model.add_argument("--max-prompt-tokens", type=int, help="fixed feature length (default: 512 tiny, 4096 else)")
    model.add_argument("--max-pixels", type=int, help="upper bound of the camera image area fed to the VLM [px]")
    model.add_argument("--history-scale", type=float,
                       help="factor on the history x, y before the history encoder (default 1; the demo uses 0.1)")
    model.add_argument("--init-checkpoint", help="start from this checkpoint's weights (not a resume)")
    opt = p.add_argument_group("optimisation (lr schedule, epochs, batch: the paper's SFT values)")
    opt.add_argument("--epochs", type=int, default=80, help="epochs (default: %(default)s)")
    opt.add_argument("--max-steps", type=int, help="optimizer steps (overrides --epochs for the schedule length)")
    opt.add_argument("--max-minutes", type=float, help="stop (and save) after this much wall time")
    opt.add_argument("--batch-size", type=int, default=16, help="scenes per micro-batch per GPU (default: %(default)s)")
    opt.add_argument("--global-batch", type=int, default=128,
                     help="scenes per optimizer step over all GPUs; the rest is gradient accumulation "
                          "(default: %(default)s)")
    opt.add_argument("--lr", type=float, default=1e-5, help="peak learning rate (default: %(default)s)")
    opt.add_argument("--min-lr", type=float, default=1e-6, help="cosine floor (default: %(default)s)")
    opt.add_argument("--warmup-steps", type=int, default=500, help="linear warm-up steps (default: %(default)s)")
    opt.add_argument("--weight-decay", type=float, default=1e-4,
                     help="AdamW weight decay (default: %(default)s; our choice, the paper gives none for SFT)")
    opt.add_argument("--grad-clip", type=float, default=1.0,
                     help="max gradient norm, 0 = off (default: %(default)s; our choice, the paper gives none for "
                          "SFT)")
    opt.add_argument("--seed", type=int, default=0)
    mon = p.add_argument_group("monitoring and output")
    mon.add_argument("--out", default="runs/sft", help="run folder (default: %(default)s)")
    mon.add_argument("--log-every", type=int, default=10, help="steps between metric lines (default: %(default)s)")
    mon.add_argument("--val-every", type=int, default=200, help="steps between validation losses, 0 = end only")
    mon.add_argument("--pdms-every", type=int, default=0,
                     help="steps between validation PDMS, 0 = at the end only, -1 = never (default: %(default)s)")
    mon.add_argument("--pdms-scenes", type=int, default=64, help="validation scenes scored (default: %(default)s)")
    mon.add_argument("--save-every", type=int, default=500, help="steps between checkpoints (default: %(default)s)")
    mon.add_argument("--keep-last", type=int, default=3, help="checkpoints kept (default: %(default)s)")
    mon.add_argument("--device", default="auto",
                     help="cpu, cuda, cuda:N or auto: cuda:LOCAL_RANK when CUDA is available (cuda:0 alone), else "
                          "cpu; under torchrun a bare cuda is cuda:LOCAL_RANK too (default: auto)")
    mon.add_argument("--num-workers", type=int, default=0, help="DataLoader workers (default: %(default)s)")
    mon.add_argument("--memo-condition", action="store_true",
                     help="keep each scene's frozen VLM condition in memory after its first epoch, so later epochs "
                          "skip the VLM (exact; for small backbones such as the tiny one: ~0.35 MB per scene)")
    mon.add_argument("--no-resume", action="store_true", help="do not continue from <out>/checkpoints/LATEST")
    mon.add_argument("--no-progress", action="store_true", help="no progress bar")
    mon.add_argument("--write-normalization", metavar="PATH",
                     help="only fit the pose normalisation on the split's future poses, write it as JSON "
                          "(for NAVSIM's own trainer: agent.normalization_path) and exit")
    return p


def _model_args(pairs: Sequence[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--model-arg must look like KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    if out:  # unknown fields fail here, before any data is read
        try:
            DiffAdapterConfig.check_fields(out)
        except ValueError as err:
            raise ValueError(f"--model-arg: {err}") from None
    return out


def agent_kwargs(args: argparse.Namespace) -> dict:
    model = _model_args(args.model_arg)
    if args.num_late_layers is not None:
        model["num_late_layers"] = args.num_late_layers
    kwargs = {"backbone": args.backbone, "model": model or None, "seed": args.seed}
    for name in ("backbone_dtype", "max_prompt_tokens", "max_pixels", "history_scale"):
        if getattr(args, name) is not None:
            kwargs[name] = getattr(args, name)
    if args.init_checkpoint:
        kwargs["checkpoint_path"] = args.init_checkpoint
    return kwargs


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.write_normalization:
            path = write_normalization(args.split, args.write_normalization, data_root=args.data_root,
                                       max_scenes=args.max_scenes)
            print(f"wrote pose normalisation to {path}")
            return 0
        cfg = TrainConfig(
            split=args.split, data_root=args.data_root, maps_root=args.maps_root, exp_root=args.exp_root,
            val_split=args.val_split, val_fraction=args.val_fraction, max_scenes=args.max_scenes,
            feature_cache=args.feature_cache, scoring_cache=args.scoring_cache, out=args.out,
            agent=agent_kwargs(args), epochs=args.epochs, max_steps=args.max_steps, max_minutes=args.max_minutes,
            batch_size=args.batch_size, global_batch=args.global_batch, lr=args.lr, min_lr=args.min_lr,
            warmup_steps=args.warmup_steps, weight_decay=args.weight_decay, grad_clip=args.grad_clip,
            log_every=args.log_every, val_every=args.val_every, pdms_every=args.pdms_every,
            pdms_scenes=args.pdms_scenes, save_every=args.save_every, keep_last=args.keep_last, seed=args.seed,
            device=args.device, num_workers=args.num_workers, memo_condition=args.memo_condition,
            resume=not args.no_resume,
            progress=False if args.no_progress else None)
        result = train(cfg)
    except KeyboardInterrupt:
        print("diffadapter-train: interrupted; re-run the same command to resume from the last checkpoint",
              file=sys.stderr)
        return 130
    except (CheckpointError, FeatureCacheError, ValueError, KeyError, OSError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"diffadapter-train: error: {message}", file=sys.stderr)
        return 1
    if int(os.environ.get("RANK", "0")) != 0:
        return 0  # under torchrun only rank 0 reports
    last = result.history[-1] if result.history else {}
    summary = ", ".join(f"{k} {last[k]:.4g}" for k in ("train_loss", "val_loss", "val_pdms") if k in last)
    print(f"trained {result.steps} steps in {result.seconds / 60:.1f} min ({summary})")
    if result.checkpoint is not None:
        print(f"checkpoint: {result.checkpoint}")
    if result.curve is not None:
        print(f"loss curve: {result.curve}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
