"""A binary cache of parsed interchange files: ``pdms-score --scene-cache DIR`` (opt-in).

Reading a scenario file is mostly JSON decoding (~66 kB per scene) and building the scene objects from
dicts. The cache keeps, per interchange file, the parsed and validated scenes as one ``.npz`` of plain
arrays (numbers and fixed-width strings, written and read with ``allow_pickle=False``: no code can come
out of it) in a folder of the user's choice, never next to the input files. The entry is named by the
SHA-256 of the file's bytes and this module's format version, so an edited file is parsed again and an
entry is only ever used for the exact bytes that were validated when it was written. Scenes read from the
cache equal the parsed ones exactly (arrays bit for bit, polygons' WKB, strings, ``meta``).

Only files whose every scene the format can hold are cached (v1 scenes; no v2 extension, no polygon with
Z coordinates or without area, no string ending in NUL); others are parsed each time. An entry that cannot
be read (damaged, another version) is ignored and rewritten. Writing is atomic (temporary file +
``os.replace``), so concurrent runs can share a folder.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Sequence

import numpy as np
import shapely

from .atomic_files import atomic_write_bytes
from .scenario import (EgoState, MapObject, Observation, Scenario, Scene, gc_paused, _scenario_files,
                       file_scenarios)

CACHE_FORMAT = 1  # bump when the layout or the parsed objects change
_EGO_FLOATS = ("tire_steering_angle", "tire_steering_rate", "angular_velocity", "angular_acceleration")


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def entry_path(cache_dir: Path, file: Path) -> Path:
    return Path(cache_dir) / f"{file_digest(file)}.v{CACHE_FORMAT}.npz"


def load_scenarios_cached(path: "os.PathLike | str", cache_dir: "os.PathLike | str",
                          require_candidate: bool = False) -> list[Scenario]:
    """:func:`pdms.load_scenarios` through the cache in ``cache_dir`` (same scenarios, same errors)."""
    from .navsim_cache import is_metric_cache_dir

    if is_metric_cache_dir(path):
        from .scenario import load_scenarios

        return load_scenarios(path, require_candidate)
    out: list[Scenario] = []
    for file in _scenario_files(path):
        entry = entry_path(Path(cache_dir), file)
        items = read_entry(entry)
        if items is None or (require_candidate and any(s.candidate is None for s in items)):
            items = list(file_scenarios(file, require_candidate))  # raises exactly as without the cache
            write_entry(entry, items)
        out.extend(items)
    return out


# ------------------------------------------------------------------------------------------- writing


def _cacheable(items: Sequence[Scenario]) -> bool:
    for item in items:
        scene = item.scene
        obs = scene.observation
        if scene.v2 is not None or obs.polygons is not None or obs.collided_track_ids:
            return False
        polygons = [m.polygon for m in scene.map_objects]
        if polygons and (shapely.has_z(polygons).any() or shapely.is_empty(polygons).any()
                         or not all(p.geom_type == "Polygon" for p in polygons)):
            return False
        strings = [scene.token, *scene.route_lane_ids, *obs.tokens, *obs.types,
                   *(m.token for m in scene.map_objects), *(m.type for m in scene.map_objects),
                   *(t for frame in scene.red_lights or () for t in frame)]
        if any(s.endswith("\0") for s in strings):  # numpy's fixed-width strings drop trailing NULs
            return False
    return True


def _strings(values: Sequence[str]) -> np.ndarray:
    return np.array(list(values), dtype=str) if len(values) else np.zeros(0, dtype="<U1")


def write_entry(entry: Path, items: Sequence[Scenario]) -> bool:
    """Write the cache entry of a parsed file; False (nothing written) if the format cannot hold it."""
    if not items or not _cacheable(items):
        return False
    scenes = [i.scene for i in items]
    obs = [s.observation for s in scenes]
    polygons = [m.polygon for s in scenes for m in s.map_objects]
    _, coords, (ring_offsets, polygon_offsets) = shapely.to_ragged_array(polygons) if polygons else (
        None, np.zeros((0, 2)), (np.zeros(1, np.int64), np.zeros(1, np.int64)))
    red = [s.red_lights for s in scenes]
    arrays = dict(
        token=_strings([s.token for s in scenes]),
        ego_time=np.array([s.ego.timestamp_us for s in scenes], dtype=np.int64),
        ego=np.array([[*s.ego.rear_axle, *s.ego.velocity, *s.ego.acceleration,
                       *(getattr(s.ego, n) for n in _EGO_FLOATS)] for s in scenes], dtype=np.float64),
        ref_interval=np.array([s.reference_interval_s for s in scenes], dtype=np.float64),
        ref_count=np.array([len(s.reference_poses) for s in scenes], dtype=np.int64),
        ref=np.concatenate([s.reference_poses for s in scenes]).reshape(-1, 3),
        line_count=np.array([len(s.centerline) for s in scenes], dtype=np.int64),
        line=np.concatenate([s.centerline for s in scenes]).reshape(-1, 3),
        route_count=np.array([len(s.route_lane_ids) for s in scenes], dtype=np.int64),
        route=_strings([r for s in scenes for r in s.route_lane_ids]),
        map_count=np.array([len(s.map_objects) for s in scenes], dtype=np.int64),
        map_token=_strings([m.token for s in scenes for m in s.map_objects]),
        map_type=_strings([m.type for s in scenes for m in s.map_objects]),
        map_coords=np.asarray(coords, dtype=np.float64), map_rings=np.asarray(ring_offsets, dtype=np.int64),
        map_polygons=np.asarray(polygon_offsets, dtype=np.int64),
        obs_frames=np.array([o.num_frames for o in obs], dtype=np.int64),
        obs_interval=np.array([o.interval_s for o in obs], dtype=np.float64),
        obs_count=np.array([len(o.tokens) for o in obs], dtype=np.int64),
        obs_frame=np.concatenate([o.frame for o in obs]).astype(np.int64),
        obs_token=_strings([t for o in obs for t in o.tokens]),
        obs_type=_strings([t for o in obs for t in o.types]),
        obs_pose=np.concatenate([o.poses for o in obs]).reshape(-1, 3),
        obs_size=np.concatenate([o.sizes for o in obs]).reshape(-1, 3),
        obs_velocity=np.concatenate([o.velocities for o in obs]).reshape(-1, 2),
        red_frames=np.array([-1 if r is None else len(r) for r in red], dtype=np.int64),
        red_count=np.array([len(f) for r in red if r is not None for f in r], dtype=np.int64),
        red=_strings([t for r in red if r is not None for f in r for t in f]),
        meta=_strings([json.dumps(s.meta) for s in scenes]),
        has_candidate=np.array([i.candidate is not None for i in items], dtype=bool),
        candidate=np.array([np.zeros((8, 3)) if i.candidate is None else i.candidate for i in items],
                           dtype=np.float64).reshape(-1, 8, 3),
    )
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(entry, buffer.getvalue())
    return True


# ------------------------------------------------------------------------------------------- reading


def _split(values: list | np.ndarray, counts: np.ndarray) -> list:
    ends = np.cumsum(counts).tolist()
    return [values[e - n: e] for n, e in zip(counts.tolist(), ends)]


def read_entry(entry: Path) -> list[Scenario] | None:
    """The scenarios of a cache entry, or None when there is none or it cannot be read."""
    if not entry.is_file():
        return None
    try:
        with np.load(entry, allow_pickle=False) as data:
            a = {name: data[name] for name in data.files}
        with gc_paused():  # tens of thousands of new objects, no cycles
            return _scenarios(a)
    except (OSError, ValueError, KeyError, IndexError, TypeError, zipfile.BadZipFile, EOFError):
        return None


def _scenarios(a: dict) -> list[Scenario]:
    num = len(a["token"])
    ring_count = np.diff(a["map_polygons"])
    polygons = np.zeros(0, dtype=object)
    if len(ring_count):
        rings = shapely.linearrings(a["map_coords"], indices=np.repeat(np.arange(len(a["map_rings"]) - 1),
                                                                       np.diff(a["map_rings"])))
        polygons = shapely.polygons(rings[a["map_polygons"][:-1]])
    holes = np.flatnonzero(ring_count > 1)
    for k in holes.tolist():  # polygons with interior rings (rare): built one by one
        first = a["map_polygons"][k]
        polygons[k] = shapely.Polygon(rings[first], rings[first + 1: a["map_polygons"][k + 1]])
    map_objects = [MapObject(t, k, p) for t, k, p in zip(a["map_token"].tolist(), a["map_type"].tolist(),
                                                          polygons.tolist())]
    red_counts = _split(a["red_count"], np.maximum(a["red_frames"], 0))
    red_strings = _split(a["red"].tolist(), np.array([c.sum() for c in red_counts], dtype=np.int64))
    ego = a["ego"]
    columns = [_split(a[name], a[count]) for name, count in (
        ("ref", "ref_count"), ("line", "line_count"), ("obs_frame", "obs_count"), ("obs_pose", "obs_count"),
        ("obs_size", "obs_count"), ("obs_velocity", "obs_count"))]
    routes = _split(a["route"].tolist(), a["route_count"])
    maps = _split(map_objects, a["map_count"])
    obs_tokens = _split(a["obs_token"].tolist(), a["obs_count"])
    obs_types = _split(a["obs_type"].tolist(), a["obs_count"])
    out = []
    for s in range(num):
        ref, line, frame, pose, size, velocity = (c[s] for c in columns)
        red = None
        if a["red_frames"][s] >= 0:
            red = tuple(tuple(f) for f in _split(red_strings[s], red_counts[s]))
        e = ego[s]
        scene = Scene(
            token=str(a["token"][s]),
            ego=EgoState(timestamp_us=int(a["ego_time"][s]), rear_axle=e[0:3].copy(), velocity=e[3:5].copy(),
                         acceleration=e[5:7].copy(), **dict(zip(_EGO_FLOATS, e[7:11].tolist()))),
            reference_poses=ref, centerline=line, route_lane_ids=tuple(routes[s]), map_objects=tuple(maps[s]),
            observation=Observation(num_frames=int(a["obs_frames"][s]), frame=frame, tokens=tuple(obs_tokens[s]),
                                    types=tuple(obs_types[s]), poses=pose, sizes=size, velocities=velocity,
                                    interval_s=float(a["obs_interval"][s])),
            reference_interval_s=float(a["ref_interval"][s]), red_lights=red,
            meta=json.loads(str(a["meta"][s])))
        out.append(Scenario(scene, a["candidate"][s].copy() if a["has_candidate"][s] else None))
    return out
