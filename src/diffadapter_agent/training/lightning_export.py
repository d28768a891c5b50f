"""A PyTorch Lightning callback that exports this project's checkpoint format during NAVSIM's `run_training.py`.

NAVSIM's trainer saves Lightning `.ckpt` files holding every parameter (frozen backbone included, keys prefixed
`agent.`). Whenever Lightning saves one, this callback also writes the trainable weights, setup and pose
normalisation as `<default_root_dir>/diffadapter_checkpoints/step_NNNNNN/` (docs/checkpoint-format.md) and
points `LATEST` at it, so `pdms-eval --checkpoint <default_root_dir>/diffadapter_checkpoints` works directly.

Imported only by `DiffAdapterAgent.get_training_callbacks()`, and only when `pytorch_lightning` is installed.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import pytorch_lightning as pl

from diffadapter_agent.model.checkpoint import write_latest

EXPORT_DIR = "diffadapter_checkpoints"


class ExportCheckpointCallback(pl.Callback):
    def __init__(self, agent: Any):
        super().__init__()
        self._agent = agent

    def on_save_checkpoint(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule", checkpoint: dict) -> None:
        if not trainer.is_global_zero or self._agent.normalizer is None:
            return
        folder = Path(trainer.default_root_dir) / EXPORT_DIR
        name = f"step_{trainer.global_step:06d}"
        self._agent.save_checkpoint(folder / name, meta={"source": "navsim run_training.py",
                                                         "epoch": trainer.current_epoch,
                                                         "step": trainer.global_step})
        write_latest(folder, name)
