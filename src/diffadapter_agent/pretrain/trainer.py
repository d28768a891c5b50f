"""The mini-VLM's pretraining loop and its teacher-forced evaluation.

Each logged step names its batch's scenes (``log_name/token``), so a run's first steps can be replayed from the
logs they drew alone (`tests/diffadapter_agent/test_mini_vlm.py`). Loss: Hugging Face's causal-LM cross-entropy
(`Qwen3VLForConditionalGeneration(..., labels=...)`), with labels on the answer tokens only. Batches are drawn
per step from ``default_rng([seed, step])`` (no sampler state), so a run resumed from a checkpoint draws exactly
the batches an uninterrupted run draws. Checkpoints (model and optimizer weights, step) are written to a fresh
folder and swapped in by rename; the loss log is truncated to the checkpoint's step on resume. A run may start
from the weights of an earlier mini-VLM (`start_from`, continued pretraining).
"""
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from diffadapter_agent.model.backbone.slots import BIN_TOKENS, SLOTS, bin_value
from diffadapter_agent.model.checkpoint import directory_checksum

from .data import encode_batch, majority_answers, slot_positions
from .model import MiniVLMConfig, build_mini_vlm
from .qa import NUMERIC_FIELDS, parse_numbers


@dataclass(frozen=True)
class PretrainConfig:
    steps: int = 4800  # optimizer steps
    batch_size: int = 8  # frames per step
    lr: float = 2e-3  # peak learning rate (AdamW)
    min_lr: float = 1e-4  # cosine floor
    warmup_steps: int = 15
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0  # weight init and batch draws
    save_every: int = 100  # steps between checkpoints
    threads: Optional[int] = None  # torch CPU threads (None: torch's default)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0 or self.min_lr < 0:
            raise ValueError("lr must be > 0 and min_lr >= 0")


def lr_at(cfg: PretrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * min(t, 1.0)))


def batch_indices(seed: int, step: int, n: int, batch: int) -> np.ndarray:
    return np.random.default_rng([seed, step]).choice(n, size=min(batch, n), replace=False)


def _save_checkpoint(ckpt: Path, model, optimizer, step: int) -> None:
    from safetensors.torch import save_file

    tmp = ckpt.with_name(ckpt.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp / "model.safetensors"))
    torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
    (tmp / "state.json").write_text(json.dumps({"step": step}) + "\n")
    old = ckpt.with_name(ckpt.name + ".old")
    if ckpt.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(ckpt, old)
    os.replace(tmp, ckpt)
    if old.exists():
        shutil.rmtree(old)


def _load_checkpoint(ckpt: Path, model, optimizer) -> int:
    from safetensors.torch import load_file

    for folder in (ckpt, ckpt.with_name(ckpt.name + ".old")):
        if (folder / "state.json").is_file():
            model.load_state_dict(load_file(str(folder / "model.safetensors")))
            optimizer.load_state_dict(torch.load(folder / "optimizer.pt", weights_only=True))
            return int(json.loads((folder / "state.json").read_text())["step"])
    return 0


def _read_log(path: Path, upto: int) -> List[dict]:
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["step"] < upto]


def start_from(model, processor, init_from: Path) -> None:
    """Load the weights of the mini-VLM directory `init_from` into `model` (continued pretraining), strictly:
    its tokenizer must be `processor`'s and its tensors must be `model`'s, name for name and shape for shape."""
    from transformers import Qwen3VLForConditionalGeneration

    from ..model.backbone.processor import load_processor

    init_from = Path(init_from)
    if not (init_from / "config.json").is_file():
        raise ValueError(f"--init-from {init_from}: not a model directory (no config.json)")
    if load_processor(init_from, local_files_only=True).tokenizer.get_vocab() != processor.tokenizer.get_vocab():
        raise ValueError(f"--init-from {init_from}: its tokenizer is not the one of this model config "
                         "(another --questions set?)")
    source = Qwen3VLForConditionalGeneration.from_pretrained(str(init_from), dtype="float32")
    try:
        model.load_state_dict(source.state_dict(), strict=True)
    except RuntimeError as err:
        first = str(err).strip().splitlines()[-1].strip()
        raise ValueError(f"--init-from {init_from}: its weights do not fit this model config ({first})") from None


def pretrain(records: Sequence[dict], out: Path, cfg: PretrainConfig = PretrainConfig(),
             model_cfg: MiniVLMConfig = MiniVLMConfig(), progress: Optional[bool] = None,
             meta: Optional[dict] = None, init_from: Optional[Path] = None) -> Path:
    """Train on `records` for `cfg.steps` steps below `out` (resuming); returns the saved model directory.
    `meta` (e.g. the world's seed and size) is recorded in ``pretrain_config.json`` beside the run's settings.
    `init_from`: a mini-VLM directory whose weights the run starts from instead of a fresh init under
    `cfg.seed` (continued pretraining; its checksum is recorded); the optimizer and the schedule start afresh."""
    from tqdm.auto import tqdm

    if not records:
        raise ValueError("no QA records to pretrain on")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    model, processor = build_mini_vlm(model_cfg, cfg.seed)
    start_meta = {}
    if init_from is not None:
        start_from(model, processor, init_from)
        start_meta = {"init_from": {"path": str(init_from), "sha256": directory_checksum(Path(init_from))}}
    model.train()
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2]
    other = [p for n, p in model.named_parameters() if p.dim() < 2]
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                   {"params": other, "weight_decay": 0.0}], lr=cfg.lr)
    ckpt = out / "checkpoint"
    settings = out / "pretrain_config.json"
    if settings.is_file() and (ckpt / "state.json").is_file():  # a resumed run keeps its starting point
        before = json.loads(settings.read_text()).get("init_from")
        if before != start_meta.get("init_from"):
            raise ValueError(f"{out} holds a run started from "
                             f"{before['path'] if before else 'a fresh init'}, not from "
                             f"{init_from if init_from is not None else 'a fresh init'}; use another --out")
    start = _load_checkpoint(ckpt, model, optimizer)
    log_path = out / "losses.jsonl"
    rows = _read_log(log_path, start)
    log_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    settings.write_text(json.dumps({"pretrain": asdict(cfg), "model": model_cfg.to_dict(),
                                                          "records": len(records)} | start_meta | dict(meta or {}),
                                                         indent=1) + "\n")
    bar = tqdm(total=cfg.steps, initial=start, desc="pretrain", disable=progress is False)
    with open(log_path, "a") as log:
        for step in range(start, cfg.steps):
            batch = [records[i] for i in batch_indices(cfg.seed, step, len(records), cfg.batch_size)]
            enc = encode_batch(batch, processor)
            enc.pop("answer_index")
            for group in optimizer.param_groups:
                group["lr"] = lr_at(cfg, step)
            loss = model(**enc).loss
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            value = float(loss.detach())
            log.write(json.dumps({"step": step, "loss": round(value, 6), "lr": lr_at(cfg, step),
                                  "scenes": [f"{rec.get('log_name')}/{rec.get('token')}" for rec in batch]}) + "\n")
            log.flush()
            bar.update(1)
            bar.set_postfix(loss=f"{value:.3f}")
            if (step + 1) % cfg.save_every == 0 or step + 1 == cfg.steps:
                _save_checkpoint(ckpt, model, optimizer, step + 1)
    bar.close()
    return save_model(model, processor, out / "model")


def save_model(model, processor, directory: Path) -> Path:
    """`save_pretrained` of the model (float32 safetensors) and the processor, written to a fresh folder."""
    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    model.eval()
    model.save_pretrained(tmp)
    processor.save_pretrained(tmp)
    if directory.exists():
        shutil.rmtree(directory)
    os.replace(tmp, directory)
    return directory


@torch.no_grad()
def answer_accuracy(model, processor, records: Sequence[dict], batch_size: int = 16,
                    train_records: Optional[Sequence[dict]] = None) -> Dict[str, Dict[str, Any]]:
    """Teacher-forced exact-match accuracy per question type: an answer counts as right when the model's
    next-token argmax equals every token of it (given the image, the earlier questions and the true earlier
    answers). Beside it, the accuracy of always giving the majority answer of `train_records` (default: of
    `records` themselves, an upper bound for that baseline).

    Numeric questions (`qa.NUMERIC_FIELDS`) also get their numbers read back: the argmax tokens over the answer
    (each predicted after the true tokens before it) are decoded and parsed, and the mean absolute error per
    group of numbers is given beside that of always answering the training records' mean (`mae`, `mean_mae`);
    `readable` is the share of answers with numbers whose prediction parses to as many numbers.

    Scene slots (records with ``slots``) get one row each, keyed ``slot:<name>``: the bin the model ranks first
    among the bin tokens at the slot's position, exact and within one bin (`within_one`), beside the training
    records' most frequent bin; `mae` / `mean_mae` compare bin centres (scenes with a lead only, for the lead
    slots; a predicted "no lead" there is scored as the mean) with the true bin's centre, for the model and for
    always giving the training records' mean."""
    model.eval()
    types = list(dict.fromkeys(q for rec in records for q, _ in rec["qa"]))  # in the order asked
    hits = {q: 0 for q in types}
    totals = {q: 0 for q in types}
    numeric = [q for q in types if q in NUMERIC_FIELDS]
    errors: Dict[str, List[List[float]]] = {q: [] for q in numeric}  # per answer with numbers: |pred - true|
    truths: Dict[str, List[List[float]]] = {q: [] for q in numeric}
    tokenizer = processor.tokenizer
    slotted = [rec for rec in records if "slots" in rec]
    slot_pred: List[List[int]] = []  # per slotted record: the predicted bin of each slot
    bin_ids = torch.tensor(tokenizer.convert_tokens_to_ids(list(BIN_TOKENS))) if slotted else None
    for i in range(0, len(records), batch_size):
        batch = list(records[i:i + batch_size])
        enc = encode_batch(batch, processor)
        labels, which = enc.pop("labels"), enc.pop("answer_index")
        logits = model(**enc).logits  # (B, L, V)
        rows = [b for b, rec in enumerate(batch) if "slots" in rec]
        if rows:
            where = slot_positions(enc["input_ids"][rows], tokenizer)  # (b, S)
            at = logits[torch.tensor(rows)[:, None], where]  # (b, S, V)
            slot_pred.extend(at[..., bin_ids].argmax(-1).tolist())
        pred = logits[:, :-1].argmax(-1)
        target, idx = labels[:, 1:], which[:, 1:]
        for b, rec in enumerate(batch):
            for k, (qtype, answer) in enumerate(rec["qa"]):
                sel = idx[b] == k
                hits[qtype] += int(bool((pred[b][sel] == target[b][sel]).all()))
                totals[qtype] += 1
                if qtype in errors:
                    true = parse_numbers(qtype, answer)
                    if not true:  # "None.": no numbers to compare
                        continue
                    got = parse_numbers(qtype, tokenizer.decode(pred[b][sel], skip_special_tokens=True))
                    truths[qtype].append(true)
                    if got:  # an unreadable answer counts against `readable`, not in the error
                        errors[qtype].append([abs(a - t) for a, t in zip(got, true)])
    source = train_records if train_records is not None else records
    majority = majority_answers(source)
    base = {q: 0 for q in types}
    for rec in records:
        for qtype, answer in rec["qa"]:
            base[qtype] += int(majority.get(qtype) == answer)
    table: Dict[str, Dict[str, Any]] = {
        q: {"n": totals[q], "accuracy": hits[q] / totals[q] if totals[q] else float("nan"),
            "majority": base[q] / totals[q] if totals[q] else float("nan"),
            "majority_answer": majority.get(q, "")} for q in types}
    for q in numeric:
        train_values = [v for rec in source for t, a in rec["qa"] if t == q for v in [parse_numbers(q, a)] if v]
        mean = np.mean(train_values, axis=0) if train_values else None
        row = table[q]
        row["with_numbers"] = len(truths[q])
        row["readable"] = len(errors[q]) / len(truths[q]) if truths[q] else float("nan")
        row["mae"], row["mean_mae"] = {}, {}
        err = np.array(errors[q]) if errors[q] else None
        ref = np.abs(np.array(truths[q]) - mean) if truths[q] and mean is not None else None
        col = 0
        for name, count in NUMERIC_FIELDS[q]:
            row["mae"][name] = float(err[:, col:col + count].mean()) if err is not None else float("nan")
            row["mean_mae"][name] = float(ref[:, col:col + count].mean()) if ref is not None else float("nan")
            col += count
    if slotted:
        table.update(_slot_table(np.array([rec["slots"] for rec in slotted]), np.array(slot_pred),
                                 np.array([rec["slots"] for rec in source if "slots" in rec])))
    return table


def _slot_table(true: np.ndarray, pred: np.ndarray, train: np.ndarray) -> Dict[str, Dict[str, Any]]:
    """Rows of `answer_accuracy` for the scene slots; true / pred (N, S) and train (M, S) bin indices."""
    out: Dict[str, Dict[str, Any]] = {}
    for j, (name, unit, kind, limit) in enumerate(SLOTS):
        values = (bin_value(kind, limit, k) for k in range(len(BIN_TOKENS)))
        centre = np.array([np.nan if v is None else v for v in values])
        t, p = true[:, j], pred[:, j]
        majority = int(np.bincount(train[:, j], minlength=len(BIN_TOKENS)).argmax()) if len(train) else -1
        known = ~np.isnan(centre[t])  # the true bin has a value (a lead vehicle, for the lead slots)
        train_values = centre[train[:, j]] if len(train) else np.array([])
        mean = float(np.nanmean(train_values)) if np.isfinite(train_values).any() else float("nan")
        guess = np.where(np.isnan(centre[p]), mean, centre[p])  # "no lead" where there is one: scored as the mean
        out[f"slot:{name}"] = {
            "n": int(len(t)), "accuracy": float((p == t).mean()) if len(t) else float("nan"),
            "within_one": float((np.abs(p - t) <= 1).mean()) if len(t) else float("nan"),
            "majority": float((t == majority).mean()) if len(t) else float("nan"), "majority_bin": majority,
            "unit": unit, "with_values": int(known.sum()),
            "mae": float(np.abs(guess[known] - centre[t][known]).mean()) if known.any() else float("nan"),
            "mean_mae": float(np.abs(mean - centre[t][known]).mean()) if known.any() else float("nan")}
    return out
