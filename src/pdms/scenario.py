"""Scenes and scenarios of the ``navsim-pdm-scenario`` v1 interchange format (see docs/pdms.md).

A :class:`Scene` is everything of one metric cache (ego state, PDM-Closed reference, centerline, route
lanes, drivable-area map, 10 Hz observation); a :class:`Scenario` pairs it with an optional candidate
trajectory. Scenes are immutable; what scoring needs repeatedly (polygons, map index, reference
interpolation) is computed on first use and cached on the scene, so any number of candidates can be
scored against one scene cheaply.

Input is validated: a missing field, a wrong length, or a NaN / Inf raises ``ValueError`` naming the
scenario token and the field, e.g. ``scenario pub_00012: candidate.poses[3][1] is NaN``.
"""

from __future__ import annotations

import contextlib
import gc
import gzip
import json
import math
import operator
import os
import zlib
from dataclasses import dataclass, replace
from functools import cached_property
from itertools import chain
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Sequence

import numpy as np
import shapely

try:  # optional: a faster JSON decoder (pdms.scenario.json_loads gives the same objects without it)
    import orjson
except ImportError:  # pragma: no cover - depends on the environment
    orjson = None

from .config import CANDIDATE_SAMPLING, OBJECT_TYPES
from .interpolation import reference_poses_to_steps

if TYPE_CHECKING:  # pragma: no cover
    from .geometry import MapIndex, ObjectTable
    from .scene_v2 import SceneV2

FORMAT = "navsim-pdm-scenario"
FORMAT_VERSION = 1
FORMAT_VERSION_V2 = 2  # version 1 plus the ``v2`` object (NAVSIM v2 / EPDMS inputs, docs/scenario-format.md)
NUM_FRAMES = 51  # observation frames at 0.1 s in the interchange format (version 1)
CANDIDATE_POSES = CANDIDATE_SAMPLING.num_poses  # 8
CANDIDATE_INTERVAL_S = CANDIDATE_SAMPLING.interval_s  # [s] 0.5


class ScenarioError(ValueError):
    """Invalid scenario content; the message names the token and the field."""


# --------------------------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class EgoState:
    """Initial ego state at t0 (rear axle, global frame; velocity / acceleration in the ego frame)."""

    timestamp_us: int
    rear_axle: np.ndarray  # (3,) x [m], y [m], heading [rad]
    velocity: np.ndarray  # (2,) vx, vy [m/s]
    acceleration: np.ndarray  # (2,) ax, ay [m/s^2]
    tire_steering_angle: float = 0.0  # [rad]
    tire_steering_rate: float = 0.0  # [rad/s]
    angular_velocity: float = 0.0  # [rad/s]
    angular_acceleration: float = 0.0  # [rad/s^2]

    def state_array(self) -> np.ndarray:
        """(11,) NAVSIM ``StateIndex`` layout."""
        return np.array(
            [
                *self.rear_axle,
                *self.velocity,
                *self.acceleration,
                self.tire_steering_angle,
                self.tire_steering_rate,
                self.angular_velocity,
                self.angular_acceleration,
            ],
            dtype=np.float64,
        )


@dataclass(frozen=True, eq=False)
class MapObject:
    """One drivable-area map polygon."""

    token: str
    type: str  # nuPlan SemanticMapLayer name, e.g. "ROADBLOCK", "LANE"
    polygon: shapely.Polygon


@dataclass(frozen=True, eq=False)
class Observation:
    """Tracked objects per 0.1 s frame, stored as one row per (frame, object).

    ``frame[k]`` is the frame of row k; rows may come in any order (within a frame their order is kept).
    ``poses`` are box centres, ``sizes`` length / width / height, ``velocities`` global (0 for static).
    ``collided_track_ids`` start every proposal's ignore lists (empty for metric caches; PDM-Closed fills
    it with objects overlapping the ego at t0).
    """

    num_frames: int
    frame: np.ndarray  # (K,) int frame index of each row
    tokens: tuple[str, ...]  # (K,) track token of each row
    types: tuple[str, ...]  # (K,) object type of each row
    poses: np.ndarray  # (K, 3) box centre x, y [m], heading [rad] (global)
    sizes: np.ndarray  # (K, 3) length, width, height [m]
    velocities: np.ndarray  # (K, 2) vx, vy [m/s] global (0 for static objects)
    interval_s: float = 0.1
    collided_track_ids: tuple[str, ...] = ()
    polygons: np.ndarray | None = None  # (K,) exact footprints (NAVSIM caches); None: boxes from poses / sizes

    def __post_init__(self) -> None:
        num = len(self.tokens)
        shapes = {"frame": (self.frame.shape, (num,)), "poses": (self.poses.shape, (num, 3)),
                  "sizes": (self.sizes.shape, (num, 3)), "velocities": (self.velocities.shape, (num, 2))}
        if self.polygons is not None:
            shapes["polygons"] = (self.polygons.shape, (num,))
        for name, (got, want) in shapes.items():
            if got != want:
                raise ScenarioError(f"Observation: {name} has shape {got}, expected {want}")
        if len(self.types) != num:
            raise ScenarioError(f"Observation: {len(self.types)} types for {num} rows")
        if num and (self.frame.min() < 0 or self.frame.max() >= self.num_frames):
            raise ScenarioError(f"Observation: frame indices must lie in [0, {self.num_frames})")

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "table"}  # caches are rebuilt on demand

    @cached_property
    def table(self) -> "ObjectTable":
        """Polygons, unique-object properties and per-frame layout (computed once)."""
        from .geometry import ObjectTable

        return ObjectTable.build(self)

    @classmethod
    def from_frames(cls, frames: Sequence[Sequence[dict]], where: str = "observation", token: str = "?",
                    interval_s: float = 0.1, collided_track_ids: Iterable[str] = ()) -> "Observation":
        """Build from per-frame lists of ``{token, type, pose, size, velocity?}`` dicts (interchange form)."""
        fast = _observation_columns(frames)
        if fast is not None:  # well-formed input: checked in bulk; otherwise the loop below finds the problem
            frame_idx, tokens, types, poses, sizes, velocities = fast
            return cls(num_frames=len(frames), frame=frame_idx, tokens=tokens, types=types, poses=poses,
                       sizes=sizes, velocities=velocities, interval_s=interval_s,
                       collided_track_ids=tuple(collided_track_ids))
        frame_idx, tokens, types, poses, sizes, velocities = [], [], [], [], [], []
        for f, objects in enumerate(frames):
            if not isinstance(objects, (list, tuple)):
                raise ScenarioError(f"scenario {token}: {where}.frames[{f}] must be a list")
            seen: set[str] = set()
            for i, obj in enumerate(objects):
                path = f"{where}.frames[{f}][{i}]"
                tok, typ = _token_and_type(obj, path, token, seen, f"appears twice in frame {f}")
                if typ not in OBJECT_TYPES:
                    raise ScenarioError(
                        f"scenario {token}: {path}.type {typ!r} is not one of {sorted(OBJECT_TYPES)}"
                    )
                frame_idx.append(f)
                tokens.append(tok)
                types.append(typ)
                poses.append(_vector(_field(obj, "pose", path, token), 3, f"{path}.pose", token))
                size = _field(obj, "size", path, token)
                if isinstance(size, (list, tuple)) and len(size) == 2:
                    size = [*size, 0.0]
                sizes.append(_vector(size, 3, f"{path}.size", token))
                vel = obj.get("velocity") if isinstance(obj, dict) else None
                velocities.append([0.0, 0.0] if vel is None else _vector(vel, 2, f"{path}.velocity", token))
        return cls(
            num_frames=len(frames),
            frame=np.asarray(frame_idx, dtype=np.int64),
            tokens=tuple(tokens),
            types=tuple(types),
            poses=np.asarray(poses, dtype=np.float64).reshape(-1, 3),
            sizes=np.asarray(sizes, dtype=np.float64).reshape(-1, 3),
            velocities=np.asarray(velocities, dtype=np.float64).reshape(-1, 2),
            interval_s=interval_s,
            collided_track_ids=tuple(collided_track_ids),
        )

    def to_frames(self) -> list[list[dict]]:
        """Per-frame lists of object dicts (interchange form)."""
        frames: list[list[dict]] = [[] for _ in range(self.num_frames)]
        for k in range(len(self.tokens)):
            obj = {
                "token": self.tokens[k],
                "type": self.types[k],
                "pose": [float(v) for v in self.poses[k]],
                "size": [float(v) for v in self.sizes[k]],
            }
            if self.types[k] in ("vehicle", "pedestrian", "bicycle"):
                obj["velocity"] = [float(v) for v in self.velocities[k]]
            frames[int(self.frame[k])].append(obj)
        return frames


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything of one scenario except the candidate trajectory."""

    token: str
    ego: EgoState
    reference_poses: np.ndarray  # (N, 3) global PDM-Closed rear-axle poses, pose k at t0 + k * interval
    centerline: np.ndarray  # (C, 3) global route centerline x, y, heading
    route_lane_ids: tuple[str, ...]
    map_objects: tuple[MapObject, ...]
    observation: Observation
    reference_interval_s: float = 0.1
    red_lights: tuple[tuple[str, ...], ...] | None = None  # informational, unused by v1.1 scoring
    meta: dict | None = None  # provenance, never read by the scorer
    v2: "SceneV2 | None" = None  # NAVSIM v2 (EPDMS) inputs; None for a v1.1 scene (see pdms.scene_v2)

    def __getstate__(self) -> dict:
        cached = {"map_index", "centerline_string", "initial_state", "reference_steps"}
        return {k: v for k, v in self.__dict__.items() if k not in cached}  # caches are rebuilt on demand

    @cached_property
    def map_index(self) -> "MapIndex":
        """Map polygons by role with bounding boxes (computed once)."""
        from .geometry import MapIndex

        return MapIndex.build(self.map_objects, self.route_lane_ids)

    @cached_property
    def centerline_string(self) -> shapely.LineString:
        return shapely.linestrings(self.centerline[:, :2])

    @cached_property
    def initial_state(self) -> np.ndarray:
        """(11,) simulation state at step 0."""
        return self.ego.state_array()

    @cached_property
    def reference_steps(self) -> np.ndarray:
        """(41, 3) reference poses at the scoring times (t = 0 ... 4 s)."""
        return reference_poses_to_steps(self.ego.timestamp_us, self.reference_poses, self.reference_interval_s)

    def with_observation(self, observation: Observation) -> "Scene":
        """The same scene with another observation (e.g. a PDM-Closed forecast)."""
        return replace(self, observation=observation)


def build_lookups(scenes: Sequence[Scene]) -> None:
    """Compute the cached map indices and object tables of many scenes together (bulk numpy / shapely calls
    instead of a few dozen small ones per scene); what a scene has already is kept. The values equal those
    built one scene at a time, on first use."""
    from .geometry import MapIndex, ObjectTable

    todo = [s for s in scenes if "map_index" not in s.__dict__]
    for scene, index in zip(todo, MapIndex.build_many([(s.map_objects, s.route_lane_ids) for s in todo])):
        scene.__dict__["map_index"] = index  # what functools.cached_property stores
    observations = list({id(s.observation): s.observation for s in scenes
                         if "table" not in s.observation.__dict__}.values())
    for obs, table in zip(observations, ObjectTable.build_many(observations)):
        obs.__dict__["table"] = table


@dataclass(frozen=True, eq=False)
class Scenario:
    """A scene and, optionally, the candidate trajectory (8, 3) to score, ego frame, 0.5 s apart."""

    scene: Scene
    candidate: np.ndarray | None = None

    @property
    def token(self) -> str:
        return self.scene.token


# ---------------------------------------------------------------------------------------- validation


def _field(obj: Any, name: str, where: str, token: str) -> Any:
    if not isinstance(obj, dict):
        raise ScenarioError(f"scenario {token}: {where} must be an object")
    if name not in obj:
        raise ScenarioError(f"scenario {token}: missing field {_join(where, name)}")
    return obj[name]


def _token_and_type(obj: Any, where: str, token: str, seen: set, duplicate: str) -> tuple[str, str]:
    """An object's token, unique among ``seen`` (else ScenarioError: "<where>.token <tok> <duplicate>"), and type."""
    tok = _string(_field(obj, "token", where, token), f"{where}.token", token)
    if tok in seen:
        raise ScenarioError(f"scenario {token}: {where}.token {tok!r} {duplicate}")
    seen.add(tok)
    return tok, _string(_field(obj, "type", where, token), f"{where}.type", token)


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _string(value: Any, where: str, token: str) -> str:
    if not isinstance(value, str):
        raise ScenarioError(f"scenario {token}: {where} must be a string, got {type(value).__name__}")
    return value


def _number(value: Any, where: str, token: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"scenario {token}: {where} must be a number, got {_short(value)}")
    try:
        value = float(value)
    except OverflowError:  # an integer literal beyond the float range
        raise ScenarioError(f"scenario {token}: {where} is too large for a float64") from None
    if math.isnan(value):
        raise ScenarioError(f"scenario {token}: {where} is NaN")
    if math.isinf(value):
        raise ScenarioError(f"scenario {token}: {where} is Inf")
    return value


def _short(value: Any, limit: int = 60) -> str:
    """repr of a value for an error message, cut to ``limit`` characters."""
    try:
        text = repr(value)
    except RecursionError:  # nested too deeply to print
        return f"a deeply nested {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


# Element types the bulk checks accept without looking further: exactly what _number accepts (bool is not).
_NUMBER_TYPES = frozenset({float, int, np.float64})


def _finite_rows(rows: Any, width: int) -> np.ndarray | None:
    """(n, width) float64 array of a list of ``width``-number rows, or None unless every element is a finite
    int / float (the callers then walk the rows one by one to name the offending element)."""
    if isinstance(rows, np.ndarray):
        ok = rows.dtype == np.float64 and rows.ndim == 2 and rows.shape[1] == width
        return rows.astype(np.float64) if ok and np.isfinite(rows).all() else None
    try:
        if not ({list, tuple}.issuperset(map(type, rows)) and {width}.issuperset(map(len, rows))):
            return None
    except TypeError:
        return None
    flat = list(chain.from_iterable(rows))
    if not _NUMBER_TYPES.issuperset(map(type, flat)):
        return None  # e.g. strings, which numpy would convert, or booleans
    try:
        arr = np.array(flat, dtype=np.float64).reshape(-1, width)
    except OverflowError:  # an integer beyond the float range
        return None
    return arr if np.isfinite(arr).all() else None


_OBJECT_FIELDS = operator.itemgetter("token", "type", "pose", "size")
_VELOCITY = operator.methodcaller("get", "velocity", (0.0, 0.0))  # static objects may omit it


def _observation_columns(frames: Any) -> tuple | None:
    """Observation rows of well-formed interchange frames, checked in bulk (about 10x faster than one object
    at a time); None if anything is unusual, so that the caller's per-object loop reports it."""
    if not isinstance(frames, (list, tuple)) or not {list, tuple}.issuperset(map(type, frames)):
        return None
    counts = [len(objects) for objects in frames]
    objects = list(chain.from_iterable(frames))
    if not {dict}.issuperset(map(type, objects)):
        return None
    zero = [0.0, 0.0]
    try:
        columns = zip(*map(_OBJECT_FIELDS, objects)) if objects else iter([(), (), (), ()])
        tokens, types, poses, sizes = columns
        velocities = list(map(_VELOCITY, objects))
        if not ({str}.issuperset(map(type, tokens)) and OBJECT_TYPES.issuperset(types)):
            return None
        if not {3}.issuperset(map(len, sizes)):  # 2 entries: height omitted
            sizes = [[*size, 0.0] if type(size) in (list, tuple) and len(size) == 2 else size for size in sizes]
        if None in velocities:  # an explicit null
            velocities = [zero if v is None else v for v in velocities]
    except (KeyError, TypeError):
        return None
    start = 0
    for count in counts:  # a token twice in one frame
        if len(set(tokens[start : start + count])) != count:
            return None
        start += count
    arrays = (_finite_rows(poses, 3), _finite_rows(sizes, 3), _finite_rows(velocities, 2))
    if any(a is None for a in arrays):
        return None
    frame = np.repeat(np.arange(len(frames), dtype=np.int64), counts)
    return (frame, tuple(tokens), tuple(types), *arrays)


def _vector(value: Any, length: int, where: str, token: str) -> list[float]:
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != length:
        got = len(value) if isinstance(value, (list, tuple, np.ndarray)) else type(value).__name__
        raise ScenarioError(f"scenario {token}: {where} must have length {length}, got {got}")
    return [_number(v, f"{where}[{i}]", token) for i, v in enumerate(value)]


def _matrix(value: Any, width: int, where: str, token: str, length: int | None = None,
            min_length: int = 0) -> np.ndarray:
    """A (n, width) float array from nested lists, with per-element error messages."""
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise ScenarioError(f"scenario {token}: {where} must be a list")
    if length is not None and len(value) != length:
        raise ScenarioError(f"scenario {token}: {where} must have {length} entries, got {len(value)}")
    if len(value) < min_length:
        raise ScenarioError(f"scenario {token}: {where} must have at least {min_length} entries, got {len(value)}")
    arr = _finite_rows(value, width)
    if arr is None:  # slow path: find the offending element for the message
        rows = [_vector(row, width, f"{where}[{i}]", token) for i, row in enumerate(value)]
        arr = np.asarray(rows, dtype=np.float64).reshape(-1, width)
    return arr


def _as_candidate(value: Any, token: str) -> np.ndarray:
    return _matrix(value, 3, "candidate.poses", token, length=CANDIDATE_POSES)


def _polygon(obj: dict, where: str, token: str) -> shapely.Polygon:
    if "wkt" in obj and "polygon" not in obj:
        try:
            geom = shapely.from_wkt(_string(obj["wkt"], f"{where}.wkt", token))
        except shapely.errors.GEOSException as exc:
            raise ScenarioError(f"scenario {token}: {where}.wkt is not valid WKT ({exc})") from None
        if not isinstance(geom, shapely.Polygon):
            raise ScenarioError(f"scenario {token}: {where}.wkt must be a POLYGON, got {geom.geom_type}")
        if not np.isfinite(shapely.get_coordinates(geom)).all():
            raise ScenarioError(f"scenario {token}: {where}.wkt has a NaN or Inf coordinate")
        return geom
    shell = _matrix(_field(obj, "polygon", where, token), 2, f"{where}.polygon", token, min_length=3)
    holes = [
        _matrix(h, 2, f"{where}.holes[{i}]", token, min_length=3) for i, h in enumerate(obj.get("holes") or [])
    ]
    return shapely.Polygon(shell, holes)


# ------------------------------------------------------------------------------------------ dict I/O


def _ego_from_dict(e: Any, token: str) -> EgoState:
    if not isinstance(e, dict):
        raise ScenarioError(f"scenario {token}: ego must be an object")
    ts = _field(e, "timestamp_us", "ego", token)
    if isinstance(ts, bool) or not isinstance(ts, int) or ts < 0:
        raise ScenarioError(f"scenario {token}: ego.timestamp_us must be an integer >= 0, got {ts!r}")
    optional = {
        name: _number(e.get(name, 0.0), f"ego.{name}", token)
        for name in ("tire_steering_angle", "tire_steering_rate", "angular_velocity", "angular_acceleration")
    }
    vectors = {name: np.array(_vector(_field(e, name, "ego", token), n, f"ego.{name}", token))
               for name, n in (("rear_axle", 3), ("velocity", 2), ("acceleration", 2))}
    return EgoState(timestamp_us=ts, **vectors, **optional)


def _map_fast(raw_map: list) -> tuple[MapObject, ...] | None:
    """Map objects of a well-formed map (plain ``polygon`` shells) built with one bulk shapely call; None if
    anything is unusual, so that the caller's per-object loop reports it."""
    if not {dict}.issuperset(map(type, raw_map)):
        return None
    try:
        if any("holes" in m or "wkt" in m for m in raw_map):
            return None
        tokens = [m["token"] for m in raw_map]
        types = [m["type"] for m in raw_map]
        shells = [m["polygon"] for m in raw_map]
        if not ({str}.issuperset(map(type, tokens)) and {str}.issuperset(map(type, types))
                and {list}.issuperset(map(type, shells))):
            return None
    except KeyError:
        return None
    counts = [len(shell) for shell in shells]
    if len(set(tokens)) != len(tokens) or (counts and min(counts) < 3):
        return None
    coords = _finite_rows(list(chain.from_iterable(shells)), 2)
    if coords is None:
        return None
    try:  # the same construction as shapely.Polygon(shell): a linear ring (closed if open), then the polygon
        rings = shapely.linearrings(coords, indices=np.repeat(np.arange(len(shells)), counts))
        polygons = shapely.polygons(rings)
    except (ValueError, shapely.errors.GEOSException):
        return None
    return tuple(MapObject(t, k, p) for t, k, p in zip(tokens, types, polygons.tolist()))


def _map_from_list(raw_map: Any, token: str) -> tuple[MapObject, ...]:
    if not isinstance(raw_map, list):
        raise ScenarioError(f"scenario {token}: map must be a list")
    fast = _map_fast(raw_map)
    if fast is not None:
        return fast
    objects, seen = [], set()
    for i, m in enumerate(raw_map):
        where = f"map[{i}]"
        mtok, mtype = _token_and_type(m, where, token, seen, "is not unique")
        objects.append(MapObject(mtok, mtype, _polygon(m, where, token)))
    return tuple(objects)


def _observation_from_dict(obs: Any, token: str, num_frames: int = NUM_FRAMES) -> Observation:
    interval = _number(_field(obs, "interval_s", "observation", token), "observation.interval_s", token)
    if abs(interval - 0.1) > 1e-9:
        raise ScenarioError(f"scenario {token}: observation.interval_s must be 0.1, got {interval}")
    frames = _field(obs, "frames", "observation", token)
    if not isinstance(frames, list) or len(frames) != num_frames:
        got = len(frames) if isinstance(frames, list) else type(frames).__name__
        raise ScenarioError(f"scenario {token}: observation.frames must have {num_frames} entries, got {got}")
    return Observation.from_frames(frames, "observation", token, interval_s=0.1)


def scene_from_dict(d: dict) -> Scene:
    """Parse and validate one interchange object (the ``candidate`` field is ignored here)."""
    if not isinstance(d, dict):
        raise ScenarioError(f"scenario ?: expected a JSON object, got {type(d).__name__}")
    token = d.get("token")
    if not isinstance(token, str) or not token:
        raise ScenarioError("scenario ?: missing field token (a non-empty string)")
    fmt = d.get("format", FORMAT)
    if fmt != FORMAT:
        raise ScenarioError(f"scenario {token}: format is {_short(fmt)}, expected {FORMAT!r}")
    version = d.get("format_version", FORMAT_VERSION)
    if version not in (FORMAT_VERSION, FORMAT_VERSION_V2) or isinstance(version, bool):
        raise ScenarioError(f"scenario {token}: format_version {_short(d.get('format_version'))} is not supported")
    v2 = None
    if version == FORMAT_VERSION_V2:
        from .scene_v2 import V2_NUM_FRAMES, scene_v2_from_dict

        v2 = scene_v2_from_dict(_field(d, "v2", "", token), token)

    ref = _field(d, "pdm_reference", "", token)
    ref_interval = _number(_field(ref, "interval_s", "pdm_reference", token), "pdm_reference.interval_s", token)
    if ref_interval <= 0:
        raise ScenarioError(f"scenario {token}: pdm_reference.interval_s must be positive, got {ref_interval}")
    route = _field(d, "route_lane_ids", "", token)
    if not isinstance(route, list) or not all(isinstance(r, str) for r in route):
        raise ScenarioError(f"scenario {token}: route_lane_ids must be a list of strings")
    red = d.get("red_lights")
    if red is not None and (not isinstance(red, list) or not all(isinstance(f, list) for f in red)):
        raise ScenarioError(f"scenario {token}: red_lights must be a list of lists of strings")

    return Scene(
        token=token,
        ego=_ego_from_dict(_field(d, "ego", "", token), token),
        reference_poses=_matrix(_field(ref, "poses", "pdm_reference", token), 3, "pdm_reference.poses", token,
                                min_length=2),
        centerline=_matrix(_field(d, "centerline", "", token), 3, "centerline", token, min_length=2),
        route_lane_ids=tuple(route),
        map_objects=_map_from_list(_field(d, "map", "", token), token),
        observation=_observation_from_dict(_field(d, "observation", "", token), token,
                                           NUM_FRAMES if v2 is None else V2_NUM_FRAMES),
        reference_interval_s=ref_interval,
        red_lights=None if red is None else tuple(tuple(map(str, f)) for f in red),
        meta=d.get("meta") if isinstance(d.get("meta"), dict) else None,
        v2=v2,
    )


def scenario_from_dict(d: dict, require_candidate: bool = False) -> Scenario:
    """Parse a scene plus its ``candidate`` (optional unless ``require_candidate``)."""
    scene = scene_from_dict(d)
    cand = d.get("candidate")
    if cand is None:
        if require_candidate:
            raise ScenarioError(f"scenario {scene.token}: missing field candidate")
        return Scenario(scene, None)
    interval = _number(_field(cand, "interval_s", "candidate", scene.token), "candidate.interval_s", scene.token)
    if abs(interval - CANDIDATE_INTERVAL_S) > 1e-9:
        raise ScenarioError(f"scenario {scene.token}: candidate.interval_s must be 0.5, got {interval}")
    poses = _as_candidate(_field(cand, "poses", "candidate", scene.token), scene.token)
    return Scenario(scene, poses)


def _polygon_dict(m: MapObject) -> dict:
    out = {"token": m.token, "type": m.type,
           "polygon": [[float(x), float(y)] for x, y in np.asarray(m.polygon.exterior.coords)[:-1]]}
    if len(m.polygon.interiors):
        out["holes"] = [[[float(x), float(y)] for x, y in np.asarray(r.coords)[:-1]] for r in m.polygon.interiors]
    return out


def scene_to_dict(scene: Scene, candidate: np.ndarray | None = None) -> dict:
    """Interchange object of a scene (plus ``candidate`` when given)."""
    e = scene.ego
    version = FORMAT_VERSION if scene.v2 is None else FORMAT_VERSION_V2
    d: dict[str, Any] = {"format": FORMAT, "format_version": version, "token": scene.token}
    if scene.meta is not None:
        d["meta"] = scene.meta
    d["ego"] = {
        "timestamp_us": int(e.timestamp_us),
        "rear_axle": [float(v) for v in e.rear_axle],
        "velocity": [float(v) for v in e.velocity],
        "acceleration": [float(v) for v in e.acceleration],
        "tire_steering_angle": float(e.tire_steering_angle),
        "tire_steering_rate": float(e.tire_steering_rate),
        "angular_velocity": float(e.angular_velocity),
        "angular_acceleration": float(e.angular_acceleration),
    }
    d["pdm_reference"] = {"interval_s": float(scene.reference_interval_s),
                          "poses": np.asarray(scene.reference_poses, dtype=float).tolist()}
    d["centerline"] = np.asarray(scene.centerline, dtype=float).tolist()
    d["route_lane_ids"] = list(scene.route_lane_ids)
    d["map"] = [_polygon_dict(m) for m in scene.map_objects]
    d["observation"] = {"interval_s": float(scene.observation.interval_s), "frames": scene.observation.to_frames()}
    if scene.red_lights is not None:
        d["red_lights"] = [list(f) for f in scene.red_lights]
    if scene.v2 is not None:
        from .scene_v2 import scene_v2_to_dict

        d["v2"] = scene_v2_to_dict(scene.v2)
    if candidate is not None:
        poses = _as_candidate(np.asarray(candidate, dtype=float).tolist(), scene.token)
        d["candidate"] = {"interval_s": CANDIDATE_INTERVAL_S, "poses": poses.tolist()}
    return d


# ------------------------------------------------------------------------------------------ file I/O

_SUFFIXES = (".jsonl.gz", ".json.gz", ".jsonl", ".json")


def _scenario_files(path: "os.PathLike | str") -> list[Path]:
    root = Path(path)
    if root.is_dir():
        files = sorted(p for p in root.rglob("*") if p.is_file() and p.name.endswith(_SUFFIXES))
        if not files:
            raise ScenarioError(f"{root}: no .json / .jsonl / .jsonl.gz scenario files in this directory")
        return files
    if not root.exists():
        raise ScenarioError(f"{root}: no such file or directory")
    if not root.name.endswith(_SUFFIXES):
        raise ScenarioError(f"{root}: expected a .json, .jsonl or .jsonl.gz file (or a directory)")
    return [root]


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while one scenario is parsed and built.

    Parsing allocates tens of thousands of lists and dicts that only reference counting frees (JSON has no
    cycles); the collector would otherwise traverse them, and all the scenes loaded so far, many times
    (about 15 % of the loading time)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


# bytes.translate: digit -> "0", "." kept, any other byte -> "x"; then a run of 19 digits that does not follow a
# "." is the start of a 19-digit integer (or of a float's integer part or exponent): what orjson may return other
# than Python's json does. Digits after a "." are a float's fraction, which orjson rounds as Python does
_NUMBER_CLASSES = bytes(48 if 48 <= b <= 57 else 46 if b == 46 else 120 for b in range(256))
_DIGIT_RUN = b"0" * 19
_INTEGER_RUN = b"x" + _DIGIT_RUN


def json_loads(text: str) -> Any:
    """``json.loads(text)``, exactly: the same objects or the same exception.

    With the optional ``orjson`` installed (``pip install orjson``; about 4x faster on scoring-cache lines, the
    collector paused) it decodes the text when its result is known to equal the standard library's: orjson
    rounds floats correctly, as Python does, but returns integers beyond 64 bits as floats (rounded
    differently), so a text with 19 digits in a row outside a float's fraction goes to ``json.loads``
    (fractions of 19 digits and more are common: ``repr`` of 0.0028450643497557582), and so does everything
    orjson refuses (``NaN``, ``Infinity``, numbers beyond the float range, lone surrogates, deep nesting),
    which then parses or raises exactly as without orjson."""
    if orjson is not None:
        classes = text.encode("utf-8", "surrogatepass").translate(_NUMBER_CLASSES)
        if _INTEGER_RUN not in classes and not classes.startswith(_DIGIT_RUN):
            try:
                return orjson.loads(text)
            except orjson.JSONDecodeError:
                pass
    return json.loads(text)


def _decode_line(line: str, where: str) -> Any:
    try:
        return json_loads(line)
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{where}: invalid JSON ({exc.msg})") from None
    except RecursionError:
        raise ScenarioError(f"{where}: JSON nested too deeply to be a scenario") from None


def _iter_dicts(file: Path) -> Iterator[tuple[str, Any, bool]]:
    """(location, item, encoded) of one file; location is 'file:line' for JSON Lines, where the item is the
    line's text (``encoded``, decoded by the caller with :func:`_decode_line`, so that decoding and building
    share one pause of the garbage collector), else a decoded object."""
    opener = gzip.open if file.name.endswith(".gz") else open
    try:
        with opener(file, "rt", encoding="utf-8") as fh:
            if file.name.endswith((".jsonl", ".jsonl.gz")):
                for lineno, line in enumerate(fh, 1):
                    if line.strip():
                        yield f"{file}:{lineno}", line, True
            else:
                try:
                    with gc_paused():
                        data = json_loads(fh.read())
                except json.JSONDecodeError as exc:
                    raise ScenarioError(f"{file}: invalid JSON ({exc.msg} at line {exc.lineno})") from None
                except RecursionError:
                    raise ScenarioError(f"{file}: JSON nested too deeply to be a scenario file") from None
                for i, item in enumerate(data if isinstance(data, list) else [data]):
                    yield f"{file}[{i}]", item, False
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{file}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except (OSError, EOFError, zlib.error) as exc:  # gzip.BadGzipFile is an OSError; zlib.error: corrupt data
        raise ScenarioError(f"{file}: cannot read ({_gzip_reason(exc)})") from None


def _gzip_reason(exc: BaseException) -> str:
    """A short reason for a read failure of a plain or gzip file."""
    if isinstance(exc, zlib.error):
        return f"corrupt gzip data: {exc}"
    if isinstance(exc, EOFError):
        return "the gzip stream ends early (truncated file)"
    return exc.strerror or str(exc) if isinstance(exc, OSError) else str(exc)


def iter_scenarios(path: "os.PathLike | str", require_candidate: bool = False) -> Iterator[Scenario]:
    """Scenarios of a .json (object or list) / .jsonl / .jsonl.gz file or a directory of them, in order.

    A folder written by NAVSIM's ``run_metric_caching.py`` (``metadata/*.csv``) is read by
    :mod:`pdms.navsim_cache` instead (its scenes have no stored candidate).
    """
    from .navsim_cache import is_metric_cache_dir, iter_metric_cache

    if is_metric_cache_dir(path):
        if require_candidate:
            raise ScenarioError(f"{path}: a NAVSIM metric-cache folder stores no candidates (give trajectories)")
        yield from iter_metric_cache(path)
        return
    for file in _scenario_files(path):
        yield from file_scenarios(file, require_candidate)


def file_scenarios(file: Path, require_candidate: bool = False) -> Iterator[Scenario]:
    """The scenarios of one interchange file (.json, .jsonl, .jsonl.gz), in order."""
    for where, item, encoded in _iter_dicts(file):
        with gc_paused():  # the parsed object is freed before the collector runs again
            if encoded:
                item = _decode_line(item, where)
            try:
                scenario = scenario_from_dict(item, require_candidate=require_candidate)
            except ScenarioError as exc:
                raise ScenarioError(f"{where}: {exc}") from None
            except RecursionError:
                raise ScenarioError(f"{where}: a value is nested too deeply") from None
            del item
        yield scenario


def load_scenarios(path: "os.PathLike | str", require_candidate: bool = False) -> list[Scenario]:
    """All scenarios under ``path`` (see :func:`iter_scenarios`)."""
    return list(iter_scenarios(path, require_candidate=require_candidate))


def save_scenarios(path: "os.PathLike | str", items: Iterable[Scenario | Scene]) -> int:
    """Write scenarios (or bare scenes) to .jsonl.gz / .jsonl / .json (a list); returns the count."""
    out = Path(path)
    dicts = []
    for item in items:
        if isinstance(item, Scenario):
            dicts.append(scene_to_dict(item.scene, item.candidate))
        elif isinstance(item, Scene):
            dicts.append(scene_to_dict(item))
        else:
            raise TypeError(f"save_scenarios: expected Scenario or Scene, got {type(item).__name__}")
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.name.endswith((".jsonl.gz", ".jsonl")):
        opener = gzip.open if out.name.endswith(".gz") else open
        with opener(out, "wt", encoding="utf-8") as fh:
            for d in dicts:
                fh.write(json.dumps(d, separators=(",", ":")) + "\n")
    elif out.name.endswith(".json"):
        with open(out, "w", encoding="utf-8") as fh:
            json.dump(dicts, fh)
    else:
        raise ValueError(f"{out}: expected a .jsonl.gz, .jsonl or .json file name")
    return len(dicts)
