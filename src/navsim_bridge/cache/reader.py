"""Reading a scoring-cache folder: :class:`ScoringCache`, the one reader that evaluation, training and RFT share.

A cache file holds a whole log (``store``), and consumers ask for tokens in any order (training shuffles), so
the reader keeps the decoded files of the most recently used logs (an LRU over logs); without it nearly every
token would re-read and decompress its log's file. ``missing`` finds the tokens that have no cache yet
(``runner.build_caches`` builds them); asking for such a token raises :class:`MissingCacheError`, one line
naming the token, its log and the folder.

The LRU does not notice files rewritten after it read them: make the reader after building missing caches.
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Mapping, Sequence

import shapely

from pdms import Scene, scene_from_dict

from . import store

MAP_REACH_M = 200.0  # [m] caches hold the drivable map within 100 m (a square) of the ego: farther = broken


class MissingCacheError(ValueError):
    """A token has no scoring cache (or its log is not known to the reader)."""


class ScoringSceneError(ValueError):
    """A scoring cache that would score every trajectory 0 for a reason unrelated to the trajectory."""


class ScoringCache:
    """token -> interchange dict (:meth:`scenario`) or ``pdms.Scene`` (:meth:`scene`) of a cache folder.

    ``log_of``: token -> log name, for the tokens asked for without their log. ``log_capacity``: logs kept
    decoded. ``strict``: a cache file that exists but cannot be read raises ``store.CacheStoreError`` naming it
    (and so does a folder that is not a directory); otherwise its tokens count as missing.
    """

    def __init__(self, cache_dir: str | Path, log_of: Mapping[str, str] | None = None, log_capacity: int = 64,
                 strict: bool = False) -> None:
        if log_capacity < 1:
            raise ValueError(f"log_capacity must be >= 1, got {log_capacity}")
        self.cache_dir = Path(cache_dir)
        self.log_of = dict(log_of or {})
        self.log_capacity = log_capacity
        self.strict = strict
        self._logs: OrderedDict[str, Mapping[str, dict]] = OrderedDict()  # log -> token -> interchange dict

    def log(self, log_name: str) -> Mapping[str, dict]:
        """token -> interchange dict of one log's cache file (empty when it has none)."""
        if log_name in self._logs:
            self._logs.move_to_end(log_name)
        else:
            self._logs[log_name] = store.cached_tokens(self.cache_dir, log_name, strict=self.strict)
            while len(self._logs) > self.log_capacity:
                self._logs.popitem(last=False)
        return self._logs[log_name]

    def scenario(self, token: str, log_name: str | None = None) -> dict:
        """The interchange dict of ``token`` (from ``log_name``'s file, default: its log in ``log_of``)."""
        log_name = log_name or self.log_of.get(token)
        if log_name is None:
            raise MissingCacheError(f"token {token}: its log is not known to the scoring-cache reader of "
                                    f"{self.cache_dir} (not a token of this split)")
        cached = self.log(log_name)
        if token not in cached:
            raise MissingCacheError(f"token {token} has no scoring cache in {self.cache_dir} (log {log_name})")
        return cached[token]

    def scene(self, token: str, log_name: str | None = None) -> Scene:
        """The ``pdms.Scene`` of ``token``."""
        return scene_from_dict(self.scenario(token, log_name))

    __call__ = scene  # a reader is a token -> Scene loader (e.g. for the RFT reward)

    def available(self) -> set[str]:
        """The tokens of ``log_of`` that have a scoring cache."""
        have: set[str] = set()
        for log_name in sorted(set(self.log_of.values())):
            have |= set(self.log(log_name))
        return have & set(self.log_of)

    def missing(self, per_log: Mapping[str, Sequence[str]]) -> list[str]:
        """Tokens of ``per_log`` (log -> tokens) without a scoring cache, in order. Does not fill the LRU."""
        missing = []
        for log_name, tokens in per_log.items():
            have = self._logs.get(log_name)
            if have is None:
                have = store.cached_tokens(self.cache_dir, log_name, strict=self.strict)
            missing.extend(t for t in tokens if t not in have)
        return missing


def check_scoring_scene(scene: Scene) -> Scene:
    """``scene``, unless its map cannot judge the ego: an empty map, or an ego far from every map object.

    Either would give DAC 0 (PDMS 0) for any trajectory, a silent zero; typical causes are a map file that
    does not cover the log and poses in other units or another frame than the map (e.g. km vs m, local vs UTM).
    """
    if not scene.map_objects:
        raise ScoringSceneError(f"scoring cache of {scene.token}: the map is empty (no drivable-area polygon); "
                                f"every trajectory would fail drivable-area compliance")
    x, y = (float(v) for v in scene.ego.rear_axle[:2])
    ego = shapely.Point(x, y)
    distance = min(float(shapely.distance(ego, obj.polygon)) for obj in scene.map_objects)
    if not distance <= MAP_REACH_M:
        far = f"{distance / 1000:.0f} km" if distance >= 10_000 else f"{distance:.0f} m"
        raise ScoringSceneError(f"scoring cache of {scene.token}: the ego at ({x:.1f}, {y:.1f}) is {far} from the "
                                f"nearest map polygon (a cache holds the map within 100 m); the poses and the map "
                                f"disagree on units or frame")
    return scene
