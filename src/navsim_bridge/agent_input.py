"""What a NAVSIM agent is given: ``AgentInput`` with NAVSIM v1.1's field names, built from frame dicts.

``build_agent_input`` gives what ``AgentInput.from_scene_dict_list`` (NAVSIM v1.1's evaluation path) gives, bit for
bit: the same float operations in the same order and the same dtypes (see ``build_ego_statuses``):

* ``ego_pose``: the history frames' global rear-axle poses expressed relative to the current one (index
  ``num_history_frames - 1``; its pose is ``(0, 0, 0)``), heading wrapped, cast to float32;
* ``ego_velocity`` / ``ego_acceleration``: ``ego_dynamic_state[:2]`` / ``[2:]`` as stored, i.e. in *each frame's
  own* rear-axle frame (not rotated into the current frame), float32;
* ``driving_command``: the frame's one-hot ``(left, straight, right, unknown)``, as an int array;
* cameras: the selected cameras of the selected history frames are loaded with PIL (``np.array(Image.open(p))``,
  H x W x 3 uint8 for RGB JPEGs) together with ``sensor2lidar_rotation/translation``, ``cam_intrinsic``
  (-> ``intrinsics``) and ``distortion``; every other camera is an empty ``Camera()``. The default loads CAM_F0 of
  the current frame only (what a front-camera agent's ``SensorConfig`` asks for).

``to_navsim()`` / ``from_navsim()`` convert to and from NAVSIM's classes when ``navsim`` is importable.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pdms.se2 import absolute_to_relative

from .logs import Frame, frames_ego_poses

CAMERA_FIELDS: tuple[str, ...] = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")


class SensorError(ValueError):
    """A camera image is missing or unreadable."""


@dataclass
class EgoStatus:
    """One ego status (NAVSIM ``EgoStatus``)."""

    ego_pose: np.ndarray  # (3,) x, y, heading; relative to the current rear axle unless in_global_frame
    ego_velocity: np.ndarray  # (2,) float32 vx, vy [m/s] in this frame's own rear-axle frame
    ego_acceleration: np.ndarray  # (2,) float32 ax, ay [m/s^2] in this frame's own rear-axle frame
    driving_command: np.ndarray  # (4,) int one-hot (left, straight, right, unknown)
    in_global_frame: bool = False


@dataclass
class Camera:
    """One camera (NAVSIM ``Camera``); all fields None when not loaded."""

    image: np.ndarray | None = None  # (H, W, 3) uint8
    sensor2lidar_rotation: np.ndarray | None = None  # (3, 3)
    sensor2lidar_translation: np.ndarray | None = None  # (3,) m
    intrinsics: np.ndarray | None = None  # (3, 3) pixels
    distortion: np.ndarray | None = None  # (5,) k1, k2, p1, p2, k3
    camera_path: Path | None = None  # file the image came from (NAVSIM main adds this field)


@dataclass
class Cameras:
    """The eight cameras of one frame (NAVSIM ``Cameras``)."""

    cam_f0: Camera = field(default_factory=Camera)
    cam_l0: Camera = field(default_factory=Camera)
    cam_l1: Camera = field(default_factory=Camera)
    cam_l2: Camera = field(default_factory=Camera)
    cam_r0: Camera = field(default_factory=Camera)
    cam_r1: Camera = field(default_factory=Camera)
    cam_r2: Camera = field(default_factory=Camera)
    cam_b0: Camera = field(default_factory=Camera)


@dataclass
class Lidar:
    """Merged point cloud (NAVSIM ``Lidar``); the bridge never loads lidar, so this stays empty."""

    lidar_pc: np.ndarray | None = None  # (6, N) float32


@dataclass
class AgentInput:
    """Inputs of one scene for an agent: ``num_history_frames`` ego statuses / cameras / lidars (last = now)."""

    ego_statuses: list[EgoStatus]
    cameras: list[Cameras]
    lidars: list[Lidar] = field(default_factory=list)

    def to_navsim(self) -> Any:
        """The same data as ``navsim.common.dataclasses.AgentInput`` (requires navsim)."""
        nd = _navsim_dataclasses()
        statuses = [
            nd.EgoStatus(s.ego_pose, s.ego_velocity, s.ego_acceleration, s.driving_command, s.in_global_frame)
            for s in self.ego_statuses
        ]
        camera_keys = {f.name for f in fields(nd.Camera)}
        cams = [
            nd.Cameras(**{
                name: nd.Camera(**{k: v for k, v in vars(getattr(c, name)).items() if k in camera_keys})
                for name in CAMERA_FIELDS
            })
            for c in self.cameras
        ]
        lidars = [nd.Lidar(lidar_pc=l.lidar_pc) for l in (self.lidars or [Lidar() for _ in self.ego_statuses])]
        return nd.AgentInput(statuses, cams, lidars)

    @classmethod
    def from_navsim(cls, navsim_input: Any) -> "AgentInput":
        """Copy a NAVSIM ``AgentInput`` (duck-typed: any object with the same attributes works)."""
        statuses = [
            EgoStatus(
                np.asarray(s.ego_pose), np.asarray(s.ego_velocity), np.asarray(s.ego_acceleration),
                np.asarray(s.driving_command), bool(getattr(s, "in_global_frame", False)),
            )
            for s in navsim_input.ego_statuses
        ]
        camera_keys = {f.name for f in fields(Camera)}
        cams = [
            Cameras(**{
                name: Camera(**{k: v for k, v in vars(getattr(c, name)).items() if k in camera_keys})
                for name in CAMERA_FIELDS
            })
            for c in navsim_input.cameras
        ]
        lidars = [Lidar(lidar_pc=getattr(l, "lidar_pc", None)) for l in getattr(navsim_input, "lidars", [])]
        return cls(statuses, cams, lidars)


def _navsim_dataclasses() -> Any:
    try:
        from navsim.common import dataclasses as navsim_dataclasses
    except ImportError as err:
        raise ImportError("AgentInput.to_navsim() needs the navsim package (pip install navsim devkit)") from err
    return navsim_dataclasses


# --------------------------------------------------------------------------------------------------------------
# Builders


def build_ego_statuses(history: Sequence[Frame], float32_poses: bool = True) -> list[EgoStatus]:
    """Ego statuses of the history frames (last = current), bit for bit NAVSIM v1.1's.

    ``float32_poses=True`` reproduces the ego statuses of ``AgentInput.from_scene_dict_list`` (the evaluation
    path): global poses as in :func:`~navsim_bridge.logs.frame_ego_pose` (pyquaternion's yaw), made relative to
    the current one by :func:`~pdms.se2.absolute_to_relative` (``convert_absolute_to_relative_se2_array``),
    each row then ``np.array(row, dtype=np.float32)``; velocity / acceleration ``np.array(ego_dynamic_state[:2]``
    / ``[2:], dtype=np.float32)`` of the stored values. ``float32_poses=False`` gives ``Scene.get_agent_input``'s
    float64 rows of ``get_history_trajectory`` instead (same arithmetic, no cast).

    ``driving_command`` is the stored array itself, as in NAVSIM; a log that stores it as a list gets an array
    of the same values (NAVSIM would pass the list on).
    """
    global_poses = frames_ego_poses(history)  # (T, 3) float64
    local = absolute_to_relative(global_poses[-1], global_poses)  # (T, 3) float64
    statuses = []
    for index, frame in enumerate(history):
        dynamic_state = frame["ego_dynamic_state"]
        statuses.append(
            EgoStatus(
                ego_pose=np.array(local[index], dtype=np.float32) if float32_poses else local[index],
                ego_velocity=np.array(dynamic_state[:2], dtype=np.float32),
                ego_acceleration=np.array(dynamic_state[2:], dtype=np.float32),
                driving_command=np.asarray(frame["driving_command"]),
            )
        )
    return statuses


def load_camera(sensor_blobs_path: Path, cam: dict[str, Any], token: str, name: str) -> Camera:
    """Load one camera entry of a frame's ``cams`` dict (image via PIL)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(sensor_blobs_path) / cam["data_path"]
    try:
        with Image.open(path) as img:
            image = np.array(img)
    except FileNotFoundError:
        raise SensorError(f"token {token}: {name} image {path} does not exist") from None
    except (UnidentifiedImageError, OSError) as err:
        raise SensorError(f"token {token}: {name} image {path} is unreadable ({err})") from None
    return Camera(
        image=image,
        sensor2lidar_rotation=np.asarray(cam["sensor2lidar_rotation"]),
        sensor2lidar_translation=np.asarray(cam["sensor2lidar_translation"]),
        intrinsics=np.asarray(cam["cam_intrinsic"]),
        distortion=np.asarray(cam["distortion"]),
        camera_path=path,
    )


def build_cameras(
    frame: Frame, sensor_blobs_path: Path | None, camera_names: Sequence[str]
) -> Cameras:
    """Cameras of one frame with only ``camera_names`` (e.g. ``("CAM_F0",)``) loaded."""
    cams = Cameras()
    if not camera_names:
        return cams
    if sensor_blobs_path is None:
        raise SensorError(f"token {frame['token']}: cameras requested but no sensor_blobs path given")
    for name in camera_names:
        key = name.lower()
        if key not in CAMERA_FIELDS:
            raise SensorError(f"unknown camera {name!r}; expected one of {', '.join(c.upper() for c in CAMERA_FIELDS)}")
        setattr(cams, key, load_camera(sensor_blobs_path, frame["cams"][name.upper()], frame["token"], name.upper()))
    return cams


def build_agent_input(
    frames: Sequence[Frame],
    sensor_blobs_path: Path | None,
    num_history_frames: int = 4,
    camera_names: Sequence[str] = ("CAM_F0",),
    camera_frames: Sequence[int] | None = None,
    float32_poses: bool = True,
) -> AgentInput:
    """AgentInput of a scene window (only its first ``num_history_frames`` frames are read).

    ``camera_frames``: history indices whose cameras are loaded (default: the current frame only).
    """
    if len(frames) < num_history_frames:
        raise ValueError(f"scene has {len(frames)} frames, {num_history_frames} history frames needed")
    history = list(frames[:num_history_frames])
    load_at = {num_history_frames - 1} if camera_frames is None else {int(i) for i in camera_frames}
    cameras = [
        build_cameras(frame, sensor_blobs_path, camera_names if i in load_at else ())
        for i, frame in enumerate(history)
    ]
    return AgentInput(
        ego_statuses=build_ego_statuses(history, float32_poses),
        cameras=cameras,
        lidars=[Lidar() for _ in history],
    )
