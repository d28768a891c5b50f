"""Read NAVSIM's own metric-cache folders (v1.1 and v2.2) without navsim or nuplan installed.

``run_metric_caching.py`` writes ``metadata/*.csv`` (one column ``file_name``) and, per token,
``<log>/<scenario type>/<token>/metric_cache.pkl``: an lzma-compressed pickle of a NAVSIM ``MetricCache``
made of nuPlan objects. The paths in the CSV are absolute paths of the machine that wrote the cache, so
the pickles are found relative to the folder given (the last four path components).

**Security boundary.** A pickle can run arbitrary code when loaded, and a cache folder is user input. The
pickles are read with :class:`pdms.safe_pickle.RestrictedUnpickler`, whose allow-list is extended here with
exactly the classes NAVSIM writes (:data:`STAND_INS`), each mapped onto an inert stand-in: a stand-in only
records its constructor arguments and pickled state, and is then converted into this project's own types
(:class:`~pdms.scenario.Scene`, with :class:`~pdms.scene_v2.SceneV2` for v2.2 caches). Every other global
is refused with :class:`~pdms.safe_pickle.UnsafePickleError`; enums become plain names, paths become
``PurePosixPath`` (no file access), geometries are parsed from WKB by shapely.

* v1.1 cache -> a v1.1 scene: the observation is the cache's 51 occupancy maps (exact polygons), each row
  typed and with the velocity of its "unique object", as ``PDMScorer`` sees them.
* v2.2 cache -> a v2 scene: the observation is the 41 logged detections (the non-reactive traffic policy's
  input), the red lights come from the cache's traffic-light occupancy maps, plus the human and past-human
  trajectories, log name, start time and frame type.
"""

from __future__ import annotations

import csv
import lzma
import math
import os
import pickle
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Iterator

import numpy as np
import shapely

from .config import PACIFICA
from .geometry import box_coords, closed_ring
from .scenario import EgoState, MapObject, Observation, Scenario, ScenarioError, Scene
from .safe_pickle import UnsafePickleError, load
from .scene_v2 import PastHuman, SceneV2

CACHE_FILE = "metric_cache.pkl"
METADATA_DIR = "metadata"


class MetricCacheError(ScenarioError):
    """A metric-cache file that cannot be read or is not what NAVSIM writes; the message names the file."""


# ------------------------------------------------------------------------------------- stand-in classes


class _Pickled:
    """Inert record of one pickled NAVSIM / nuPlan object: its constructor arguments and its state."""

    __slots__ = ("args", "fields")
    kind = "object"

    def __new__(cls, *args: Any) -> "_Pickled":
        obj = object.__new__(cls)
        obj.args = args
        obj.fields = {}
        return obj

    def __init__(self, *args: Any) -> None:  # REDUCE calls cls(*args); __new__ has kept them
        pass

    def __setstate__(self, state: Any) -> None:
        parts = state if isinstance(state, tuple) and len(state) == 2 else (state,)  # (dict, slots) or dict
        for part in parts:
            if part is None:
                continue
            if not isinstance(part, dict):
                raise MetricCacheError(f"{self.kind}: unexpected pickled state of type {type(part).__name__}")
            self.fields.update(part)

    def get(self, name: str) -> Any:
        try:
            return self.fields[name]
        except KeyError:
            raise MetricCacheError(f"{self.kind} has no field {name!r}") from None

    def arg(self, i: int) -> Any:
        if len(self.args) <= i:
            raise MetricCacheError(f"{self.kind}: expected at least {i + 1} constructor arguments")
        return self.args[i]


def _stand_in(module: str, qualname: str) -> type:
    return type(qualname, (_Pickled,), {"__slots__": (), "kind": qualname, "__module__": __name__})


_CLASSES = {
    "navsim.planning.metric_caching.metric_cache": ("MetricCache", "MapParameters"),
    "navsim.common.dataclasses": ("Trajectory",),
    "navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation": ("PDMObservation",),
    "navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map": ("PDMDrivableMap",
                                                                                     "PDMOccupancyMap"),
    "navsim.planning.simulation.planner.pdm_planner.utils.pdm_path": ("PDMPath",),
    "nuplan.common.actor_state.agent": ("Agent",),
    "nuplan.common.actor_state.static_object": ("StaticObject",),
    "nuplan.common.actor_state.car_footprint": ("CarFootprint",),
    "nuplan.common.actor_state.dynamic_car_state": ("DynamicCarState",),
    "nuplan.common.actor_state.ego_state": ("EgoState",),
    "nuplan.common.actor_state.oriented_box": ("OrientedBox",),
    "nuplan.common.actor_state.scene_object": ("SceneObjectMetadata",),
    "nuplan.common.actor_state.state_representation": ("StateSE2", "StateVector2D", "TimePoint"),
    "nuplan.common.actor_state.tracked_objects": ("TrackedObjects",),
    "nuplan.common.actor_state.vehicle_parameters": ("VehicleParameters",),
    "nuplan.planning.simulation.observation.observation_type": ("DetectionsTracks",),
    "nuplan.planning.simulation.trajectory.interpolated_trajectory": ("InterpolatedTrajectory",),
    "nuplan.planning.simulation.trajectory.trajectory_sampling": ("TrajectorySampling",),
}

# nuPlan / NAVSIM enums, pickled as ``Enum(value)``
TRACKED_OBJECT_TYPES = ("vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign",
                        "generic_object", "ego")  # TrackedObjectType values 0 ... 7
SEMANTIC_MAP_LAYERS = ("LANE", "INTERSECTION", "STOP_LINE", "TURN_STOP", "CROSSWALK", "DRIVABLE_AREA", "YIELD",
                       "TRAFFIC_LIGHT", "STOP_SIGN", "EXTENDED_PUDO", "SPEED_BUMP", "LANE_CONNECTOR",
                       "BASELINE_PATHS", "BOUNDARIES", "WALKWAYS", "CARPARK_AREA", "PUDO", "ROADBLOCK",
                       "ROADBLOCK_CONNECTOR")  # SemanticMapLayer values 0 ... 18
SCENE_FRAME_TYPES = ("original", "synthetic")  # SceneFrameType values 0, 1


def _enum(name: str, names: tuple[str, ...]):
    def build(value: Any) -> str:
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < len(names):
            raise MetricCacheError(f"{name}: unknown value {value!r}")
        return names[value]

    build.__name__ = name
    return build


def _path(*parts: Any) -> PurePosixPath:
    if not all(isinstance(p, str) for p in parts):
        raise MetricCacheError("PosixPath: expected string parts")
    return PurePosixPath(*parts)


def _from_wkb(data: Any, *args: Any) -> Any:
    if not isinstance(data, (bytes, str)):
        raise MetricCacheError(f"geometry: expected WKB bytes, got {type(data).__name__}")
    return shapely.from_wkb(data)


STAND_INS: dict[tuple[str, str], Any] = {
    **{(module, name): _stand_in(module, name) for module, names in _CLASSES.items() for name in names},
    ("nuplan.common.actor_state.tracked_objects_types", "TrackedObjectType"):
        _enum("TrackedObjectType", TRACKED_OBJECT_TYPES),
    ("nuplan.common.maps.maps_datatypes", "SemanticMapLayer"): _enum("SemanticMapLayer", SEMANTIC_MAP_LAYERS),
    ("navsim.common.enums", "SceneFrameType"): _enum("SceneFrameType", SCENE_FRAME_TYPES),
    ("pathlib", "PosixPath"): _path,
    ("shapely.io", "from_wkb"): _from_wkb,
}
"""Everything a NAVSIM v1.1 / v2.2 metric cache may name besides numpy's array reconstruction."""


def load_metric_cache(path: "os.PathLike | str") -> _Pickled:
    """The stand-in tree of one ``metric_cache.pkl`` (restricted unpickling; see the module docstring)."""

    try:
        with lzma.open(path, "rb") as fh:
            obj = load(fh, extra_globals=STAND_INS)
    except UnsafePickleError as exc:
        raise MetricCacheError(f"{path}: refused: {exc}") from None
    except (lzma.LZMAError, EOFError, OSError) as exc:
        raise MetricCacheError(f"{path}: cannot read ({exc})") from None
    except MetricCacheError as exc:
        raise MetricCacheError(f"{path}: {exc}") from None
    except (pickle.UnpicklingError, ValueError, TypeError, AttributeError, KeyError, IndexError) as exc:
        raise MetricCacheError(f"{path}: not a valid metric cache ({type(exc).__name__}: {exc})") from None
    if type(obj).__name__ != "MetricCache" or not isinstance(obj, _Pickled):
        raise MetricCacheError(f"{path}: expected a NAVSIM MetricCache, got {type(obj).__name__}")
    return obj


# ------------------------------------------------------------------------------------------ conversion


def _kind(obj: Any, *kinds: str) -> _Pickled:
    if not isinstance(obj, _Pickled) or obj.kind not in kinds:
        got = obj.kind if isinstance(obj, _Pickled) else type(obj).__name__
        raise MetricCacheError(f"expected {' or '.join(kinds)}, got {got}")
    return obj


def _float(value: Any, what: str) -> float:
    if isinstance(value, (bool, str)) or value is None:
        raise MetricCacheError(f"{what}: expected a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise MetricCacheError(f"{what} is not finite")
    return out


def _se2(obj: Any) -> tuple[float, float, float]:
    s = _kind(obj, "StateSE2")
    return _float(s.get("x"), "StateSE2.x"), _float(s.get("y"), "StateSE2.y"), _float(s.get("heading"),
                                                                                           "StateSE2.heading")


def _vector2(obj: Any) -> tuple[float, float]:
    v = _kind(obj, "StateVector2D")
    return _float(v.get("_x"), "StateVector2D.x"), _float(v.get("_y"), "StateVector2D.y")


def _time_us(obj: Any) -> int:
    t = _kind(obj, "TimePoint").get("time_us")
    if isinstance(t, bool) or not isinstance(t, int):
        raise MetricCacheError(f"TimePoint.time_us: expected an integer, got {t!r}")
    return t


def _rear_axle(ego: _Pickled) -> tuple[float, float, float]:
    """nuPlan ``CarFootprint.rear_axle``: cached, or the box centre moved back by rear-axle-to-centre."""
    footprint = _kind(ego.get("_car_footprint"), "CarFootprint")
    if "rear_axle" in footprint.fields:
        return _se2(footprint.fields["rear_axle"])
    x, y, heading = _se2(footprint.get("_center"))
    distance = -float(PACIFICA.rear_axle_to_center)
    return x + distance * np.cos(heading), y + distance * np.sin(heading), heading


@dataclass(frozen=True)
class _EgoRecord:
    time_us: int
    rear_axle: tuple[float, float, float]
    velocity: tuple[float, float]
    acceleration: tuple[float, float]
    steering_angle: float
    steering_rate: float
    angular_velocity: float
    angular_acceleration: float


def _ego(obj: Any) -> _EgoRecord:
    ego = _kind(obj, "EgoState")
    dyn = _kind(ego.get("_dynamic_car_state"), "DynamicCarState")
    return _EgoRecord(
        time_us=_time_us(ego.get("_time_point")),
        rear_axle=_rear_axle(ego),
        velocity=_vector2(dyn.get("_rear_axle_velocity_2d")),
        acceleration=_vector2(dyn.get("_rear_axle_acceleration_2d")),
        steering_angle=_float(ego.get("_tire_steering_angle"), "EgoState.tire_steering_angle"),
        steering_rate=_float(dyn.get("_tire_steering_rate"), "DynamicCarState.tire_steering_rate"),
        angular_velocity=_float(dyn.get("_angular_velocity"), "DynamicCarState.angular_velocity"),
        angular_acceleration=_float(dyn.get("_angular_acceleration"), "DynamicCarState.angular_acceleration"),
    )


def _ego_state(rec: _EgoRecord) -> EgoState:
    return EgoState(timestamp_us=rec.time_us, rear_axle=np.array(rec.rear_axle), velocity=np.array(rec.velocity),
                    acceleration=np.array(rec.acceleration), tire_steering_angle=rec.steering_angle,
                    tire_steering_rate=rec.steering_rate, angular_velocity=rec.angular_velocity,
                    angular_acceleration=rec.angular_acceleration)


def _trajectory_egos(obj: Any) -> list[_EgoRecord]:
    states = _kind(obj, "InterpolatedTrajectory").arg(0)
    if not isinstance(states, list) or len(states) < 2:
        raise MetricCacheError("InterpolatedTrajectory: expected a list of at least 2 states")
    return [_ego(s) for s in states]


def _reference(obj: Any, t0_us: int) -> tuple[np.ndarray, float]:
    """PDM-Closed poses (N, 3) and their spacing; NAVSIM's caches hold 0.1 s poses from t0."""
    egos = _trajectory_egos(obj)
    times = np.array([e.time_us for e in egos], dtype=np.int64)
    step = int(times[1] - times[0])
    if times[0] != t0_us or step <= 0 or np.any(times != t0_us + step * np.arange(len(times))):
        raise MetricCacheError("MetricCache.trajectory: PDM-Closed poses are not evenly spaced from t0")
    return np.array([e.rear_axle for e in egos], dtype=np.float64), step * 1e-6


def _centerline(obj: Any) -> np.ndarray:
    states = _kind(obj, "PDMPath").arg(0)
    if not isinstance(states, list) or len(states) < 2:
        raise MetricCacheError("PDMPath: expected a list of at least 2 states")
    return np.array([_se2(s) for s in states], dtype=np.float64)


def _polygon(geom: Any, what: str) -> shapely.Polygon:
    if not isinstance(geom, shapely.Polygon):
        raise MetricCacheError(f"{what}: expected a polygon, got {type(geom).__name__}")
    return geom


def _drivable_map(obj: Any) -> tuple[MapObject, ...]:
    m = _kind(obj, "PDMDrivableMap")
    tokens, types, geoms = m.arg(0), m.arg(1), m.arg(2)
    if not (isinstance(tokens, list) and isinstance(types, list) and len(tokens) == len(types) == len(geoms)):
        raise MetricCacheError("PDMDrivableMap: tokens, types and geometries differ in length")
    return tuple(MapObject(str(tok), str(typ), _polygon(g, f"PDMDrivableMap[{tok}]"))
                 for tok, typ, g in zip(tokens, types, geoms))


@dataclass(frozen=True)
class _Track:
    token: str
    type: str
    velocity: tuple[float, float]
    box: tuple[float, float, float, float, float, float] | None  # centre x, y, heading, length, width, height


def _track(obj: Any) -> _Track:
    o = _kind(obj, "Agent", "StaticObject")
    meta = _kind(o.get("_metadata"), "SceneObjectMetadata")
    token = meta.get("track_token")
    if not isinstance(token, str):
        raise MetricCacheError(f"{o.kind}: track_token must be a string")
    typ = o.get("_tracked_object_type")
    velocity = _vector2(o.get("_velocity")) if o.kind == "Agent" else (0.0, 0.0)
    box = _kind(o.get("_box"), "OrientedBox")
    size = tuple(_float(box.get(n), f"OrientedBox.{n}") for n in ("_length", "_width", "_height"))
    return _Track(token, typ, velocity, (*_se2(box.get("_center")), *size))


def _box_geometry(obj: Any, track: _Track) -> shapely.Polygon:
    """nuPlan ``OrientedBox.geometry``: the cached polygon when pickled, else built from the box."""
    box = _kind(obj, "Agent", "StaticObject").get("_box")
    if "geometry" in box.fields:
        return _polygon(box.fields["geometry"], f"box of {track.token}")

    x, y, h, length, width, _ = track.box
    coords = box_coords(np.array([x, y]), np.array(h), length / 2.0, width / 2.0)
    return shapely.polygons(closed_ring(coords))


def _poses_from_polygons(polys: list) -> tuple[np.ndarray, np.ndarray]:
    """Centre poses (K, 3) and (length, width) (K, 2) of oriented-box polygons with ring FL, RL, RR, FR."""
    if not polys:
        return np.zeros((0, 3)), np.zeros((0, 2))
    arr = np.array(polys, dtype=object)
    if np.any(shapely.get_num_coordinates(arr) != 5):
        raise MetricCacheError("occupancy map: object polygons must be boxes (4 corners)")
    ring = shapely.get_coordinates(arr).reshape(-1, 5, 2)
    fl, rl, rr, fr = ring[:, 0], ring[:, 1], ring[:, 2], ring[:, 3]
    centre = (fl + rr) / 2.0
    heading = np.arctan2(fl[:, 1] - rl[:, 1], fl[:, 0] - rl[:, 0])
    size = np.stack([np.hypot(*(fl - rl).T), np.hypot(*(fl - fr).T)], axis=1)
    return np.column_stack([centre, heading]), size


def _observation(frames: list[list[tuple]], collided: tuple[str, ...] = ()) -> Observation:
    """Rows ``(token, type, velocity, pose or None, size or None, polygon)`` per frame -> Observation.

    Rows without a pose (occupancy maps store polygons only) get the pose and size of their polygon.
    """
    rows = [(f, *row) for f, frame in enumerate(frames) for row in frame]
    missing = [k for k, r in enumerate(rows) if r[4] is None]
    derived_poses, derived_sizes = _poses_from_polygons([rows[k][6] for k in missing])
    poses = np.zeros((len(rows), 3))
    sizes = np.zeros((len(rows), 3))
    known = [k for k, r in enumerate(rows) if r[4] is not None]
    if known:
        poses[known] = [rows[k][4] for k in known]
        sizes[known] = [rows[k][5] for k in known]
    if missing:
        poses[missing] = derived_poses
        sizes[missing, :2] = derived_sizes
    polygons = np.empty(len(rows), dtype=object)
    polygons[:] = [r[6] for r in rows]
    return Observation(
        num_frames=len(frames),
        frame=np.array([r[0] for r in rows], dtype=np.int64),
        tokens=tuple(r[1] for r in rows),
        types=tuple(r[2] for r in rows),
        poses=poses,
        sizes=sizes,
        velocities=np.array([r[3] for r in rows], dtype=np.float64).reshape(-1, 2),
        collided_track_ids=collided,
        polygons=polygons,
    )


def _occupancy_observation(obs: _Pickled) -> Observation:
    """v1.1: the occupancy maps as ``PDMScorer`` reads them (red-light rows, skipped by v1.1 scoring, dropped)."""
    maps = obs.get("_occupancy_maps")
    index = obs.get("_global_to_local_idcs")
    unique = {tok: _track(o) for tok, o in obs.get("_unique_objects").items()}
    red_marker = obs.get("_red_light_token")
    frames = []
    for local in index:
        occ = _kind(maps[local], "PDMOccupancyMap")
        frame = []
        for tok, geom in zip(occ.arg(0), occ.arg(1)):
            if red_marker in tok:
                continue
            if tok not in unique:
                raise MetricCacheError(f"PDMObservation: occupancy-map token {tok!r} has no unique object")
            track = unique[tok]
            frame.append((tok, track.type, track.velocity, None, None, _polygon(geom, f"occupancy map object {tok}")))
        frames.append(frame)
    return _observation(frames, tuple(obs.get("_collided_track_ids")))


def _detections_observation(obs: _Pickled) -> Observation:
    """v2.2: the logged detections of t = 0 ... 4 s (what the non-reactive policy replays)."""
    frames = []
    for det in obs.get("_detections_tracks"):
        tracked = _kind(_kind(det, "DetectionsTracks").get("tracked_objects"), "TrackedObjects")
        frame = []
        for o in tracked.get("tracked_objects"):
            track = _track(o)
            x, y, h, length, width, height = track.box
            frame.append((track.token, track.type, track.velocity, [x, y, h], [length, width, height],
                          _box_geometry(o, track)))
        frames.append(frame)
    return _observation(frames)


def _red_lights(obs: _Pickled, num_frames: int) -> tuple:
    maps = obs.get("_occupancy_maps_tl")
    if maps is None:
        return tuple(() for _ in range(num_frames))
    out = []
    for entry in maps[:num_frames]:
        tokens, polygons = entry
        out.append(tuple((str(t), _polygon(p, f"red light {t}")) for t, p in zip(tokens, list(polygons))))
    return tuple(out)


def _past_human(obj: Any) -> PastHuman | None:
    if obj is None:
        return None
    egos = _trajectory_egos(obj)
    return PastHuman(
        time_us=np.array([e.time_us for e in egos], dtype=np.int64),
        states=np.array([[e.rear_axle[0], e.rear_axle[1], *e.velocity, *e.acceleration, e.steering_angle,
                          e.rear_axle[2]] for e in egos], dtype=np.float64),
    )


def _human_trajectory(obj: Any) -> np.ndarray | None:
    if obj is None:
        return None
    poses = np.asarray(_kind(obj, "Trajectory").get("poses"), dtype=np.float64)
    if poses.shape != (8, 3) or not np.isfinite(poses).all():
        raise MetricCacheError(f"MetricCache.human_trajectory: expected 8 finite poses, got shape {poses.shape}")
    return poses


def metric_cache_to_scene(cache: _Pickled, token: str, log_name: str) -> Scene:
    """Convert a loaded ``MetricCache`` (v1.1 or v2.2) into a :class:`Scene`."""
    cache = _kind(cache, "MetricCache")
    ego = _ego(cache.get("ego_state"))
    reference, interval = _reference(cache.get("trajectory"), ego.time_us)
    obs = _kind(cache.get("observation"), "PDMObservation")
    v2 = None
    if "human_trajectory" in cache.fields:  # NAVSIM v2.x
        observation = _detections_observation(obs)
        v2 = SceneV2(
            log_name=str(cache.get("log_name")),
            start_time_s=_time_us(cache.get("timepoint")) * 1e-6,  # TimePoint.time_s
            frame_type=cache.get("scene_type"),
            red_lights=_red_lights(obs, observation.num_frames),
            human_trajectory=_human_trajectory(cache.get("human_trajectory")),
            past_human=_past_human(cache.get("past_human_trajectory")),
        )
    else:
        observation = _occupancy_observation(obs)
    route = cache.get("route_lane_ids")
    if not isinstance(route, list) or not all(isinstance(r, str) for r in route):
        raise MetricCacheError("MetricCache.route_lane_ids: expected a list of strings")
    return Scene(
        token=token,
        ego=_ego_state(ego),
        reference_poses=reference,
        centerline=_centerline(cache.get("centerline")),
        route_lane_ids=tuple(route),
        map_objects=_drivable_map(cache.get("drivable_area_map")),
        observation=observation,
        reference_interval_s=interval,
        meta={"source": "navsim-metric-cache", "log_name": log_name},
        v2=v2,
    )


# --------------------------------------------------------------------------------------------- folders


def is_metric_cache_dir(path: "os.PathLike | str") -> bool:
    """True for a folder with NAVSIM's ``metadata/*.csv``."""
    root = Path(path)
    return root.is_dir() and (root / METADATA_DIR).is_dir() and any((root / METADATA_DIR).glob("*.csv"))


def cache_files(path: "os.PathLike | str") -> list[tuple[str, str, Path]]:
    """(token, log name, local file) of every cache listed in ``metadata/*.csv``, in listed order.

    A listed path is resolved relative to ``path`` from its last four components
    (``<log>/<scenario type>/<token>/metric_cache.pkl``), whatever machine wrote it.
    """
    root = Path(path)
    out, seen = [], {}
    for meta in sorted((root / METADATA_DIR).glob("*.csv")):
        with open(meta, encoding="utf-8", newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None or "file_name" not in reader.fieldnames:
                raise MetricCacheError(f"{meta}: expected a 'file_name' column")
            for line, row in enumerate(reader, 2):
                parts = PurePosixPath(row["file_name"].replace("\\", "/")).parts
                if len(parts) < 4 or parts[-1] != CACHE_FILE:
                    raise MetricCacheError(f"{meta}:{line}: {row['file_name']!r} is not a .../{CACHE_FILE} path")
                log, kind, token = parts[-4:-1]
                if any(p in ("", ".", "..") for p in (log, kind, token)):
                    raise MetricCacheError(f"{meta}:{line}: {row['file_name']!r} has an unsafe component")
                if token in seen:
                    raise MetricCacheError(f"{meta}:{line}: token {token} is listed twice (also {seen[token]})")
                seen[token] = f"{meta.name}:{line}"
                local = root / log / kind / token / CACHE_FILE
                if not local.is_file():
                    raise MetricCacheError(f"{meta}:{line}: {local} does not exist (listed as {row['file_name']})")
                out.append((token, log, local))
    if not out:
        raise MetricCacheError(f"{root}: metadata lists no metric caches")
    return out


def load_scene(path: "os.PathLike | str", token: str | None = None, log_name: str | None = None) -> Scene:
    """One ``metric_cache.pkl`` as a :class:`Scene` (token / log default to the folder names)."""
    p = Path(path)
    cache = load_metric_cache(p)
    try:
        return metric_cache_to_scene(cache, token or p.parent.name, log_name or p.parent.parent.parent.name)
    except ValueError as exc:  # MetricCacheError, ScenarioError, SceneV2Error included
        raise MetricCacheError(f"{p}: {exc}") from None
    except (TypeError, KeyError, AttributeError, IndexError) as exc:  # a structure NAVSIM does not write
        raise MetricCacheError(f"{p}: not a NAVSIM metric cache ({type(exc).__name__}: {exc})") from None


def iter_metric_cache(path: "os.PathLike | str") -> Iterator[Scenario]:
    """Scenarios (no candidate) of a NAVSIM metric-cache folder, in metadata order."""
    for token, log, file in cache_files(path):
        yield Scenario(load_scene(file, token, log), None)
