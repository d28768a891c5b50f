"""OpenScene frame dicts (one per 2 Hz key frame) and CAM_F0 images for a simulated log.

Every key NAVSIM v1.1 reads is written, with the types and frames OpenScene uses (see
``docs/synthetic-world.md``); the keys NAVSIM ignores are written too, with consistent values.
Cameras: all eight ``cams`` entries carry calibration; only the cameras in ``render_cameras`` get
image files (by default CAM_F0). ``lidar_path`` names a point cloud that is not written.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from pdms.se2 import global_to_local, principal_value, rotate

from ..geometry_utils import rotation_matrix_z, yaw_to_quaternion
from .render import BoxItem, PinholeCamera, SceneRenderer, front_camera
from .scenario import LogPlan, token_hex
from .traffic import EGO_REAR_TO_CENTER

__all__ = ["CAMERA_NAMES", "FrameOptions", "build_log_frames", "driving_command", "camera_rig"]

CAMERA_NAMES = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
_CAMERA_YAWS = {"CAM_F0": 0.0, "CAM_L0": 0.96, "CAM_L1": 1.92, "CAM_L2": 2.6, "CAM_R0": -0.96,
                "CAM_R1": -1.92, "CAM_R2": -2.6, "CAM_B0": np.pi}
LIDAR2EGO_TRANSLATION = np.array([1.45, 0.0, 1.85])  # m, lidar origin in the ego (rear-axle) frame
ANNOTATION_RADIUS = 80.0                              # m, objects farther from the ego are not annotated
_STEPS_PER_FRAME = 5                                  # 10 Hz simulation, 2 Hz key frames
_LIGHT_COLORS = {"red": (255, 40, 30), "yellow": (255, 200, 0), "green": (40, 255, 90)}


@dataclass(frozen=True)
class FrameOptions:
    image_width: int = 640                    # px (real CAM_F0: 1920)
    image_height: int = 360                   # px (real CAM_F0: 1080)
    render_cameras: tuple[str, ...] = ("CAM_F0",)
    jpeg_quality: int = 90
    base_timestamp_us: int = 1_620_000_000_000_000


def camera_rig(opts: FrameOptions) -> dict[str, PinholeCamera]:
    """The eight cameras; centres 0.35 m in front of / above the lidar for F0, around it for the others."""
    rig = {}
    for name in CAMERA_NAMES:
        yaw = _CAMERA_YAWS[name]
        offset = np.array([0.35 * np.cos(yaw), 0.35 * np.sin(yaw), -0.3])
        rig[name] = front_camera(opts.image_width, opts.image_height, name, yaw, tuple(LIDAR2EGO_TRANSLATION + offset))
    return rig


def _cam_entry(cam: PinholeCamera, data_path: str) -> dict:
    return {
        "data_path": data_path,
        "sensor2lidar_rotation": cam.R_cam2ego.copy(),           # lidar axes = ego axes
        "sensor2lidar_translation": cam.t_cam_in_ego - LIDAR2EGO_TRANSLATION,
        "cam_intrinsic": cam.K.copy(),
        "distortion": np.zeros(5),
    }


def _transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def driving_command(path, s_ego: float, lookahead: float = 20.0, threshold: float = 2.0) -> np.ndarray:
    """One-hot (left, straight, right, unknown) from the point ``lookahead`` m ahead on the route
    centerline, expressed in the frame of the ego's projection on it (OpenScene's rule)."""
    here = path.pose(s_ego)
    target = path.pose(min(s_ego + lookahead, path.length))
    y = global_to_local(target[None, :2], here)[0, 1]
    cmd = np.zeros(4, dtype=np.int64)
    cmd[0 if y >= threshold else 2 if y <= -threshold else 1] = 1
    return cmd


def _boxes(plan: LogPlan, step: int, t: float) -> list[BoxItem]:
    items = []
    for a, st in zip(plan.actors[1:], plan.states[1:, step]):
        if st[5] <= 0:
            continue
        x, y, h = st[:3]
        l, w, ht = a.size
        if a.kind == "vehicle":
            items.append(BoxItem(x, y, 0.25, 0.6 * ht, h, l, w, a.color, shadow=True))
            c = np.array([x, y]) + rotate(np.array([-0.08 * l, 0.0]), h)
            items.append(BoxItem(c[0], c[1], 0.6 * ht, ht, h, 0.55 * l, 0.9 * w, (55, 65, 80)))
            braking = st[6] < -0.8
            for side in (-1, 1):
                p = np.array([x, y]) + rotate(np.array([-l / 2 - 0.02, side * (w / 2 - 0.25)]), h)
                items.append(BoxItem(p[0], p[1], 0.5 * ht, 0.6 * ht - 0.05, h, 0.05, 0.35,
                                     (255, 30, 20) if braking else (120, 20, 20)))
        else:
            items.append(BoxItem(x, y, 0.0, ht, h, l, w, a.color, shadow=a.kind in ("bicycle", "pedestrian")))
    if plan.lights is not None:
        for xyz, yaw, group in plan.layout.signal_heads:
            state = plan.lights.state(group, t)
            items.append(BoxItem(xyz[0], xyz[1], 0.0, xyz[2] - 0.6, yaw, 0.2, 0.2, (70, 70, 70)))
            items.append(BoxItem(xyz[0], xyz[1], xyz[2] - 0.6, xyz[2] + 0.6, yaw, 0.35, 0.4, (25, 25, 25)))
            for k, name in enumerate(("red", "yellow", "green")):
                p = xyz[:2] + rotate(np.array([0.2, 0.0]), yaw)
                z = xyz[2] + 0.35 - 0.35 * k
                color = _LIGHT_COLORS[name] if state == name else (50, 50, 45)
                items.append(BoxItem(p[0], p[1], z - 0.13, z + 0.13, yaw, 0.06, 0.26, color))
    return items


def build_log_frames(plan: LogPlan, log_name: str, city: str, n_frames: int, sensor_dir: Path | None,
                     opts: FrameOptions, seed: int, log_index: int) -> list[dict]:
    """Frame dicts of one log; writes ``sensor_dir/<log>/<CAM>/<token>.jpg`` when ``sensor_dir`` is given."""
    rig = camera_rig(opts)
    renderer = SceneRenderer(plan.layout.ground) if sensor_dir is not None else None
    ego_actor, ego = plan.actors[0], plan.states[0]
    path = ego_actor.path
    tokens = [token_hex(seed, log_name, "frame", i) for i in range(n_frames)]
    yaw_rate = np.gradient(np.unwrap(ego[:, 2]), 0.1)
    speed = np.hypot(ego[:, 3], ego[:, 4])
    route = [str(r) for r in plan.route_roadblocks]
    connectors = sorted(plan.layout.light_group)
    frames = []
    for i in range(n_frames):
        k, t = i * _STEPS_PER_FRAME, i * _STEPS_PER_FRAME * 0.1
        x, y, yaw = ego[k, :3]
        pose = np.array([x, y, yaw])
        q = yaw_to_quaternion(yaw)
        vx, ax, ay = speed[k], ego[k, 6], speed[k] * yaw_rate[k]
        s_ego = float(path.project(pose[None, :2], 0.0, path.length)[0][0])
        anns = _annotations(plan, k, pose, log_name, i, seed)
        cams = {}
        for name, cam in rig.items():
            rel = f"{log_name}/{name}/{tokens[i]}.jpg"
            cams[name] = _cam_entry(cam, rel)
            if renderer is not None and name in opts.render_cameras:
                img = renderer.render(cam, pose, _boxes(plan, k, t))
                out = sensor_dir / rel
                out.parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(img).save(out, quality=opts.jpeg_quality)
        ego2global = _transform(rotation_matrix_z(yaw), np.array([x, y, 0.0]))
        lidar2ego = _transform(np.eye(3), LIDAR2EGO_TRANSLATION)
        frames.append({
            "token": tokens[i],
            "frame_idx": i,
            "timestamp": int(opts.base_timestamp_us + log_index * 3_600_000_000 + i * 500_000),
            "log_name": log_name,
            "log_token": token_hex(seed, log_name, "log"),
            "scene_name": f"{log_name}-scene-0",
            "scene_token": token_hex(seed, log_name, "scene"),
            "map_location": city,
            "roadblock_ids": list(route),
            "vehicle_name": "synthetic-pacifica",
            "can_bus": np.array([x, y, 0.0, *q, ax, ay, 0.0, vx, 0.0, 0.0, 0.0, 0.0, yaw_rate[k], 0.0, 0.0]),
            "lidar_path": f"{log_name}/MergedPointCloud/{tokens[i]}.pcd",
            "lidar2ego_translation": LIDAR2EGO_TRANSLATION.copy(),
            "lidar2ego_rotation": np.array([1.0, 0.0, 0.0, 0.0]),
            "ego2global_translation": np.array([x, y, 0.0]),
            "ego2global_rotation": q,
            "ego_dynamic_state": [float(vx), 0.0, float(ax), float(ay)],
            "traffic_lights": [(int(c), bool(plan.lights.is_red(plan.layout.light_group[c], t)))
                               for c in connectors] if plan.lights is not None else [],
            "driving_command": driving_command(path, s_ego),
            "cams": cams,
            "sample_prev": tokens[i - 1] if i > 0 else None,
            "sample_next": tokens[i + 1] if i + 1 < n_frames else None,
            "anns": anns,
            "ego2global": ego2global,
            "lidar2ego": lidar2ego,
            "lidar2global": ego2global @ lidar2ego,
        })
    return frames


def _annotations(plan: LogPlan, k: int, ego_pose: np.ndarray, log_name: str, frame: int, seed: int) -> dict:
    """Boxes of the other actors within ANNOTATION_RADIUS of the ego centre, in the ego frame."""
    centre = ego_pose[:2] + EGO_REAR_TO_CENTER * np.array([np.cos(ego_pose[2]), np.sin(ego_pose[2])])
    boxes, names, vels, inst, tracks = [], [], [], [], []
    for a, st in zip(plan.actors[1:], plan.states[1:, k]):
        if st[5] <= 0 or np.hypot(*(st[:2] - centre)) > ANNOTATION_RADIUS:
            continue
        local = global_to_local(st[None, :3], ego_pose)[0]
        l, w, h = a.size
        boxes.append([local[0], local[1], h / 2.0, l, w, h, principal_value(local[2])])
        names.append(a.kind)
        v = rotate(st[3:5], -ego_pose[2])
        vels.append([v[0], v[1], 0.0])
        inst.append(token_hex(seed, log_name, a.track, frame))
        tracks.append(a.track)
    return {
        "gt_boxes": np.array(boxes, dtype=np.float64).reshape(-1, 7),
        "gt_names": np.array(names, dtype=str) if names else np.zeros(0, dtype="<U1"),
        "gt_velocity_3d": np.array(vels, dtype=np.float64).reshape(-1, 3),
        "instance_tokens": inst,
        "track_tokens": tracks,
    }

