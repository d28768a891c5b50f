"""Checkpoints that hold only what training changed: the trainable weights, the config and the pose statistics.

Layout of one checkpoint (a directory; see docs/checkpoint-format.md):

    <ckpt>/model.safetensors     trainable tensors by parameter name (the frozen backbone is never stored)
    <ckpt>/config.json           {"format", "format_version", "kind", "config": {...}, "meta": {...}}
    <ckpt>/normalization.json    pose normalisation statistics of the training data (absent for agents without)
    <ckpt>/optimizer.safetensors optional, for resuming: optimizer tensors and RNG state
    <ckpt>/trainer_state.json    optional, for resuming: step, epoch, optimizer/scheduler scalars

Tensors are stored in float32 or wider: a bf16/fp16 tensor (a head trained with an explicit
`trainable_dtype="bfloat16"`, or its AdamW moments) is widened on write, exactly, and loading casts to the
model's own dtype. With the default float32 master weights nothing is converted.

A checkpoint directory is written under a temporary name and moved into place with `os.replace`, so a reader
never sees half a checkpoint. Loading is strict: a missing, unexpected or mis-shaped key is a
`CheckpointError` that names it. Nothing is unpickled (no `torch.load`).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from pdms.atomic_files import atomic_write_text

FORMAT = "diffadapter-checkpoint"
FORMAT_VERSION = 1
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
NORMALIZATION_FILE = "normalization.json"
OPTIMIZER_FILE = "optimizer.safetensors"
TRAINER_STATE_FILE = "trainer_state.json"
LATEST_FILE = "LATEST"  # in a run's checkpoints/ folder: the name of the newest checkpoint directory


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not fit the model it is loaded into."""


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint. `tensors` are on the CPU."""

    path: Path
    kind: str  # which agent wrote it, e.g. "diffadapter" or "ego_status_mlp"
    config: Dict[str, Any]
    tensors: Dict[str, torch.Tensor]
    normalization: Optional[Dict[str, Any]] = None
    meta: Dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------- writing


_NARROW_FLOATS = (torch.bfloat16, torch.float16)


def storable(tensor: torch.Tensor) -> torch.Tensor:
    """`tensor` detached, contiguous, on the CPU, with bf16/fp16 widened to float32 (exact) for the checkpoint."""
    out = tensor.detach().to("cpu")
    if out.dtype in _NARROW_FLOATS:
        out = out.to(torch.float32)
    return out.contiguous()


def trainable_state_dict(module: torch.nn.Module) -> Dict[str, torch.Tensor]:
    """The parameters with `requires_grad`, detached, contiguous, on the CPU (what a checkpoint stores)."""
    return {
        name: param.detach().to("cpu").contiguous().clone()
        for name, param in module.named_parameters()
        if param.requires_grad
    }


def save_checkpoint(
    path: str | os.PathLike,
    tensors: Mapping[str, torch.Tensor],
    *,
    kind: str,
    config: Mapping[str, Any],
    normalization: Optional[Mapping[str, Any]] = None,
    meta: Optional[Mapping[str, Any]] = None,
    optimizer: Optional[torch.optim.Optimizer] = None,
    trainer_state: Optional[Mapping[str, Any]] = None,
) -> Path:
    """Write a checkpoint directory atomically and return its path.

    `optimizer` and `trainer_state` are only needed for resuming training; inference ignores them.
    An existing checkpoint at `path` is replaced as a whole.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        cpu = {k: storable(v) for k, v in tensors.items()}
        save_file(cpu, str(tmp / MODEL_FILE), metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION)})
        header = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind,
                  "config": dict(config), "meta": dict(meta or {})}
        _write_json(tmp / CONFIG_FILE, header)
        if normalization is not None:
            _write_json(tmp / NORMALIZATION_FILE, dict(normalization))
        if optimizer is not None:
            opt_tensors, opt_scalars = flatten_optimizer_state(optimizer)
            opt_tensors["rng.torch"] = torch.get_rng_state()
            save_file(opt_tensors, str(tmp / OPTIMIZER_FILE))
            _write_json(tmp / TRAINER_STATE_FILE, {"optimizer": opt_scalars, **dict(trainer_state or {})})
        elif trainer_state is not None:
            _write_json(tmp / TRAINER_STATE_FILE, dict(trainer_state))
        _replace_dir(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def write_latest(checkpoints_dir: str | os.PathLike, name: str) -> None:
    """Point `<checkpoints_dir>/LATEST` at the checkpoint directory `name` (atomic)."""
    atomic_write_text(Path(checkpoints_dir) / LATEST_FILE, name + "\n")


def _write_json(path: Path, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())


def _replace_dir(tmp: Path, final: Path) -> None:
    """Move `tmp` to `final`; an existing `final` is moved aside first and removed afterwards."""
    old = None
    if final.exists():
        old = final.parent / f".{final.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------------------------------- reading


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """Accept a checkpoint directory, a run directory or a `checkpoints/` folder (followed through `LATEST`)."""
    p = Path(path)
    if (p / MODEL_FILE).exists() or (p / CONFIG_FILE).exists():
        return p
    for folder in (p, p / "checkpoints"):
        latest = folder / LATEST_FILE
        if latest.is_file():
            name = latest.read_text().strip()
            if not (folder / name).is_dir():
                raise CheckpointError(f"{latest} names checkpoint '{name}', which does not exist in {folder}")
            return folder / name
    if not p.exists():
        raise CheckpointError(f"checkpoint not found: {p}")
    raise CheckpointError(f"{p} is neither a checkpoint directory (no {MODEL_FILE}) nor a run directory (no LATEST)")


def load_checkpoint(path: str | os.PathLike, *, expected_kind: Optional[str] = None) -> Checkpoint:
    """Read a checkpoint directory (or resolve a run directory to its newest checkpoint)."""
    ckpt = resolve_checkpoint(path)
    header = _read_json(ckpt / CONFIG_FILE)
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{ckpt / CONFIG_FILE}: 'format' is {header.get('format')!r}, expected {FORMAT!r}")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{ckpt / CONFIG_FILE}: format_version {version!r} is not supported "
                              f"(this code reads version {FORMAT_VERSION})")
    kind = header.get("kind")
    if expected_kind is not None and kind != expected_kind:
        raise CheckpointError(f"{ckpt} holds a '{kind}' checkpoint, expected '{expected_kind}'")
    for key in ("config", "meta"):
        if not isinstance(header.get(key, {}), dict):
            raise CheckpointError(f"{ckpt / CONFIG_FILE}: '{key}' must be an object")
    model_file = ckpt / MODEL_FILE
    if not model_file.is_file():
        raise CheckpointError(f"checkpoint {ckpt} has no {MODEL_FILE}")
    try:
        tensors = load_file(str(model_file), device="cpu")
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{model_file} is not a readable safetensors file: {err}") from None
    norm_file = ckpt / NORMALIZATION_FILE
    normalization = _read_json(norm_file) if norm_file.exists() else None
    return Checkpoint(path=ckpt, kind=str(kind), config=header["config"], tensors=tensors,
                      normalization=normalization, meta=header.get("meta", {}))


def _read_json(path: Path) -> Dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"missing checkpoint file {path}")
    try:
        obj = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path} is not valid JSON: {err}") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path} must hold a JSON object")
    return obj


def check_state_dict(expected: Mapping[str, torch.Tensor], found: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise a `CheckpointError` naming every missing, unexpected and mis-shaped key of `found` vs `expected`."""
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    misshaped = [f"{k}: checkpoint {tuple(found[k].shape)} vs model {tuple(expected[k].shape)}"
                 for k in sorted(set(expected) & set(found)) if tuple(found[k].shape) != tuple(expected[k].shape)]
    problems = key_problems(missing, unexpected, misshaped)
    if problems:
        raise CheckpointError(f"{source} does not fit the model: " + "; ".join(problems))


def key_problems(missing: Sequence[str], unexpected: Sequence[str], misshaped: Sequence[str], *,
                 missing_label: str = "missing keys") -> List[str]:
    """The parts of a strict-load error: each non-empty list of keys under its name, at most 8 keys shown."""
    named = ((missing_label, missing), ("unexpected keys", unexpected), ("mis-shaped keys", misshaped))
    return [f"{label} {_clip(list(keys))}" for label, keys in named if keys]


def _clip(items: list, limit: int = 8) -> str:
    shown = ", ".join(items[:limit])
    return f"[{shown}{f', ... ({len(items) - limit} more)' if len(items) > limit else ''}]"


def load_trainable_weights(module: torch.nn.Module, checkpoint: Checkpoint) -> None:
    """Copy the checkpoint's tensors into the module's trainable parameters, strictly (see `check_state_dict`)."""
    params = {n: p for n, p in module.named_parameters() if p.requires_grad}
    check_state_dict(params, checkpoint.tensors, str(checkpoint.path / MODEL_FILE))
    with torch.no_grad():
        for name, param in params.items():
            param.copy_(checkpoint.tensors[name].to(dtype=param.dtype, device=param.device))


# ----------------------------------------------------------------------------------------------------- resuming


def directory_checksum(directory: Path) -> str:
    """sha256 over the sorted (relative name, file sha256) pairs of a directory's files: the checksum of a model
    directory (`diffadapter-pretrain-vlm` records it; `diffadapter-paper-trends` keys its runs with it)."""
    digest = hashlib.sha256()
    for file in sorted(p for p in Path(directory).rglob("*") if p.is_file()):
        file_digest = hashlib.sha256()
        with open(file, "rb") as stream:  # streamed: an 8B model's shards are several GB each
            for block in iter(lambda: stream.read(1 << 20), b""):
                file_digest.update(block)
        file_sha = file_digest.hexdigest()
        digest.update(f"{file.relative_to(directory).as_posix()}\0{file_sha}\n".encode())
    return digest.hexdigest()


def backbone_fingerprint(backbone: torch.nn.Module, *, legacy: bool = False) -> str:
    """Hash of a few frozen tensors: tells whether a checkpoint was trained on this very backbone.

    The values are hashed at bf16 precision, so the same weights loaded in float32, bf16 or float64 give the same
    fingerprint (a head trained over a float32 backbone runs over its bf16 copy). `legacy=True`: the hash that
    checkpoints written before this rule hold (values rounded to 4 decimals, which depends on the dtype).
    """
    digest = hashlib.sha256()
    named = dict(backbone.named_parameters())
    for name in sorted(named)[:: max(1, len(named) // 8)][:8]:
        values = named[name].detach().reshape(-1)[:1024]
        digest.update(name.encode())
        if legacy:
            digest.update(np.round(values.float().cpu().numpy(), 4).tobytes())
        else:
            digest.update(values.to(torch.bfloat16).float().cpu().numpy().tobytes())
    return digest.hexdigest()[:16]


def check_backbone_fingerprint(checkpoint: Checkpoint, backbone: torch.nn.Module, backbone_name: str) -> None:
    """CheckpointError when `meta.backbone_fingerprint` names another backbone (either hash rule matches)."""
    stored = checkpoint.meta.get("backbone_fingerprint")
    accepted = (backbone_fingerprint(backbone), backbone_fingerprint(backbone, legacy=True))
    if stored is not None and stored not in accepted:
        raise CheckpointError(f"{checkpoint.path} was trained on a different backbone than {backbone_name!r} "
                              f"(fingerprint mismatch)")


def flatten_optimizer_state(optimizer: torch.optim.Optimizer) -> tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
    """Split `optimizer.state_dict()` into safetensors-ready tensors and JSON-ready scalars."""
    sd = optimizer.state_dict()
    tensors: Dict[str, torch.Tensor] = {}
    scalars: Dict[str, Any] = {"param_groups": sd["param_groups"], "state": {}}
    for idx, state in sd["state"].items():
        for key, value in state.items():
            if torch.is_tensor(value):
                tensors[f"state.{idx}.{key}"] = storable(value)  # load_state_dict casts back to the param's dtype
            else:
                scalars["state"].setdefault(str(idx), {})[key] = value
    return tensors, scalars


def load_training_state(path: str | os.PathLike, optimizer: torch.optim.Optimizer) -> Dict[str, Any]:
    """Restore the optimizer and the torch RNG from a checkpoint; return its trainer state (step, epoch, ...)."""
    ckpt = resolve_checkpoint(path)
    state = _read_json(ckpt / TRAINER_STATE_FILE)
    opt_file = ckpt / OPTIMIZER_FILE
    try:
        tensors = load_file(str(opt_file), device="cpu")
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{opt_file} is not a readable safetensors file: {err}") from None
    scalars = state.get("optimizer")
    if not isinstance(scalars, dict) or "param_groups" not in scalars:
        raise CheckpointError(f"{ckpt / TRAINER_STATE_FILE} has no optimizer section; cannot resume from it")
    opt_state: Dict[int, Dict[str, Any]] = {}
    for name, value in tensors.items():
        if name == "rng.torch":
            continue
        _, idx, key = name.split(".", 2)
        opt_state.setdefault(int(idx), {})[key] = value
    for idx, extra in scalars.get("state", {}).items():
        opt_state.setdefault(int(idx), {}).update(extra)
    n_expected = sum(len(g["params"]) for g in optimizer.state_dict()["param_groups"])
    n_found = sum(len(g["params"]) for g in scalars["param_groups"])
    if n_expected != n_found:
        raise CheckpointError(f"{ckpt}: optimizer state covers {n_found} parameters, the model trains {n_expected}")
    try:
        optimizer.load_state_dict({"state": opt_state, "param_groups": scalars["param_groups"]})
    except (ValueError, KeyError, RuntimeError) as err:
        raise CheckpointError(f"{opt_file} does not fit the optimizer: {err}") from None
    if "rng.torch" in tensors:
        torch.set_rng_state(tensors["rng.torch"])
    return {k: v for k, v in state.items() if k != "optimizer"}
