"""Where the data lives: NAVSIM's environment variables, overridable by flags.

NAVSIM reads three environment variables (``OPENSCENE_DATA_ROOT``, ``NUPLAN_MAPS_ROOT``, ``NAVSIM_EXP_ROOT``)
plus ``NAVSIM_DEVKIT_ROOT`` for its Hydra configs. The bridge resolves the same names, with explicit arguments
(command-line flags) taking precedence over the environment. The on-disk layout below a data root is the
OpenScene one::

    <data_root>/navsim_logs/<data_split>/<log_name>.pkl
    <data_root>/sensor_blobs/<data_split>/<log_name>/CAM_F0/<token>.jpg
    <data_root>/splits/<split_name>.yaml            (the project's own split files)
    <maps_root>/nuplan-maps-v1.0.json, <maps_root>/<city>/<version>/map.gpkg

When no maps root is given anywhere, ``<data_root>/maps`` is used if it exists (the synthetic world writes its
maps there); this fallback is a project choice, NAVSIM has none.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

ENV_DATA_ROOT = "OPENSCENE_DATA_ROOT"
ENV_MAPS_ROOT = "NUPLAN_MAPS_ROOT"
ENV_EXP_ROOT = "NAVSIM_EXP_ROOT"
ENV_DEVKIT_ROOT = "NAVSIM_DEVKIT_ROOT"

MAP_VERSION = "nuplan-maps-v1.0"  # hard-coded by NAVSIM as well


class PathsError(ValueError):
    """A required data location is not configured or does not exist."""


@dataclass(frozen=True)
class DataPaths:
    """Resolved data locations (any may be None when not configured)."""

    data_root: Path | None  # OPENSCENE_DATA_ROOT
    maps_root: Path | None  # NUPLAN_MAPS_ROOT
    exp_root: Path | None  # NAVSIM_EXP_ROOT
    devkit_root: Path | None  # NAVSIM_DEVKIT_ROOT (only for NAVSIM's scene-filter YAMLs)

    def require_data_root(self) -> Path:
        if self.data_root is None:
            raise PathsError(f"no data root: pass --data-root or set {ENV_DATA_ROOT}")
        if not self.data_root.is_dir():
            raise PathsError(f"data root {self.data_root} is not a directory")
        return self.data_root

    def require_maps_root(self) -> Path:
        if self.maps_root is None:
            raise PathsError(f"no maps root: pass --maps-root or set {ENV_MAPS_ROOT}")
        if not self.maps_root.is_dir():
            raise PathsError(f"maps root {self.maps_root} is not a directory")
        return self.maps_root

    def log_dir(self, data_split: str) -> Path:
        """``<data_root>/navsim_logs/<data_split>``; raises when it does not exist."""
        path = self.require_data_root() / "navsim_logs" / data_split
        if not path.is_dir():
            raise PathsError(f"log folder {path} does not exist (data split {data_split!r})")
        return path

    def sensor_dir(self, data_split: str) -> Path:
        """``<data_root>/sensor_blobs/<data_split>`` (may be absent for cache-only work)."""
        return self.require_data_root() / "sensor_blobs" / data_split

    def splits_dir(self) -> Path | None:
        return None if self.data_root is None else self.data_root / "splits"

    def default_cache_dir(self, split_name: str, metric: str = "pdms") -> Path:
        """``<exp_root>/metric_cache/<split_name>`` (v1.1 caches, ``metric="pdms"``) or
        ``<exp_root>/metric_cache_v2/<split_name>`` (v2 caches, ``metric="epdms"``); ``.`` without an exp root."""
        base = self.exp_root if self.exp_root is not None else Path.cwd()
        return base / CACHE_FOLDERS[metric] / split_name


CACHE_FOLDERS = {"pdms": "metric_cache", "epdms": "metric_cache_v2"}  # metric set -> default cache folder name


def _pick(explicit: str | os.PathLike | None, env_name: str) -> Path | None:
    if explicit is not None and str(explicit) != "":
        return Path(explicit).expanduser()
    value = os.environ.get(env_name)
    return Path(value).expanduser() if value else None


def resolve_paths(
    data_root: str | os.PathLike | None = None,
    maps_root: str | os.PathLike | None = None,
    exp_root: str | os.PathLike | None = None,
    devkit_root: str | os.PathLike | None = None,
) -> DataPaths:
    """Flags first, then NAVSIM's environment variables, then ``<data_root>/maps`` for the maps."""
    data = _pick(data_root, ENV_DATA_ROOT)
    maps = _pick(maps_root, ENV_MAPS_ROOT)
    if maps is None and data is not None and (data / "maps").is_dir():
        maps = data / "maps"
    return DataPaths(
        data_root=data,
        maps_root=maps,
        exp_root=_pick(exp_root, ENV_EXP_ROOT),
        devkit_root=_pick(devkit_root, ENV_DEVKIT_ROOT),
    )
