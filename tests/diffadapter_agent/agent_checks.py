"""A check shared by the tests of the history encoder's extensions (test_agent.py, test_slot_readout.py).

Imported by name (``from agent_checks import ...``), like the other helper modules of this folder.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch
from torch import nn


def assert_trains_memoises_and_round_trips(agent: Any, batch: Mapping[str, torch.Tensor], module: nn.Module,
                                           probe: Any, tmp_path) -> Any:
    """One training loss of `agent` on `batch` (2 scenes) reaches `module`'s parameters; the memoised condition
    gives the same loss as a fresh one; a saved checkpoint reloads to the same trajectories on the agent input
    `probe`. Returns the reloaded agent (its config is the caller's to check)."""
    from diffadapter_agent.agent import DiffAdapterAgent

    agent.train()
    loss = agent.compute_loss(batch, {"trajectory": torch.zeros(2, 8, 3)}, {})
    loss.backward()
    # in the graph (a fresh adapter is the identity, so the first gradients may reach W_up alone)
    assert all(p.grad is not None for p in module.parameters())
    frozen = agent.frozen_condition(batch)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    torch.testing.assert_close(agent.denoising_loss(batch, torch.zeros(2, 8, 3), gen(), frozen=frozen),
                               agent.denoising_loss(batch, torch.zeros(2, 8, 3), gen()))
    agent.eval()
    path = agent.save_checkpoint(tmp_path / "ckpt")
    loaded = DiffAdapterAgent(checkpoint_path=str(path), seed=agent._seed)
    loaded.initialize()
    np.testing.assert_array_equal(loaded.compute_trajectories([probe]), agent.compute_trajectories([probe]))
    return loaded
