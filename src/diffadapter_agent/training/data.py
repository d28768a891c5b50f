"""Data preparation shared by SFT and RFT: a split's feature cache, its scoring scenes, the validation hold-out.

* :func:`feature_cache` / :func:`feature_entries`: the agent's feature cache of a split (default
  ``<exp_root or out>/feature_cache/<split>``), its missing entries built first -- under torchrun every rank builds
  a disjoint share, all wait at a barrier, then every rank lists the same entries.
* :func:`scoring_scenes`: a ``navsim_bridge.cache.ScoringCache`` (token -> ``pdms.Scene``) of the split's caches
  (default ``<exp_root or .>/metric_cache/<split>``, ``metric_cache_v2/<split>`` for EPDMS); the missing caches
  are built first by rank 0 (one file per log, so they are not split between ranks) while the others wait. A
  folder written by NAVSIM's own ``run_metric_caching.py`` is read as it is (nothing is built into it; tokens
  it lacks are left out). SFT scores its validation PDMS with them, RFT its rewards and evaluations.
* :func:`hold_out_logs`: SFT's validation split when none is given (whole logs, never a log on both sides).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np

from navsim_bridge.cache.build import CacheConfig
from navsim_bridge.cache.reader import ScoringCache
from navsim_bridge.cache.runner import build_caches

from ..agent.feature_cache import CacheEntry, FeatureCache, build_feature_cache, entries_by_log
from .distributed import DistInfo, barrier


def feature_cache(agent: Any, split: Any, paths: Any, root: Optional[Path], out: Path) -> FeatureCache:
    """The agent's feature cache of ``split``: ``root``, else ``<exp_root or out>/feature_cache/<split name>``."""
    base = paths.exp_root if paths.exp_root is not None else out
    return FeatureCache(root or base / "feature_cache" / split.name, agent.feature_fingerprint(),
                        agent.feature_info())


def feature_entries(cache: FeatureCache, agent: Any, split: Any, paths: Any, max_scenes: Optional[int],
                    progress: Optional[bool], dist: DistInfo = DistInfo()) -> List[CacheEntry]:
    """The cached entries of ``split`` (at most its first ``max_scenes``), building the missing ones first.

    Collective under torchrun: every rank builds its share of the missing features, waits for the others, and
    returns the same list. Scenes whose features could not be built are left out and reported (rank 0).
    """
    cams, frames = agent.camera_request()
    progress = progress if dist.is_main else False
    if dist.world_size > 1:  # every rank builds its share of the missing features, then all list them
        build_feature_cache(cache, split, paths, agent.build_features, cams, frames, max_scenes=max_scenes,
                            progress=progress, shard=(dist.rank, dist.world_size))
        barrier(dist)
    entries, failures = build_feature_cache(cache, split, paths, agent.build_features, cams, frames,
                                            max_scenes=max_scenes, progress=progress)
    if failures and dist.is_main:
        print(f"feature cache: {len(failures)} scene(s) of {split.name} failed, e.g. {failures[0][0]}: "
              f"{failures[0][1]}")
    return entries


def scoring_scenes(entries: Sequence[CacheEntry], paths: Any, split: Any, cache_dir: Path, workers: int = 1,
                   progress: Optional[bool] = None, dist: DistInfo = DistInfo(), metric: str = "pdms") -> ScoringCache:
    """The scoring scenes of ``entries``, building their missing scoring caches in ``cache_dir`` first (the
    caches ``metric`` needs: v1.1 for "pdms", v2 for "epdms"; never into a NAVSIM metric-cache folder).

    Collective under torchrun: rank 0 builds the missing caches (with ``workers`` processes) while the others
    wait. Tokens whose cache could not be built (or that a NAVSIM folder lacks) are absent from
    ``ScoringCache.available``.
    """
    if dist.is_main:
        per_log = {log: [e.token for e in group] for log, group in entries_by_log(entries).items()}
        reader = ScoringCache(cache_dir)
        missing = [] if reader.is_navsim else reader.missing(per_log)
        if missing:
            build_caches(paths, split, cache_dir, missing, workers=workers, progress=progress,
                         config=CacheConfig(metric=metric))
    barrier(dist)
    return ScoringCache(cache_dir, {e.token: e.log_name for e in entries})  # token -> pdms.Scene, LRU over logs


def hold_out_logs(entries: Sequence[CacheEntry], fraction: float,
                  seed: int) -> Tuple[List[CacheEntry], List[CacheEntry]]:
    """Split entries by log (never a log on both sides): (train, val) with ~`fraction` of the logs in val."""
    logs = sorted({e.log_name for e in entries})
    if fraction <= 0 or len(logs) < 2:
        return list(entries), []
    rng = np.random.default_rng(seed)
    n_val = max(1, int(round(fraction * len(logs))))
    val_logs = set(rng.choice(logs, size=n_val, replace=False).tolist())
    return [e for e in entries if e.log_name not in val_logs], [e for e in entries if e.log_name in val_logs]
