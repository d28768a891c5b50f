"""The feature cache: each scene's model inputs computed once, so training epochs never decode a JPEG again.

Layout (one safetensors file per token, written atomically through a temporary file and `os.replace`)::

    <root>/cache_info.json              {"format", "fingerprint", "builder": {...}}
    <root>/<log_name>/<token>.safetensors   the feature tensors + "target.trajectory" (8, 3)

The fingerprint identifies the feature builder (prompt template, image size bounds, tokenizer); a cache built
with other settings is refused with a message saying so, instead of silently training on stale inputs. A
missing token file is simply built; an unreadable one is rebuilt. This mirrors NAVSIM's per-token training cache
(`<cache>/<log>/<token>/<builder>.gz`) without pickles.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from pdms.atomic_files import atomic_path, atomic_write_text

from navsim_bridge.scenes import SceneLoader

CACHE_FORMAT = "diffadapter-feature-cache/v1"
INFO_FILE = "cache_info.json"
TARGET_KEY = "target.trajectory"  # (8, 3) float32 logged future poses, current rear-axle frame
INDEX_KEY = "dataset_index"  # () int64 position of the item in its FeatureDataset (ignored by the model)

FeatureFn = Callable[[Any], Dict[str, torch.Tensor]]  # agent input -> unbatched feature tensors


class FeatureCacheError(ValueError):
    """The feature cache belongs to other settings or cannot be written/read."""


@dataclass(frozen=True)
class CacheEntry:
    log_name: str
    token: str


class FeatureCache:
    """Per-token feature files below `root`, tied to one feature-builder `fingerprint`."""

    def __init__(self, root: str | os.PathLike, fingerprint: str, builder_info: Optional[Mapping[str, Any]] = None):
        self.root = Path(root)
        self.fingerprint = fingerprint
        info_path = self.root / INFO_FILE
        if info_path.exists():
            try:
                info = json.loads(info_path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise FeatureCacheError(f"{info_path} is corrupt; delete the feature cache {self.root}") from None
            if not isinstance(info, dict):
                raise FeatureCacheError(f"{info_path} must hold a JSON object; delete the feature cache {self.root}")
            if info.get("fingerprint") != fingerprint:
                raise FeatureCacheError(
                    f"feature cache {self.root} was built with other feature settings (fingerprint "
                    f"{info.get('fingerprint')!r}, now {fingerprint!r}); delete it or choose another --feature-cache")
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            atomic_write_text(info_path, json.dumps({"format": CACHE_FORMAT, "fingerprint": fingerprint,
                                                     "builder": dict(builder_info or {})}, indent=2) + "\n")

    def path(self, entry: CacheEntry) -> Path:
        return self.root / entry.log_name / f"{entry.token}.safetensors"

    def has(self, entry: CacheEntry) -> bool:
        return self.path(entry).is_file()

    def write(self, entry: CacheEntry, tensors: Mapping[str, torch.Tensor]) -> None:
        with atomic_path(self.path(entry)) as tmp:
            save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp))

    def read(self, entry: CacheEntry) -> Dict[str, torch.Tensor]:
        path = self.path(entry)
        try:
            return load_file(str(path))
        except FileNotFoundError:
            raise FeatureCacheError(f"token {entry.token}: no cached features at {path}") from None
        except (SafetensorError, OSError, ValueError) as err:
            raise FeatureCacheError(f"token {entry.token}: cached features {path} are unreadable ({err})") from None

    def readable(self, entry: CacheEntry) -> bool:
        try:
            self.read(entry)
            return True
        except FeatureCacheError:
            return False


def build_feature_cache(cache: FeatureCache, split: Any, paths: Any, feature_fn: FeatureFn,
                        camera_names: Sequence[str] = ("CAM_F0",), camera_frames: Sequence[int] = (3,),
                        max_scenes: Optional[int] = None, progress: Optional[bool] = None,
                        check_existing: bool = False, shard: Tuple[int, int] = (0, 1)
                        ) -> Tuple[List[CacheEntry], List[Tuple[str, str]]]:
    """Compute and store the features of every scene of `split` that is not cached yet.

    Returns (entries now cached, [(token, error)] of scenes that failed). `check_existing` re-reads existing
    files and rebuilds unreadable ones (slower; use after a crash). `shard=(rank, world)`: build only every
    world-th missing scene (distributed ranks share the work); the returned entries are then this shard's.
    """
    scene_filter = split.scene_filter if max_scenes is None else replace(split.scene_filter, max_scenes=max_scenes)
    loader = SceneLoader(paths.log_dir(split.data_split), scene_filter, paths.sensor_dir(split.data_split))
    entries, failures = [], []
    todo = []
    for log_name, tokens in loader.get_tokens_list_per_log().items():
        for token in tokens:
            entry = CacheEntry(log_name, token)
            done = cache.readable(entry) if check_existing else cache.has(entry)
            (entries if done else todo).append(entry)
    rank, world = shard
    todo = todo[rank::world]
    for entry in tqdm(todo, desc="feature cache", unit="scene", disable=None if progress is None else not progress,
                      dynamic_ncols=True):
        window = loader.get_scene(entry.token)
        try:
            agent_input = window.get_agent_input(loader.sensor_blobs_path, camera_names=tuple(camera_names),
                                                 camera_frames=tuple(camera_frames))
            tensors = dict(feature_fn(agent_input))
            if TARGET_KEY in tensors:
                raise FeatureCacheError(f"feature name {TARGET_KEY!r} is reserved for the target")
            tensors[TARGET_KEY] = torch.as_tensor(window.get_future_trajectory(8), dtype=torch.float32)
        except Exception as err:  # a broken scene is reported, not fatal
            failures.append((entry.token, f"{type(err).__name__}: {err}"))
            continue
        cache.write(entry, tensors)
        entries.append(entry)
    order = {(e.log_name, e.token): i for i, e in enumerate(
        CacheEntry(log, t) for log, ts in loader.get_tokens_list_per_log().items() for t in ts)}
    entries.sort(key=lambda e: order[(e.log_name, e.token)])
    return entries, failures


class FeatureDataset(torch.utils.data.Dataset):
    """Cached (features, target) pairs of the given entries; items are dicts of unbatched tensors."""

    def __init__(self, cache: FeatureCache, entries: Sequence[CacheEntry], in_memory: bool = False):
        self.cache = cache
        self.entries = list(entries)
        self._memory: Optional[List[Dict[str, torch.Tensor]]] = None
        if in_memory:
            self._memory = [cache.read(e) for e in self.entries]

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> Dict[str, torch.Tensor]:
        item = self._memory[index] if self._memory is not None else self.cache.read(self.entries[index])
        return {**item, INDEX_KEY: torch.tensor(index)}

    def tokens(self) -> List[str]:
        return [e.token for e in self.entries]


def split_features_targets(item: Mapping[str, torch.Tensor]) -> Tuple[Dict[str, torch.Tensor], torch.Tensor]:
    """(features, target (…, 8, 3)) from a cached item or a collated batch (the dataset index is dropped)."""
    features = {k: v for k, v in item.items() if k not in (TARGET_KEY, INDEX_KEY)}
    return features, item[TARGET_KEY]


def entries_by_log(entries: Iterable[CacheEntry]) -> Dict[str, List[CacheEntry]]:
    """Entries grouped by log name, in order (the unit of scoring caches and hold-outs)."""
    groups: Dict[str, List[CacheEntry]] = {}
    for e in entries:
        groups.setdefault(e.log_name, []).append(e)
    return groups
