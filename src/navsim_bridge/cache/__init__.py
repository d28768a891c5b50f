"""Scoring caches: NAVSIM v1.1 and v2.2 metric caching without nuplan-devkit, written in the interchange form.

Modules, in the order a cache is built (see ``docs/bridge.md``):

* ``roadmap`` / ``mapview``: the road graph the builders use, converted from the GPKG reader;
* ``route``: route roadblock loading and correction, route lanes;
* ``drivable``: the drivable-area map within 100 m;
* ``centerline``: starting lane, Dijkstra, the centerline path;
* ``pdm_closed``: forecast, 15 IDM proposals, selection with ``pdms``, extension to 5 s;
* ``observation``: 2 Hz annotations -> 51 steps at 10 Hz (v2.2: 41);
* ``build``: one scene -> one interchange dict (``CacheConfig.metric``: ``"pdms"`` v1.1, format 1;
  ``"epdms"`` v2.2, format 2); ``store``: gzip JSONL per log, one kind of cache per folder; ``runner``: a whole
  split (``build_caches``: the missing tokens of a run).

``reader.ScoringCache`` reads a cache folder for evaluation, training and RFT (an LRU over logs, missing-cache
detection).
"""
from .build import CacheBuildError, CacheConfig, build_scene_cache
from .reader import MissingCacheError, ScoringCache, ScoringSceneError, check_scoring_scene
from .store import cache_files, iter_cache, read_log, read_token, write_log

__all__ = [
    "CacheBuildError", "CacheConfig", "build_scene_cache",
    "MissingCacheError", "ScoringCache", "ScoringSceneError", "check_scoring_scene",
    "cache_files", "iter_cache", "read_log", "read_token", "write_log",
]
