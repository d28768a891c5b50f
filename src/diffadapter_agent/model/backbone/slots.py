"""The scene slots: the tokens, the answer bins and what each slot holds (docs/mini-vlm.md, "Scene slots").

A mini driving-VLM pretrained with ``--questions slots`` has the `SLOT_TOKENS` and `BIN_TOKENS` in its
vocabulary. The planner's prompt ends with the slot tokens (`backbone.prompt.SLOT_LINE`), and at slot s the VLM
was taught to state one number about the frame (`SLOTS[s]`) as one of the bins. Pretraining writes the labels
(`pretrain.qa.slot_bins`); the planner reads the answers back (`QwenVLBackbone.slot_answers`, `stated_values`).

Bins. A signed quantity gets bins 0..SLOT_BINS - 2 over [-range, +range] with edges range * t|t| (t evenly spaced
in [-1, 1]: finest near 0), values beyond the range in the end bins; the gap gets SLOT_BINS - 1 even bins over
[0, range]; the last bin, `NO_LEAD_BIN`, is "no lead vehicle" for both lead slots.
"""
from __future__ import annotations

from typing import Any, Optional, Tuple

import numpy as np
import torch

SLOT_BINS = 20
SLOT_TOKENS = tuple(f"<|slot_{i}|>" for i in range(12))  # in prompt order, one per `SLOTS` entry
BIN_TOKENS = tuple(f"<|bin_{i}|>" for i in range(SLOT_BINS))  # a slot's answer is one of these
NO_LEAD_BIN = SLOT_BINS - 1
# (name, unit, kind, range): kind "y" / "heading", the route's lane centre ahead (`SceneFacts.route_ahead` at
# `navsim_bridge.facts.ROUTE_AHEAD`, ego frame, + left); "gap" / "closing", the lead vehicle
SLOTS: Tuple[Tuple[str, str, str, float], ...] = (
    tuple((f"lane centre y at {d} m", "m", "y", r) for d, r in zip((5, 10, 20, 30, 40), (2.0, 4.0, 8.0, 14.0, 20.0)))
    + tuple((f"lane centre heading at {d} m", "rad", "heading", r)
            for d, r in zip((5, 10, 20, 30, 40), (0.2, 0.35, 0.6, 0.9, 1.2)))
    + (("lead gap", "m", "gap", 60.0), ("lead closing speed", "m/s", "closing", 8.0)))
LEAD_KINDS = ("gap", "closing")
# `stated_values` width: every slot's value, then P(no lead vehicle) of each lead slot
STATED_DIM = len(SLOTS) + sum(kind in LEAD_KINDS for _, _, kind, _ in SLOTS)


def has_scene_slots(tokenizer: Any) -> bool:
    """Whether `tokenizer` holds every scene-slot and answer-bin token (then the prompt ends with the slot line)."""
    if tokenizer is None:
        return False
    vocab = tokenizer.get_vocab()
    return all(token in vocab for token in SLOT_TOKENS + BIN_TOKENS)


def slot_edges(kind: str, limit: float) -> np.ndarray:
    """(SLOT_BINS,) bin edges of a slot (SLOT_BINS - 1 bins; see the module docstring)."""
    if kind == "gap":
        return np.linspace(0.0, limit, SLOT_BINS)
    t = np.linspace(-1.0, 1.0, SLOT_BINS)
    return limit * t * np.abs(t)


def value_bin(kind: str, limit: float, value: float) -> int:
    """The bin of `value` in a slot (the end bins take what lies beyond the range)."""
    if kind == "gap":
        return int(np.clip(value / limit * (SLOT_BINS - 1), 0, SLOT_BINS - 2))
    return int(np.clip(np.searchsorted(slot_edges(kind, limit), value) - 1, 0, SLOT_BINS - 2))


def bin_value(kind: str, limit: float, index: int) -> Optional[float]:
    """The centre of bin `index` of a slot (None for the no-lead bin of a lead slot)."""
    if index >= SLOT_BINS - 1:
        return None
    edges = slot_edges(kind, limit)
    return float((edges[index] + edges[index + 1]) / 2)


def bin_centres() -> np.ndarray:
    """(S, SLOT_BINS - 1) every slot's bin centres in units of its range (signed slots in [-1, 1], the gap [0, 1])."""
    edges = np.stack([slot_edges(kind, limit) / limit for _, _, kind, limit in SLOTS])  # (S, SLOT_BINS)
    return (edges[:, :-1] + edges[:, 1:]) / 2


def stated_values(answers: torch.Tensor) -> torch.Tensor:
    """What the VLM states at its slots, as numbers: (B, S, SLOT_BINS) bin probabilities -> (B, STATED_DIM).

    Columns: for each slot, the expected bin centre in units of the slot's range under the distribution renormalised
    over the value bins (the no-lead bin left out); then, for each lead slot, the probability of "no lead vehicle".
    """
    if answers.dim() != 3 or tuple(answers.shape[1:]) != (len(SLOTS), SLOT_BINS):
        raise ValueError(f"slot answers must have shape (B, {len(SLOTS)}, {SLOT_BINS}), got {tuple(answers.shape)}")
    centres = torch.as_tensor(bin_centres(), dtype=answers.dtype, device=answers.device)  # (S, V - 1)
    values = answers[..., :-1]
    expected = (values * centres).sum(-1) / values.sum(-1).clamp_min(1e-6)  # (B, S)
    lead = [s for s, (_, _, kind, _) in enumerate(SLOTS) if kind in LEAD_KINDS]
    return torch.cat([expected, answers[:, lead, NO_LEAD_BIN]], dim=-1)
