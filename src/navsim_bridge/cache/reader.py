"""Reading a scoring-cache folder: :class:`ScoringCache`, the one reader that evaluation, training and RFT share.

A cache file holds a whole log (``store``), and consumers ask for tokens in any order (training shuffles), so
the reader keeps the decoded files of the most recently used logs (an LRU over logs); without it nearly every
token would re-read and decompress its log's file. ``missing`` finds the tokens that have no cache yet
(``runner.build_caches`` builds them); asking for such a token raises :class:`MissingCacheError`, one line
naming the token, its log and the folder.

The LRU does not notice files rewritten after it read them: make the reader after building missing caches.

The same reader opens a folder written by NAVSIM's own ``run_metric_caching.py`` (v1.1 or v2.2), told apart by
its layout (``metadata/*.csv`` + ``<log>/<scenario type>/<token>/metric_cache.pkl``, see ``pdms.navsim_cache``):
the metadata is listed once, and each token's pickle is read when the token is asked for (through
``pdms.navsim_cache.load_scene``, the restricted unpickler), the last ``log_capacity`` scenes kept. Such a
folder is read-only for the project (:attr:`ScoringCache.is_navsim`): nothing is ever built into it; its
tokens and their logs are the ones its metadata lists. :meth:`ScoringCache.scenario` of a NAVSIM cache is the
scene's interchange dict (``pdms.scene_to_dict``, for privileged agents and pictures).
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Mapping, Sequence

import shapely

from pdms import Scene, scene_from_dict, scene_to_dict
from pdms.navsim_cache import cache_files as navsim_cache_files
from pdms.navsim_cache import is_metric_cache_dir, load_scene as load_navsim_scene

from . import store

MAP_REACH_M = 200.0  # [m] caches hold the drivable map within 100 m (a square) of the ego: farther = broken


class MissingCacheError(ValueError):
    """A token has no scoring cache (or its log is not known to the reader)."""


class ScoringSceneError(ValueError):
    """A scoring cache that would score every trajectory 0 for a reason unrelated to the trajectory."""


class ScoringCache:
    """token -> interchange dict (:meth:`scenario`) or ``pdms.Scene`` (:meth:`scene`) of a cache folder.

    ``log_of``: token -> log name, for the tokens asked for without their log. ``log_capacity``: logs kept
    decoded (of a NAVSIM folder: scenes kept). ``strict``: a cache file that exists but cannot be read raises ``store.CacheStoreError`` naming it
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
        self.is_navsim = is_metric_cache_dir(self.cache_dir)  # NAVSIM's own folder: read-only, lazy per token
        self._navsim_files: dict[str, tuple[str, Path]] | None = None  # token -> (log, metric_cache.pkl)
        self._navsim_scenes: OrderedDict[str, Scene] = OrderedDict()  # token -> Scene, the last log_capacity

    # ------------------------------------------------------------------------------ NAVSIM metric-cache folders

    def navsim_files(self) -> dict[str, tuple[str, Path]]:
        """token -> (log, pickle) of a NAVSIM folder, as its metadata lists them (read once)."""
        if self._navsim_files is None:
            self._navsim_files = {t: (log, path) for t, log, path in navsim_cache_files(self.cache_dir)}
        return self._navsim_files

    def _navsim_scene(self, token: str, log_name: str | None) -> Scene:
        if token in self._navsim_scenes:
            self._navsim_scenes.move_to_end(token)
            return self._navsim_scenes[token]
        entry = self.navsim_files().get(token)
        if entry is None:
            where = f" (log {log_name})" if log_name else ""
            raise MissingCacheError(f"token {token} has no metric cache in the NAVSIM folder {self.cache_dir}"
                                    f"{where}")
        scene = load_navsim_scene(entry[1], token, entry[0])
        self._navsim_scenes[token] = scene
        while len(self._navsim_scenes) > self.log_capacity:
            self._navsim_scenes.popitem(last=False)
        return scene

    # ------------------------------------------------------------------------------------ either kind of folder

    def log(self, log_name: str) -> Mapping[str, dict]:
        """token -> interchange dict of one log's cache file (empty when it has none). Not for NAVSIM folders."""
        if self.is_navsim:
            raise TypeError(f"{self.cache_dir} is a NAVSIM metric-cache folder: ask for tokens with scene()")
        if log_name in self._logs:
            self._logs.move_to_end(log_name)
        else:
            self._logs[log_name] = store.cached_tokens(self.cache_dir, log_name, strict=self.strict)
            while len(self._logs) > self.log_capacity:
                self._logs.popitem(last=False)
        return self._logs[log_name]

    def scenario(self, token: str, log_name: str | None = None) -> dict:
        """The interchange dict of ``token`` (from ``log_name``'s file, default: its log in ``log_of``)."""
        if self.is_navsim:
            return scene_to_dict(self._navsim_scene(token, log_name or self.log_of.get(token)))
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
        if self.is_navsim:
            return self._navsim_scene(token, log_name or self.log_of.get(token))
        return scene_from_dict(self.scenario(token, log_name))

    __call__ = scene  # a reader is a token -> Scene loader (e.g. for the RFT reward)

    def available(self) -> set[str]:
        """The tokens of ``log_of`` that have a scoring cache. Does not fill the LRU."""
        if self.is_navsim:
            return set(self.navsim_files()) & set(self.log_of)
        have: set[str] = set()
        for log_name in sorted(set(self.log_of.values())):
            have |= self._tokens(log_name)
        return have & set(self.log_of)

    def missing(self, per_log: Mapping[str, Sequence[str]]) -> list[str]:
        """Tokens of ``per_log`` (log -> tokens) without a scoring cache, in order. Does not fill the LRU."""
        if self.is_navsim:
            files = self.navsim_files()
            return [t for tokens in per_log.values() for t in tokens if t not in files]
        missing = []
        for log_name, tokens in per_log.items():
            have = self._tokens(log_name)
            missing.extend(t for t in tokens if t not in have)
        return missing

    def _tokens(self, log_name: str) -> set[str] | frozenset[str]:
        """The tokens of one log's cache file, from the LRU or `store.log_tokens` (which does not fill it)."""
        decoded = self._logs.get(log_name)
        return set(decoded) if decoded is not None else store.log_tokens(self.cache_dir, log_name, strict=self.strict)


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


def check_serves_metric(cache: ScoringCache, token: str, metric: str, log_name: str | None = None) -> None:
    """ScoringSceneError unless the scoring cache of ``token`` can be scored with ``metric`` ("pdms" or
    "epdms"): EPDMS needs NAVSIM v2 scenes (a v2.2 metric-cache folder, or the bridge's v2 caches), PDMS the
    v1.1 ones (format 1, or a v1.1 metric-cache folder). One line
    naming the folder, where otherwise every scene would fail for the same reason."""
    v2 = cache.scene(token, log_name).v2
    if metric == "pdms" and v2 is not None:
        kind = "a NAVSIM v2.2 metric-cache folder" if cache.is_navsim else "a folder of v2 scoring caches"
        raise ScoringSceneError(f"PDMS (v1.1) needs NAVSIM v1.1 scenes, but {cache.cache_dir} is {kind} (token "
                                f"{token}); use --metric epdms, or a v1.1 metric cache")
    if metric == "epdms" and v2 is None:
        kind = "a NAVSIM v1.1 metric-cache folder" if cache.is_navsim else "a folder of v1.1 scoring caches"
        raise ScoringSceneError(f"EPDMS needs NAVSIM v2 scenes, but {cache.cache_dir} is {kind} (token {token}); "
                                f"use a NAVSIM v2.2 metric cache or a v2 scoring-cache folder")
