"""Per-step records of an RFT run: a JSON-lines log that survives resumption, and the curves as PNG.

One :class:`StepRecord` per optimizer step, plus an :class:`EvalRecord` per evaluation, in ``rft_log.jsonl`` of
the run directory: the training run log (:class:`~diffadapter_agent.training.runlog.RunLog`, shared with SFT), so
on resume the records past the checkpoint's step are dropped and a crashed run never shows a step twice.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from pdms.results import PDMS_SUBSCORES

from ..runlog import RunLog

SUBSCORES = ("score", *PDMS_SUBSCORES)  # logged per step: the PDMS and what it aggregates


@dataclass(frozen=True)
class StepRecord:
    """What one optimizer step logs (means over the step's scenes and chains unless noted)."""

    step: int  # [-] optimizer step, 1-based
    epoch: int  # [-] 0-based epoch the step belongs to
    lr: float  # [-] learning rate used for the step
    loss: float  # total loss
    pg_loss: float  # policy-gradient term
    bc_loss: float  # teacher-chain BC term (before its weight)
    ref_loss: float  # SFT-reference regulariser (before its weight)
    reward_mean: float  # mean reward of the sampled chains
    reward_std: float  # mean over groups of the within-group std (unbiased)
    zero_variance_fraction: float  # share of groups whose rewards were all equal
    abs_advantage: float  # mean |A| over chains
    clamp_fraction: float  # share of log-density coordinates outside the clamp (no gradient)
    grad_norm: float  # gradient norm before clipping
    score: float  # PDMS of the samples, evaluation weights (5:5:2) -- even when the reward uses others
    nc: float
    dac: float
    ep: float
    ttc: float
    comfort: float
    time_sampling: float  # [s] condition encoding + G chains + BC reference chain, no grad
    time_scoring: float  # [s] denormalisation + batched PDMS (includes time_loading)
    time_loading: float  # [s] part of time_scoring spent reading scoring caches (first use of a scene)
    time_backward: float  # [s] log-prob pass with grad, losses, backward, optimizer step
    time_total: float  # [s] the whole step

    def to_json(self) -> str:
        return json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                           for k, v in asdict(self).items()})

    @staticmethod
    def from_dict(d: dict) -> "StepRecord":
        names = {f.name for f in fields(StepRecord)}
        missing = names - set(d)
        if missing:
            raise ValueError(f"step record lacks fields {sorted(missing)}")
        return StepRecord(**{k: (float("nan") if d[k] is None else d[k]) for k in names})


@dataclass(frozen=True)
class EvalRecord:
    """Deterministic-sampling PDMS of the policy on an evaluation split, logged at the end of an epoch."""

    step: int
    epoch: int
    split: str
    scenes: int
    score: float
    nc: float
    dac: float
    ep: float
    ttc: float
    comfort: float


LOG_FILE = "rft_log.jsonl"


class RFTLog(RunLog):
    """``rft_log.jsonl`` in ``directory``: the run log (:mod:`~diffadapter_agent.training.runlog`) with typed lines.

    Every line carries ``kind``: ``"step"`` (a :class:`StepRecord`) or ``"eval"`` (an :class:`EvalRecord`).
    """

    def __init__(self, directory: str | os.PathLike, enabled: bool = True) -> None:
        super().__init__(Path(directory) / LOG_FILE, enabled)

    def append(self, record: StepRecord | EvalRecord) -> None:  # type: ignore[override]
        if isinstance(record, StepRecord):
            super().append({"kind": "step", **json.loads(record.to_json())})
        else:
            super().append({"kind": "eval", **asdict(record)})

    def read(self) -> tuple[list[StepRecord], list[EvalRecord]]:
        """(step records, evaluation records), each in log order."""
        steps: list[StepRecord] = []
        evals: list[EvalRecord] = []
        for lineno, d in enumerate(self.records(), start=1):
            kind = d.pop("kind", None)
            if kind == "step":
                steps.append(StepRecord.from_dict(d))
            elif kind == "eval":
                evals.append(EvalRecord(**d))
            else:
                raise ValueError(f"{self.path}: record {lineno}: unknown record kind {kind!r}")
        return steps, evals


def moving_average(values: list[float], window: int) -> list[float]:
    """Trailing mean over up to ``window`` values (the first points average what exists so far)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def plot_curves(steps: list[StepRecord], evals: list[EvalRecord], path: str | os.PathLike) -> Path:
    """Write a 2x3 figure of the run's curves to ``path`` (PNG) and return the path.

    Per-step rewards and sub-scores are noisy (8 scenes a step); the sub-score panel and the thick reward line
    are trailing means over ~1/15 of the run.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    x = [r.step for r in steps]
    window = max(1, len(steps) // 15)

    ax = axes[0, 0]
    mean = [r.reward_mean for r in steps]
    std = [r.reward_std for r in steps]
    ax.plot(x, mean, lw=0.8, alpha=0.6, label="reward mean")
    ax.plot(x, moving_average(mean, window), lw=2.0, color="C0", label=f"trailing mean ({window} steps)")
    ax.fill_between(x, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)], alpha=0.25,
                    label="± within-group std")
    if evals:
        ax.plot([e.step for e in evals], [e.score for e in evals], "o-", label="eval PDMS (deterministic)")
    ax.set_title("reward")
    ax.legend(fontsize=8)

    ax = axes[0, 1]
    for name in SUBSCORES:
        ax.plot(x, moving_average([getattr(r, name) for r in steps], window), label=name)
    ax.set_title(f"sample sub-scores (5:5:2 PDMS), trailing mean of {window}")
    ax.legend(fontsize=8)

    ax = axes[0, 2]
    ax.plot(x, [r.zero_variance_fraction for r in steps], label="zero-variance groups")
    ax.plot(x, [r.clamp_fraction for r in steps], label="log-density clamp hits")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title("fractions")
    ax.legend(fontsize=8)

    ax = axes[1, 0]
    ax.plot(x, [r.pg_loss for r in steps], label="policy gradient")
    ax.plot(x, [r.bc_loss for r in steps], label="teacher-chain BC (unweighted)")
    ax.set_title("losses")
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    ax.plot(x, [r.ref_loss for r in steps], label="SFT-reference regulariser (unweighted)")
    ax.plot(x, [r.grad_norm for r in steps], label="grad norm (pre-clip)")
    ax.set_yscale("log")
    ax.set_title("regulariser / gradient")
    ax.legend(fontsize=8)

    ax = axes[1, 2]
    ax.stackplot(x, [r.time_sampling for r in steps], [r.time_scoring for r in steps],
                 [r.time_backward for r in steps], labels=["sampling", "scoring", "backward"])
    ax.set_title("time per step [s]")
    ax.legend(fontsize=8, loc="upper left")

    for ax in axes.flat:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
