"""`diffadapter-pretrain-vlm`: pretrain the mini driving-VLM on a synthetic world of its own seed.

Stages, each kept under ``--out`` and resumed when the command runs again:

1. ``world/``: the pretraining world (`navsim_bridge.synth`, seed ``--world-seed``, never the demo's seed 0);
2. ``qa-navtrain.jsonl`` / ``qa-navtest.jsonl``: one QA record per scene of the world's splits (ground truth
   from `navsim_bridge.facts`); pretraining reads navtrain only;
3. ``train/``: the causal-LM pretraining (``losses.jsonl``, ``checkpoint/``);
4. ``train/model/``: the result, an ordinary Hugging Face directory (config, safetensors, tokenizer, processor)
   that ``--backbone PATH`` loads like Cosmos-Reason2-8B.

5. ``eval-navtest.json``: teacher-forced answer accuracy per question type on the world's navtest (held-out
   logs) next to the majority answer of the pretraining records; for the numeric questions of
   ``--questions numeric`` also the mean absolute error of the numbers read back, next to always answering the
   pretraining records' mean; for the scene slots of ``--questions slots`` the bin named at each slot, exact,
   within one bin and as the error of its centre.

``--eval-data-root ROOT`` measures the same on another root's ``--eval-split`` (e.g. the demo world's navtest)
and writes ``eval-<root name>-<split>.json``. The shipped model (`diffadapter_agent/pretrain/mini_vlm/`) is this
command's output with its defaults (docs/mini-vlm.md; the world's writers and the torch threads set only the speed)::

    diffadapter-pretrain-vlm --out mini-vlm-pretrain --workers 2 --threads 2
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

from transformers import Qwen3VLForConditionalGeneration

from navsim_bridge.synth import FrameOptions, WorldConfig, write_world
from navsim_bridge.synth.scenario import SIGNAL_RULES

from ..model.backbone.processor import load_processor
from ..model.checkpoint import directory_checksum
from . import shipped_model_dir
from .data import read_records, scene_records, write_records
from .model import MiniVLMConfig
from .qa import QUESTION_SETS
from .trainer import PretrainConfig, answer_accuracy, pretrain

WORLD_SEED = 1000
WORLD_SCENES = 8000
WORLD_FRAMES_PER_LOG = 20
WORLD_SIGNALS = "clearance"
QUESTIONS = "slots"  # the shipped mini-VLM's question set


def pretrain_world_config(seed: int, scenes: int, workers: int = 1, only_logs=None, signals: str = WORLD_SIGNALS):
    """The pretraining world's `WorldConfig` (640x360 CAM_F0, short logs); `only_logs` writes a subset of it."""
    return WorldConfig(n_scenes=scenes, seed=seed, frames_per_log=WORLD_FRAMES_PER_LOG,
                       frames=FrameOptions(640, 360), workers=workers, signals=signals,
                       only_logs=None if only_logs is None else tuple(only_logs))


def write_pretrain_world(root: Path, seed: int, scenes: int, workers: int = 1, signals: str = WORLD_SIGNALS) -> None:
    if (root / "world.json").exists():
        return
    write_world(root, pretrain_world_config(seed, scenes, workers, signals=signals))


def build_records(data_root: Path, splits: Sequence[str], path: Path, questions: str = "binned") -> list:
    wanted = list(QUESTION_SETS[questions])
    if path.is_file():
        records = read_records(path)
        if records and [q for q, _ in records[0]["qa"]] != wanted:
            raise ValueError(f"{path} holds the QA of another question set than --questions {questions}; "
                             "use another --out")
        return records
    records = [rec for split in splits for rec in scene_records(str(data_root), split, questions)]
    write_records(path, records)
    return records


def evaluate_model(model_dir: Path, records: Sequence[dict], train_records: Sequence[dict], out: Path) -> dict:
    model = Qwen3VLForConditionalGeneration.from_pretrained(str(model_dir), dtype="float32")
    processor = load_processor(model_dir, local_files_only=True)
    table = answer_accuracy(model, processor, records, train_records=train_records)
    out.write_text(json.dumps({"model": str(model_dir), "scenes": len(records), "per_question": table}, indent=1)
                   + "\n")
    return table


def format_accuracy(table: dict) -> str:
    lines = [f"{'question':<12} {'n':>5} {'mini-VLM':>9} {'majority':>9}  majority answer", "-" * 72]
    for q, row in table.items():
        if q.startswith("slot:"):
            continue
        lines.append(f"{q:<12} {row['n']:>5} {100 * row['accuracy']:>8.1f}% {100 * row['majority']:>8.1f}%  "
                     f"{row['majority_answer']}")
    numeric = [(q, row) for q, row in table.items() if "mae" in row and not q.startswith("slot:")]
    if numeric:
        lines += ["", f"{'numbers read back':<40} {'n':>5} {'readable':>9} {'mini-VLM MAE':>13} {'mean MAE':>9}",
                  "-" * 80]
        for q, row in numeric:
            for name in row["mae"]:
                lines.append(f"{q + ': ' + name:<40} {row['with_numbers']:>5} {100 * row['readable']:>8.1f}% "
                             f"{row['mae'][name]:>13.3f} {row['mean_mae'][name]:>9.3f}")
    slots = [(q[len("slot:"):], row) for q, row in table.items() if q.startswith("slot:")]
    if slots:
        lines += ["", f"{'scene slot':<34} {'n':>5} {'exact':>7} {'+-1 bin':>8} {'majority':>9} {'MAE':>8} "
                  f"{'mean MAE':>9}", "-" * 86]
        for name, row in slots:
            lines.append(f"{name + ' [' + row['unit'] + ']':<34} {row['n']:>5} {100 * row['accuracy']:>6.1f}% "
                         f"{100 * row['within_one']:>7.1f}% {100 * row['majority']:>8.1f}% {row['mae']:>8.3f} "
                         f"{row['mean_mae']:>9.3f}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    d = PretrainConfig()
    p = argparse.ArgumentParser(prog="diffadapter-pretrain-vlm", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="mini-vlm-pretrain",
                   help="output folder; re-running resumes (default: %(default)s)")
    p.add_argument("--world", default=None, help="an existing dataset root to pretrain on (default: write "
                   "OUT/world from --world-seed)")
    p.add_argument("--world-seed", type=int, default=WORLD_SEED,
                   help="seed of the pretraining world (default: %(default)s)")
    p.add_argument("--world-scenes", type=int, default=WORLD_SCENES,
                   help="scenes of the pretraining world (default: %(default)s)")
    p.add_argument("--world-signals", choices=SIGNAL_RULES, default=WORLD_SIGNALS,
                   help="signal rule of the pretraining world (default: %(default)s, the shipped run's)")
    p.add_argument("--questions", choices=sorted(QUESTION_SETS), default=QUESTIONS,
                   help="QA set taught: binned (closed answers after the image), numeric (adds the route's lane "
                   "centre ahead and the lead's gap and closing speed as numbers) or slots (the binned questions "
                   "after the planner's own prompt, whose 12 scene-slot tokens are taught those numbers as bins) "
                   "(default: %(default)s)")
    p.add_argument("--init-from", default=None, help="start from the weights of this mini-VLM directory (`mini`: the "
                   "shipped one) instead of a fresh init: continued pretraining, e.g. on a world of another "
                   "--world-seed; the optimizer and the lr schedule start afresh (default: a fresh init)")
    p.add_argument("--workers", type=int, default=1, help="processes writing the world (default: %(default)s)")
    p.add_argument("--steps", type=int, default=d.steps, help="optimizer steps (default: %(default)s)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="frames per step (default: %(default)s)")
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="weight-init and batch seed (default: %(default)s)")
    p.add_argument("--save-every", type=int, default=d.save_every,
                   help="steps between checkpoints (default: %(default)s)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--eval-data-root", default=None, help="dataset root to measure answer accuracy on")
    p.add_argument("--eval-split", default="navtest", help="split of --eval-data-root (default: %(default)s)")
    p.add_argument("--eval-only", action="store_true", help="skip training; evaluate OUT/train/model")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    try:
        cfg = PretrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                             save_every=args.save_every, threads=args.threads)
        if args.world_seed == 0 and args.world is None:
            raise ValueError("--world-seed 0 is the demo world's seed: pretraining must not see its navtest")
        root = Path(args.world) if args.world else out / "world"
        if args.world is None and (root / "world.json").is_file():  # written by an earlier run into OUT
            written = json.loads((root / "world.json").read_text())["config"]
            asked = {"seed": args.world_seed, "n_scenes": args.world_scenes, "signals": args.world_signals}
            if any(written.get(k) != v for k, v in asked.items()):
                raise ValueError(f"{root} was written with seed {written.get('seed')}, {written.get('n_scenes')} "
                                 f"scenes, {written.get('signals')} signals, not the --world-* asked; use another "
                                 "--out or the same --world-* flags")
            print(f"== pretraining world: reusing {root} (seed {args.world_seed})", flush=True)
        elif args.world is None:
            print(f"== pretraining world -> {root} (seed {args.world_seed}, {args.world_scenes} scenes, "
                  f"{args.world_signals} signals)", flush=True)
            write_pretrain_world(root, args.world_seed, args.world_scenes, args.workers, args.world_signals)
        model_cfg = MiniVLMConfig(questions=args.questions)
        records = build_records(root, ("navtrain",), out / "qa-navtrain.jsonl", args.questions)
        print(f"== {len(records)} QA records ({out / 'qa-navtrain.jsonl'})", flush=True)
        model_dir = out / "train" / "model"
        if not args.eval_only:
            world = None if args.world else {"seed": args.world_seed, "scenes": args.world_scenes,
                                             "frames_per_log": WORLD_FRAMES_PER_LOG, "signals": args.world_signals}
            init_from = None
            if args.init_from is not None:
                init_from = shipped_model_dir() if args.init_from == "mini" else Path(args.init_from)
            model_dir = pretrain(records, out / "train", cfg, model_cfg, progress=False if args.no_progress else None,
                                 meta={"world": world}, init_from=init_from)
            checksum = directory_checksum(model_dir)
            (out / "train" / "model.sha256").write_text(checksum + "\n")
            print(f"== saved {model_dir} (sha256 of its files: {checksum})", flush=True)
        elif not (model_dir / "config.json").is_file():
            raise ValueError(f"--eval-only: no trained model in {model_dir}")
        held_out = build_records(root, ("navtest",), out / "qa-navtest.jsonl", args.questions)
        evaluations = [(out / "qa-navtest.jsonl", held_out, out / "eval-navtest.json")]
        if args.eval_data_root:
            other = Path(args.eval_data_root)
            path = out / f"qa-{other.name}-{args.eval_split}.jsonl"
            evaluations.append((path, build_records(other, (args.eval_split,), path, args.questions),
                                out / f"eval-{other.name}-{args.eval_split}.json"))
        for source, eval_records, target in evaluations:
            table = evaluate_model(model_dir, eval_records, records, target)
            print(f"\nteacher-forced answer accuracy, {len(eval_records)} scenes of {source.name}:\n")
            print(format_accuracy(table))
    except KeyboardInterrupt:
        print("diffadapter-pretrain-vlm: interrupted; run it again to resume", file=sys.stderr)
        return 130
    except (ValueError, OSError, KeyError) as err:
        print(f"diffadapter-pretrain-vlm: error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
