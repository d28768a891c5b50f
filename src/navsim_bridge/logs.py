"""OpenScene log pickles -> frame dicts, plus the frame-level geometry NAVSIM derives from them.

A log is a pickled ``list`` of frame dicts (one per 2 Hz key frame, time order), the file stem equal to the
frames' ``log_name``. The keys NAVSIM v1.1 reads are checked on load so that a broken log fails here, with the
file, frame index and key in the message, instead of deep inside metric caching.

Geometry conventions (NAVSIM / nuPlan): a pose is ``(x, y, heading)``; the global frame is the map's UTM frame;
a frame's ego pose is its rear axle: ``ego2global_translation[:2]`` and the yaw of the quaternion
``ego2global_rotation`` (w, x, y, z; normalised first, as pyquaternion does). The SE(2) maths is
:mod:`pdms.se2`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pdms import safe_pickle
from pdms.se2 import local_to_global, rotate

Frame = dict[str, Any]

# Every frame key that NAVSIM v1.1 (SceneLoader, AgentInput, metric caching) reads.
REQUIRED_FRAME_KEYS: tuple[str, ...] = (
    "token",
    "timestamp",
    "log_name",
    "scene_token",
    "map_location",
    "roadblock_ids",
    "traffic_lights",
    "ego2global_translation",
    "ego2global_rotation",
    "ego_dynamic_state",
    "driving_command",
    "cams",
    "lidar_path",
    "anns",
)
CAMERA_NAMES: tuple[str, ...] = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
ANNOTATION_KEYS: tuple[str, ...] = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
# gt_names NAVSIM maps to nuPlan TrackedObjectType; anything else is a KeyError in NAVSIM.
OBJECT_NAMES: frozenset[str] = frozenset(
    {"vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object", "ego"}
)
AGENT_NAMES: frozenset[str] = frozenset({"vehicle", "pedestrian", "bicycle", "ego"})  # nuPlan AGENT_TYPES
# nuPlan TrackedObjectType values: ``TrackedObjects`` keeps its objects stably sorted by them
TYPE_ORDER: dict[str, int] = {
    "vehicle": 0, "pedestrian": 1, "bicycle": 2, "traffic_cone": 3, "barrier": 4, "czone_sign": 5,
    "generic_object": 6, "ego": 7,
}
MAP_LOCATIONS: frozenset[str] = frozenset(
    {"us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hazelwood", "sg-one-north"}
)


class LogFormatError(ValueError):
    """A log pickle cannot be read or a frame lacks what NAVSIM reads."""


# --------------------------------------------------------------------------------------------------------------
# Reading


def list_log_files(log_dir: Path, log_names: Sequence[str] | None = None) -> list[Path]:
    """Sorted ``*.pkl`` files of a log folder (optionally only the given log names).

    NAVSIM unpickles every entry of the folder and crashes on stray files; the bridge considers only ``*.pkl``
    files (a documented deviation) and sorts them so that runs are reproducible.
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise LogFormatError(f"log folder {log_dir} does not exist")
    files = sorted(p for p in log_dir.iterdir() if p.suffix == ".pkl" and p.is_file())
    if log_names is not None:
        wanted = set(log_names)
        files = [p for p in files if p.stem in wanted]
    return files


def load_log(path: Path, validate: bool = True) -> list[Frame]:
    """Unpickle one OpenScene log and (by default) check every frame for the keys NAVSIM reads.

    Logs come from users, so they are unpickled with the restricted loader (numpy arrays and builtin data
    only): a log naming any other global fails here, naming it, and nothing in it runs (NAVSIM itself loads
    logs unrestricted).
    """
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            frames = safe_pickle.load(handle)
    except FileNotFoundError:
        raise LogFormatError(f"log {path} does not exist") from None
    except safe_pickle.UnsafePickleError as err:
        raise LogFormatError(f"log {path} is not a safe pickle: {err}") from None
    except safe_pickle.UNREADABLE_PICKLE_ERRORS as err:
        raise LogFormatError(f"log {path} is not a readable pickle ({type(err).__name__}: {err})") from None
    if not isinstance(frames, list):
        raise LogFormatError(f"log {path} holds a {type(frames).__name__}, expected a list of frame dicts")
    if validate:
        validate_frames(frames, path)
    return frames


def validate_frames(frames: list[Frame], source: Path | str) -> None:
    """Raise LogFormatError naming ``source``, frame index and key for the first problem found."""
    stem = Path(source).stem
    for index, frame in enumerate(frames):
        where = f"log {source} frame {index}"
        if not isinstance(frame, dict):
            raise LogFormatError(f"{where}: expected a dict, got {type(frame).__name__}")
        missing = [key for key in REQUIRED_FRAME_KEYS if key not in frame]
        if missing:
            raise LogFormatError(f"{where}: missing key(s) {', '.join(missing)}")
        token = frame["token"]
        if not isinstance(token, str) or not token or "/" in token:
            raise LogFormatError(f"{where}: token {token!r} must be a non-empty string without '/'")
        if frame["log_name"] != stem:
            raise LogFormatError(f"{where}: log_name {frame['log_name']!r} differs from the file name {stem!r}")
        if frame["map_location"] not in MAP_LOCATIONS:
            raise LogFormatError(f"{where}: map_location {frame['map_location']!r} is not a nuPlan city")
        if any(not isinstance(rb, str) for rb in frame["roadblock_ids"]):
            raise LogFormatError(f"{where}: roadblock_ids must be strings")
        if np.shape(frame["ego2global_rotation"]) != (4,) or np.shape(frame["ego2global_translation"]) != (3,):
            raise LogFormatError(f"{where}: ego2global_translation must be (3,), ego2global_rotation (4,)")
        if np.shape(frame["ego_dynamic_state"]) != (4,):
            raise LogFormatError(f"{where}: ego_dynamic_state must be [vx, vy, ax, ay]")
        if np.shape(frame["driving_command"]) != (4,):
            raise LogFormatError(f"{where}: driving_command must be a one-hot of length 4")
        cams = frame["cams"]
        if not isinstance(cams, dict) or any(name not in cams for name in CAMERA_NAMES):
            raise LogFormatError(f"{where}: cams must hold all of {', '.join(CAMERA_NAMES)}")
        if not isinstance(frame["lidar_path"], str):
            raise LogFormatError(f"{where}: lidar_path must be a string")
        _validate_annotations(frame["anns"], where)


def _validate_annotations(anns: Any, where: str) -> None:
    if not isinstance(anns, dict) or any(key not in anns for key in ANNOTATION_KEYS):
        raise LogFormatError(f"{where}: anns must hold {', '.join(ANNOTATION_KEYS)}")
    lengths = {key: len(anns[key]) for key in ANNOTATION_KEYS}
    if len(set(lengths.values())) != 1:
        raise LogFormatError(f"{where}: annotation lengths differ {lengths}")
    if lengths["gt_boxes"] and np.shape(anns["gt_boxes"])[-1] != 7:
        raise LogFormatError(f"{where}: gt_boxes must be (N, 7) [x, y, z, l, w, h, yaw]")
    unknown = {str(name) for name in anns["gt_names"]} - OBJECT_NAMES
    if unknown:
        raise LogFormatError(f"{where}: unknown object name(s) {sorted(unknown)}")


# --------------------------------------------------------------------------------------------------------------
# Geometry


def quaternion_yaw(q: Sequence[float]) -> np.float64:
    """Yaw of a (w, x, y, z) quaternion, bit for bit what NAVSIM reads: ``Quaternion(*q).yaw_pitch_roll[0]``.

    Reproduces pyquaternion (0.9.5 - 0.9.9) step by step, in its float order:

    * the four entries become Python floats, then one float64 array;
    * the quaternion is normalised only when ``abs(1 - q.q) >= 1e-14`` (``q.q`` by ``np.dot``), and then divided
      by ``math.sqrt(q.q)``; a unit quaternion is used as stored, unscaled;
    * ``yaw = arctan2(2 (w z - x y), 1 - 2 (y**2 + z**2))`` on float64 scalars. pyquaternion's yaw has
      ``- x y`` where the textbook z-y-x yaw has ``+ x y``; for the planar quaternions of a ground vehicle
      (x = y = 0) the two agree, for a pitched or rolled one only pyquaternion's is NAVSIM's.
    """
    quat = np.asarray([float(e) for e in q])  # (4,) float64
    sum_of_squares = np.dot(quat, quat)
    if not abs(1.0 - sum_of_squares) < 1e-14:
        norm = math.sqrt(sum_of_squares)
        if norm > 0:
            quat = quat / norm
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return np.arctan2(2 * (w * z - x * y), 1 - 2 * (y ** 2 + z ** 2))


def frame_ego_pose(frame: Frame) -> np.ndarray:
    """Global rear-axle pose ``(3,)`` float64 of one frame (NAVSIM's ``global_ego_pose`` of a frame dict)."""
    translation = frame["ego2global_translation"]
    return np.array(
        [translation[0], translation[1], quaternion_yaw(frame["ego2global_rotation"])], dtype=np.float64
    )


def frames_ego_poses(frames: Sequence[Frame]) -> np.ndarray:
    """Global rear-axle poses ``(N, 3)`` float64, C-contiguous (NAVSIM's ``np.array(global_ego_poses)``)."""
    if not frames:
        return np.zeros((0, 3))
    return np.array([frame_ego_pose(f) for f in frames], dtype=np.float64)


# --------------------------------------------------------------------------------------------------------------
# Annotations


@dataclass(frozen=True)
class Annotations:
    """NAVSIM's per-frame annotations (ego frame of that frame)."""

    boxes: np.ndarray  # (N, 7) [x, y, z, length, width, height, yaw], m / rad, relative to the ego rear axle
    names: list[str]  # (N,)
    velocity_3d: np.ndarray  # (N, 3) m/s, treated by NAVSIM as ego-frame velocity ([:2] used)
    instance_tokens: list[str]
    track_tokens: list[str]

    def __len__(self) -> int:
        return len(self.names)


def frame_annotations(frame: Frame) -> Annotations:
    anns = frame["anns"]
    n = len(anns["gt_names"])
    boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(n, 7)
    velocity = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(n, 3)
    return Annotations(
        boxes=boxes,
        names=[str(name) for name in anns["gt_names"]],
        velocity_3d=velocity,
        instance_tokens=[str(t) for t in anns["instance_tokens"]],
        track_tokens=[str(t) for t in anns["track_tokens"]],
    )


@dataclass(frozen=True)
class GlobalObjects:
    """One frame's annotated objects in the global frame (NAVSIM's ``annotations_to_detection_tracks``)."""

    track_tokens: list[str]
    names: list[str]
    poses: np.ndarray  # (N, 3) global box-centre pose
    sizes: np.ndarray  # (N, 3) length, width, height [m]
    velocities: np.ndarray  # (N, 2) global velocity [m/s]; zero for static types

    def __len__(self) -> int:
        return len(self.track_tokens)


def type_sorted(names: Sequence[str]) -> list[int]:
    """Indices of ``names`` stably sorted by nuPlan type value (the order of a nuPlan ``TrackedObjects``)."""
    return sorted(range(len(names)), key=lambda i: TYPE_ORDER[names[i]])


def frame_objects_global(frame: Frame) -> GlobalObjects:
    """Boxes rotated by the ego yaw and shifted by the ego rear axle; agent velocities rotated by the ego yaw.

    Objects are returned in nuPlan's ``TrackedObjects`` order (stably sorted by type: vehicles, pedestrians,
    bicycles, cones, barriers, construction signs, generic objects, ego), which is the order NAVSIM iterates.
    """
    anns = frame_annotations(frame)
    order = type_sorted(anns.names)
    if order != list(range(len(order))):
        anns = Annotations(
            boxes=anns.boxes[order],
            names=[anns.names[i] for i in order],
            velocity_3d=anns.velocity_3d[order],
            instance_tokens=[anns.instance_tokens[i] for i in order],
            track_tokens=[anns.track_tokens[i] for i in order],
        )
    ego = frame_ego_pose(frame)
    local = anns.boxes
    poses = local_to_global(local[:, [0, 1, 6]], ego).reshape(len(anns), 3)  # x, y, yaw of each box
    is_agent = np.array([name in AGENT_NAMES for name in anns.names], dtype=bool)
    velocities = rotate(anns.velocity_3d[:, :2], ego[2]) * is_agent[:, None]
    return GlobalObjects(
        track_tokens=anns.track_tokens,
        names=anns.names,
        poses=poses,
        sizes=local[:, 3:6].copy(),
        velocities=velocities.reshape(len(anns), 2),
    )
