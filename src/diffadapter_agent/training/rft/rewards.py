"""PDM-score rewards (NAVSIM v1.1 PDMS or v2.2 EPDMS) for groups of sampled trajectories, scoring caches in memory.

The G candidates of a scene are scored together with its PDM-Closed reference (``pdms.score_batch``, which
also batches the simulation across the scenes of a step), and EP is normalised per (reference, candidate) pair,
exactly as NAVSIM v1 scores one trajectory at a time -- so the reward of a candidate never depends on the other
candidates of its group, and equals ``pdms.score(scene, candidates)`` row for row.

The reward weights are a config option: NAVSIM's 5:5:2 (EP:TTC:C) by default, ReCogDrive's 10:5:2 on request.
Whatever the reward weights, the logged ``score`` is the evaluation PDMS (5:5:2), so reward shaping shows up as
a gap between the two rather than as a silently inflated metric.

**EPDMS** (``RewardConfig(metric="epdms")``, ``diffadapter-rft --metric epdms``): each candidate's reward is its
NAVSIM v2.2 one-stage EPDMS (``pdms.epdms.score_epdms`` of the group against the scene's PDM-Closed reference),
with two choices where a GRPO group differs from NAVSIM's evaluation:

* two-frame extended comfort (EC) is left out, its weight dropped (``(5 EP + 5 TTC + 2 LK + 2 HC) / 14`` under
  the multipliers, what NAVSIM gives a token without a predecessor): EC compares a plan with the plan made
  0.5 s earlier in the same log, and the G candidates of a group are siblings of one frame, not consecutive
  frames;
* the human-penalty filter is on, as NAVSIM applies it: a metric the logged human fails (exactly 0) is 1 for
  every candidate of that scene, so the reward does not punish what the log itself does.

EP is normalised per (reference, candidate) pair, so here too a candidate's reward does not depend on its
siblings. NAVSIM v2.2 fixes the weights (``--reward-weights`` is for PDMS only). The logged sub-scores keep
the PDMS names: ``nc``, ``dac``, ``ep``, ``ttc`` are EPDMS's (after the filter), ``comfort`` is history
comfort (HC), and ``score`` is the reward's EPDMS. Scenes must be NAVSIM v2 scenes (a v2.2 metric-cache folder
or the bridge's v2 caches).

Scoring caches (``pdms.Scene`` objects) come from a ``loader(token)`` -- typically the split's scoring-cache
reader -- and are kept in an LRU of ``cache_capacity`` scenes, so an epoch over a split that fits reads every
cache from disk once.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

import pdms
from pdms.epdms import score_epdms
from pdms.results import PDMS_SUBSCORES

if TYPE_CHECKING:
    from pdms import EPDMSConfig, PDMSConfig, Scene

EVAL_WEIGHTS = (5.0, 5.0, 2.0)  # EP : TTC : comfort of the official NAVSIM v1 PDMS
METRICS = ("pdms", "epdms")  # NAVSIM v1.1 PDMS, NAVSIM v2.2 EPDMS


@dataclass(frozen=True)
class RewardConfig:
    """Reward = PDMS with configurable aggregation weights, or NAVSIM v2.2's EPDMS (its own weights)."""

    progress_weight: float = 5.0  # [-] EP weight (ReCogDrive: 10); PDMS only
    ttc_weight: float = 5.0  # [-] TTC weight; PDMS only
    comfort_weight: float = 2.0  # [-] comfort weight; PDMS only
    cache_capacity: int = 4096  # [scenes] scoring caches kept in memory (LRU)
    metric: str = "pdms"  # "pdms" (NAVSIM v1.1) or "epdms" (NAVSIM v2.2 one-stage, EC left out)

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise ValueError(f"reward metric must be one of {', '.join(METRICS)}, got {self.metric!r}")
        weights = (self.progress_weight, self.ttc_weight, self.comfort_weight)
        if any(w < 0 for w in weights) or sum(weights) <= 0:
            raise ValueError(f"reward weights (EP, TTC, C) must be >= 0 with a positive sum, got {weights}")
        if self.metric == "epdms" and weights != EVAL_WEIGHTS:
            raise ValueError(f"reward weights {weights} apply to PDMS only; the EPDMS reward uses NAVSIM v2.2's "
                             "weights (EP 5, TTC 5, LK 2, HC 2)")
        if self.cache_capacity < 1:
            raise ValueError(f"cache_capacity ({self.cache_capacity}) must be >= 1")

    @property
    def weights(self) -> tuple[float, float, float]:
        return (self.progress_weight, self.ttc_weight, self.comfort_weight)

    def scorer_config(self) -> "PDMSConfig | EPDMSConfig":
        """The scorer configuration that computes this reward: a ``PDMSConfig`` or an ``EPDMSConfig``."""
        if self.metric == "epdms":
            return pdms.EPDMSConfig()
        return pdms.PDMSConfig(progress_weight=self.progress_weight, ttc_weight=self.ttc_weight,
                               comfort_weight=self.comfort_weight)


def parse_weights(text: str) -> tuple[float, float, float]:
    """Parse ``"EP,TTC,C"`` (e.g. ``"5,5,2"`` or ``"10,5,2"``) into three non-negative floats."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise ValueError(f"reward weights must be three numbers 'EP,TTC,C', got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"reward weights must be numbers 'EP,TTC,C', got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"reward weights must be finite numbers, got {text!r}")
    if any(v < 0 for v in values) or sum(values) <= 0:
        raise ValueError(f"reward weights must be >= 0 with a positive sum, got {text!r}")
    return values  # type: ignore[return-value]


@dataclass(frozen=True)
class GroupScores:
    """Rewards and sub-scores of b groups of g candidates; every array has shape (b, g)."""

    reward: np.ndarray  # PDMS under the reward weights (EPDMS: the EPDMS without EC)
    score: np.ndarray  # PDMS under the evaluation weights (5:5:2) (EPDMS: = reward)
    nc: np.ndarray
    dac: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray  # EPDMS: history comfort (HC)

    def means(self) -> dict[str, float]:
        """Mean of every array (what the step log records)."""
        return {name: float(np.mean(getattr(self, name))) for name in ("reward", "score", *PDMS_SUBSCORES)}


class SceneCache:
    """LRU of scoring caches by token."""

    def __init__(self, loader: Callable[[str], "Scene"], capacity: int) -> None:
        self._loader = loader
        self._capacity = capacity
        self._items: OrderedDict[str, "Scene"] = OrderedDict()
        self.loads = 0  # scoring caches read through the loader so far
        self.load_seconds = 0.0  # [s] spent in the loader so far

    def __len__(self) -> int:
        return len(self._items)

    def get(self, token: str) -> "Scene":
        if token in self._items:
            self._items.move_to_end(token)
            return self._items[token]
        started = time.perf_counter()
        scene = self._loader(token)
        self.load_seconds += time.perf_counter() - started
        self.loads += 1
        self._items[token] = scene
        if len(self._items) > self._capacity:
            self._items.popitem(last=False)
        return scene


class PDMSReward:
    """Scores groups of trajectories with ``pdms.score`` (one batched call per step) or, for EPDMS,
    ``pdms.epdms.score_epdms`` (one call per scene)."""

    def __init__(self, loader: Callable[[str], "Scene"], config: RewardConfig = RewardConfig()) -> None:
        self.config = config
        self.scenes = SceneCache(loader, config.cache_capacity)
        self._reward_cfg = config.scorer_config()
        self._same_as_eval = tuple(config.weights) == EVAL_WEIGHTS
        self._eval_cfg = pdms.PDMSConfig()

    def __call__(self, tokens: Sequence[str], trajectories: np.ndarray) -> GroupScores:
        """Score ``trajectories`` (b, g, 8, 3), ego frame at t0 in metres / radians, of the scenes ``tokens``."""
        trajectories = np.asarray(trajectories, dtype=np.float64)
        if trajectories.ndim != 4 or trajectories.shape[2:] != (8, 3):
            raise ValueError(f"trajectories must have shape (scenes, group, 8, 3), got {trajectories.shape}")
        if len(tokens) != trajectories.shape[0]:
            raise ValueError(f"{len(tokens)} tokens for {trajectories.shape[0]} groups of trajectories")
        if not np.isfinite(trajectories).all():
            bad = [tokens[i] for i in range(len(tokens)) if not np.isfinite(trajectories[i]).all()]
            raise ValueError(f"trajectories of token(s) {bad[:5]} contain NaN or Inf")
        scenes = [self.scenes.get(token) for token in tokens]
        if self.config.metric == "epdms":
            return self._epdms(scenes, trajectories)
        results = pdms.score_batch(list(zip(scenes, trajectories)), self._reward_cfg)
        rows: dict[str, list[np.ndarray]] = {k: [] for k in ("reward", "score", *PDMS_SUBSCORES)}
        for result in results:
            rows["reward"].append(result.score)
            if self._same_as_eval:
                rows["score"].append(result.score)
            else:  # sub-scores (EP included) do not depend on the weights; only the aggregation does
                rows["score"].append(result.score_with(self._eval_cfg))
            for name in PDMS_SUBSCORES:
                rows[name].append(getattr(result, name))
        return GroupScores(**{k: np.stack(v).astype(np.float64) for k, v in rows.items()})

    def _epdms(self, scenes: Sequence["Scene"], trajectories: np.ndarray) -> GroupScores:
        rows: dict[str, list[np.ndarray]] = {k: [] for k in ("reward", "nc", "dac", "ep", "ttc", "comfort")}
        for scene, group in zip(scenes, trajectories):
            result = score_epdms(scene, group, self._reward_cfg)  # EC NaN: its weight is dropped
            rows["reward"].append(result.score)
            for name, key in (("nc", "nc"), ("dac", "dac"), ("ep", "ep"), ("ttc", "ttc"), ("comfort", "hc")):
                rows[name].append(getattr(result, key))
        arrays = {k: np.stack(v).astype(np.float64) for k, v in rows.items()}
        return GroupScores(score=arrays["reward"].copy(), **arrays)
