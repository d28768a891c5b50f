"""Perspective camera rendering of the synthetic world (PIL polygons, painter's algorithm).

The camera is a distortion-free pinhole; its intrinsics and extrinsics are what the frame dicts store
(``cam_intrinsic``, ``sensor2lidar_rotation/translation``, with ``lidar2ego``), so a projection done with
the logged calibration lands on the rendered pixels. What a frame shows, back to front:

1. sky (gradient above the horizon) and ground (below);
2. ground polygons clipped to the view frustum on the z = 0 plane: sidewalks, car parks, asphalt,
   lane markings (white dashed lane lines, solid edges, double yellow centre line), crosswalk stripes,
   stop lines;
3. 3D boxes, far to near, each with a dark ground shadow, back faces culled and faces shaded by
   orientation: vehicles as body + glass cabin (brake lights lit when decelerating), cyclists,
   pedestrians, cones, barriers, generic objects, and the signal heads (pole, housing, one lit lamp).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from PIL import Image, ImageDraw
from shapely.geometry import Polygon

from pdms.se2 import rotate

__all__ = ["PinholeCamera", "SceneRenderer", "BoxItem", "front_camera"]

_SKY_TOP, _SKY_HORIZON, _GROUND = np.array([70, 120, 190]), np.array([190, 210, 230]), (96, 110, 82)
_LIGHT = np.array([0.4, -0.3, 0.87]) / np.linalg.norm([0.4, -0.3, 0.87])
_NEAR, _FAR = 0.8, 160.0  # m


@dataclass(frozen=True)
class PinholeCamera:
    """A camera rigidly mounted on the ego.

    width, height: image size (px); K: (3, 3) intrinsics; R_cam2ego: (3, 3) camera axes (x right,
    y down, z forward) in the ego frame; t_cam_in_ego: (3,) camera centre in the ego (rear-axle) frame, m.
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    R_cam2ego: np.ndarray
    t_cam_in_ego: np.ndarray

    def world_to_camera(self, pts: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` (z up, ground z = 0) -> camera coordinates ``(..., 3)``."""
        x, y, yaw = ego_pose
        rel = np.asarray(pts, dtype=np.float64).copy()
        rel[..., :2] = rotate(rel[..., :2] - np.array([x, y]), -yaw)
        return (rel - self.t_cam_in_ego) @ self.R_cam2ego  # = R^T (p - t) for row vectors

    def project(self, cam: np.ndarray) -> np.ndarray:
        """Camera coordinates ``(..., 3)`` with z > 0 -> pixel coordinates ``(..., 2)``."""
        uvw = cam @ self.K.T
        return uvw[..., :2] / uvw[..., 2:3]

    @property
    def hfov(self) -> float:
        return 2.0 * np.arctan(self.width / (2.0 * self.K[0, 0]))


def camera_rotation(yaw: float) -> np.ndarray:
    """Camera axes in the ego frame for a level camera looking along ``yaw`` (0 = forward)."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in ego
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ base


def front_camera(width: int, height: int, name: str = "CAM_F0", yaw: float = 0.0,
                 t_cam_in_ego: tuple[float, float, float] = (1.8, 0.0, 1.55)) -> PinholeCamera:
    """A camera with the horizontal field of view of nuPlan's CAM_F0 (1920 px at fx ≈ 1545 px, ≈ 63.7°)."""
    f = 1545.0 * width / 1920.0
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    return PinholeCamera(name, width, height, K, camera_rotation(yaw), np.array(t_cam_in_ego, dtype=np.float64))


@dataclass(frozen=True)
class BoxItem:
    """A 3D box to draw: centre x, y (m), bottom z, top z, heading, length, width, colour."""

    x: float
    y: float
    z0: float
    z1: float
    yaw: float
    length: float
    width: float
    color: tuple[int, int, int]
    shadow: bool = False


def _box_faces(b: BoxItem) -> tuple[np.ndarray, np.ndarray]:
    """(6, 4, 3) face corners (counter-clockwise seen from outside) and (6, 3) outward normals."""
    c, s = np.cos(b.yaw), np.sin(b.yaw)
    lx, ly = b.length / 2, b.width / 2
    xy = np.array([[lx, ly], [-lx, ly], [-lx, -ly], [lx, -ly]])
    xy = np.column_stack([b.x + c * xy[:, 0] - s * xy[:, 1], b.y + s * xy[:, 0] + c * xy[:, 1]])
    lo = np.column_stack([xy, np.full(4, b.z0)])
    hi = np.column_stack([xy, np.full(4, b.z1)])
    faces = np.array([
        hi[[0, 1, 2, 3]], lo[[3, 2, 1, 0]],           # top, bottom
        np.array([lo[0], lo[3], hi[3], hi[0]]),       # front (+x)
        np.array([lo[2], lo[1], hi[1], hi[2]]),       # rear (-x)
        np.array([lo[1], lo[0], hi[0], hi[1]]),       # left (+y)
        np.array([lo[3], lo[2], hi[2], hi[3]]),       # right (-y)
    ])
    normals = np.array([[0, 0, 1], [0, 0, -1], [c, s, 0], [-c, -s, 0], [-s, c, 0], [s, -c, 0]], dtype=np.float64)
    return faces, normals


def _clip(poly: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman clip of a camera-space polygon ``(N, 3)`` to the half-spaces
    ``n · p >= c`` of ``planes (P, 4)`` rows ``(n_x, n_y, n_z, c)`` (vectorised per plane)."""
    for plane in planes:
        if len(poly) == 0:
            break
        side = poly @ plane[:3] - plane[3]
        inside = side >= 0
        if inside.all():
            continue
        nxt = np.roll(np.arange(len(poly)), -1)
        cross = inside != inside[nxt]
        t = np.where(cross, side / np.where(cross, side - side[nxt], 1.0), 0.0)
        hit = poly + t[:, None] * (poly[nxt] - poly)
        pts = np.stack([poly, hit], axis=1).reshape(-1, 3)        # p_0, x_0, p_1, x_1, ...
        keep = np.stack([inside, cross], axis=1).reshape(-1)
        poly = pts[keep]
    return poly


def _view_planes(cam: "PinholeCamera", margin: float = 1.1) -> np.ndarray:
    """Near plane plus the four side planes of the (slightly enlarged) view pyramid."""
    ax = margin * max(cam.K[0, 2], cam.width - cam.K[0, 2]) / cam.K[0, 0]
    ay = margin * max(cam.K[1, 2], cam.height - cam.K[1, 2]) / cam.K[1, 1]
    return np.array([[0, 0, 1, _NEAR], [-1, 0, ax, 0], [1, 0, ax, 0], [0, -1, ay, 0], [0, 1, ay, 0]], dtype=np.float64)


class SceneRenderer:
    """Renders one layout: static ground geometry is indexed once, boxes are passed per frame."""

    def __init__(self, ground: list[tuple[Polygon, tuple[int, int, int], int]]):
        order = sorted(range(len(ground)), key=lambda i: ground[i][2])
        self._polys = [ground[i][0] for i in order]
        self._colors = [ground[i][1] for i in order]
        self._tree = shapely.STRtree(self._polys)

    def _frustum(self, cam: PinholeCamera, ego_pose: np.ndarray) -> Polygon:
        half = np.tan(cam.hfov / 2.0) * 1.05
        pts = np.array([[_NEAR, -_NEAR * half - 0.5], [_FAR, -_FAR * half], [_FAR, _FAR * half],
                        [_NEAR, _NEAR * half + 0.5]])
        # in the camera's ground frame (x forward along the optical axis), then to the world
        axis = cam.R_cam2ego[:2, 2]
        cyaw = np.arctan2(axis[1], axis[0])
        pts = rotate(pts, cyaw) + cam.t_cam_in_ego[:2]
        return Polygon(rotate(pts, ego_pose[2]) + ego_pose[:2])

    def render(self, cam: PinholeCamera, ego_pose: np.ndarray, boxes: list[BoxItem]) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 image seen from ``cam`` on the ego at ``ego_pose`` (x, y, yaw)."""
        img = Image.new("RGB", (cam.width, cam.height), _GROUND)
        horizon = int(round(cam.K[1, 2]))
        rows = np.linspace(0.0, 1.0, max(horizon, 1))[:, None]
        sky = (_SKY_TOP * (1 - rows) + _SKY_HORIZON * rows).astype(np.uint8)
        img.paste(Image.fromarray(np.repeat(sky[:, None, :], cam.width, axis=1)), (0, 0))
        draw = ImageDraw.Draw(img)
        frustum = self._frustum(cam, ego_pose)
        for i in np.sort(self._tree.query(frustum, predicate="intersects")):
            clipped = self._polys[i].intersection(frustum)
            for part in getattr(clipped, "geoms", [clipped]):
                if part.geom_type != "Polygon" or part.is_empty:
                    continue
                xy = np.asarray(part.exterior.coords)[:-1]
                self._fill(draw, cam, ego_pose, np.column_stack([xy, np.zeros(len(xy))]), self._colors[i])
        cam_pos = np.append(rotate(cam.t_cam_in_ego[:2], ego_pose[2]) + ego_pose[:2], cam.t_cam_in_ego[2])
        items = []
        for b in boxes:
            centre = np.array([b.x, b.y, 0.5 * (b.z0 + b.z1)])
            depth = self.world_depth(cam, ego_pose, centre)
            if -max(b.length, b.width) < depth < _FAR:
                items.append((depth, b))
        items.sort(key=lambda t: -t[0])
        for _, b in items:
            if b.shadow:
                faces, _ = _box_faces(BoxItem(b.x, b.y, 0.0, 0.02, b.yaw, b.length * 1.05, b.width * 1.1, (0, 0, 0)))
                self._fill(draw, cam, ego_pose, faces[0], (40, 40, 42))
            faces, normals = _box_faces(b)
            vis = []
            for f, n in zip(faces, normals):
                to_cam = cam_pos - f.mean(axis=0)
                if n @ to_cam > 0:
                    vis.append((np.linalg.norm(to_cam), f, n))
            for _, f, n in sorted(vis, key=lambda t: -t[0]):
                shade = 0.6 + 0.4 * max(0.0, float(n @ _LIGHT))
                self._fill(draw, cam, ego_pose, f, tuple(int(min(255, c * shade)) for c in b.color))
        return np.asarray(img)

    @staticmethod
    def world_depth(cam: PinholeCamera, ego_pose: np.ndarray, pt: np.ndarray) -> float:
        return float(cam.world_to_camera(pt[None], ego_pose)[0, 2])

    @staticmethod
    def _fill(draw: ImageDraw.ImageDraw, cam: PinholeCamera, ego_pose: np.ndarray, pts: np.ndarray,
              color: tuple[int, int, int]) -> None:
        c = _clip(cam.world_to_camera(pts, ego_pose), _view_planes(cam))
        if len(c) < 3:
            return
        uv = cam.project(c)
        draw.polygon([tuple(p) for p in uv.tolist()], fill=color)
