"""The synthetic world: frame dicts as NAVSIM reads them, maps, splits, images, safety of the logged ego."""
from __future__ import annotations

import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import shapely
import shapely.affinity
import yaml
from PIL import Image

from navsim_bridge.logs import quaternion_yaw
from navsim_bridge.maps import CITIES, MapLayer, load_map
from navsim_bridge.synth import FrameOptions, WorldConfig, cli_synth, write_world

REQUIRED_KEYS = {
    "token", "timestamp", "log_name", "scene_token", "map_location", "roadblock_ids", "traffic_lights",
    "ego2global_translation", "ego2global_rotation", "ego_dynamic_state", "driving_command", "cams",
    "lidar_path", "anns",
}
CAMS = {"CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0"}
NAMES = {"vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object"}
EGO_LENGTH, EGO_WIDTH, REAR_TO_CENTER = 5.176, 2.297, 1.461


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    cfg = WorldConfig(n_scenes=24, seed=7, frames=FrameOptions(image_width=320, image_height=180))
    manifest = write_world(root, cfg)
    logs = {p.stem: (p, pickle.loads(p.read_bytes())) for p in sorted((root / "navsim_logs").glob("*/*.pkl"))}
    return root, manifest, logs


def _ego_box(frame) -> shapely.Polygon:
    """The ego footprint (global frame) from the logged rear-axle pose."""
    x, y = frame["ego2global_translation"][:2]
    yaw = float(quaternion_yaw(frame["ego2global_rotation"]))
    c = np.array([x, y]) + REAR_TO_CENTER * np.array([np.cos(yaw), np.sin(yaw)])
    base = shapely.box(-EGO_LENGTH / 2, -EGO_WIDTH / 2, EGO_LENGTH / 2, EGO_WIDTH / 2)
    return shapely.affinity.translate(shapely.affinity.rotate(base, yaw, origin=(0, 0), use_radians=True), c[0], c[1])


def test_layout_and_counts(world):
    root, manifest, logs = world
    assert manifest["n_logs"] == len(logs) == 4
    assert sum(manifest["scenes"].values()) >= 24
    for split in ("trainval", "test"):
        entries = list((root / "navsim_logs" / split).iterdir())
        assert entries and all(p.suffix == ".pkl" and p.is_file() for p in entries)  # L1: nothing but pickles
    assert (root / "maps" / "nuplan-maps-v1.0.json").is_file() and (root / "maps" / ".maplocks").is_dir()
    for city, info in CITIES.items():
        assert (root / "maps" / city / info.version / "map.gpkg").is_file()


def test_every_frame_has_what_navsim_reads(world):
    root, _, logs = world
    tokens = []
    for stem, (path, frames) in logs.items():
        assert isinstance(frames, list) and len(frames) >= 14
        m = load_map(root / "maps", frames[0]["map_location"])
        connectors = m.objects(MapLayer.LANE_CONNECTOR)
        stamps = np.array([f["timestamp"] for f in frames])
        assert all(isinstance(t, int) for t in stamps.tolist()) and np.all(np.diff(stamps) == 500_000)
        for f in frames:
            assert REQUIRED_KEYS <= set(f), REQUIRED_KEYS - set(f)
            assert re.fullmatch(r"[0-9a-f]{16}", f["token"])
            assert f["log_name"] == stem == path.stem
            assert f["map_location"] in CITIES
            assert f["roadblock_ids"] and all(isinstance(r, str) for r in f["roadblock_ids"])
            for rid in f["roadblock_ids"]:
                m.roadblock_or_connector(rid)  # raises for unknown ids
            assert np.asarray(f["ego2global_translation"]).shape == (3,)
            q = np.asarray(f["ego2global_rotation"])
            assert q.shape == (4,) and np.isclose(np.linalg.norm(q), 1.0)
            assert len(f["ego_dynamic_state"]) == 4
            cmd = np.asarray(f["driving_command"])
            assert cmd.shape == (4,) and cmd.sum() == 1 and cmd.dtype.kind == "i"
            for cid, red in f["traffic_lights"]:
                assert isinstance(cid, int) and isinstance(red, bool) and str(cid) in connectors
            assert set(f["cams"]) == CAMS
            for cam in f["cams"].values():
                assert isinstance(cam["data_path"], str)
                assert np.asarray(cam["sensor2lidar_rotation"]).shape == (3, 3)
                assert np.asarray(cam["sensor2lidar_translation"]).shape == (3,)
                assert np.asarray(cam["cam_intrinsic"]).shape == (3, 3)
                assert np.asarray(cam["distortion"]).shape == (5,)
            assert isinstance(f["lidar_path"], str)
            anns = f["anns"]
            n = len(anns["gt_names"])
            assert anns["gt_boxes"].shape == (n, 7) and anns["gt_velocity_3d"].shape == (n, 3)
            assert len(anns["instance_tokens"]) == len(anns["track_tokens"]) == n
            assert set(anns["gt_names"].tolist()) <= NAMES
            tokens.append(f["token"])
    assert len(tokens) == len(set(tokens)), "tokens must be unique across the world"


def test_ego_stays_on_drivable_area_and_never_overlaps(world):
    root, _, logs = world
    for stem, (_, frames) in logs.items():
        m = load_map(root / "maps", frames[0]["map_location"])
        x, y = frames[0]["ego2global_translation"][:2]
        drivable = shapely.union_all([o.polygon for layer in ("ROADBLOCK", "INTERSECTION", "CARPARK_AREA")
                                      for o in m.proximal(layer, x, y, 600.0)])
        route_lanes = [lane for rid in frames[0]["roadblock_ids"]
                       for lane in (m.lane_or_connector(i) for i in m.roadblock_or_connector(rid).interior_ids)]
        for f in frames:
            ego = _ego_box(f)
            corners = np.asarray(ego.exterior.coords)[:4]
            assert shapely.contains_xy(drivable, corners[:, 0], corners[:, 1]).all(), (stem, f["token"])
            yaw = float(quaternion_yaw(f["ego2global_rotation"]))
            ex, ey = f["ego2global_translation"][:2]
            on = [l for l in route_lanes if l.polygon.contains(shapely.Point(ex, ey))]
            assert on, (stem, f["token"], "ego rear axle on no route lane")
            dists = [np.abs(np.angle(np.exp(1j * (l.baseline_path.poses[
                np.argmin(np.hypot(*(l.baseline_path.poses[:, :2] - [ex, ey]).T)), 2] - yaw)))) for l in on]
            assert min(dists) < 0.35, (stem, f["token"], "ego heading against its lane")
            boxes = f["anns"]["gt_boxes"]
            for b in boxes:
                poly = shapely.affinity.translate(shapely.affinity.rotate(
                    shapely.box(-b[3] / 2, -b[4] / 2, b[3] / 2, b[4] / 2), b[6], origin=(0, 0), use_radians=True),
                    b[0], b[1])
                local_ego = shapely.box(REAR_TO_CENTER - EGO_LENGTH / 2, -EGO_WIDTH / 2,
                                        REAR_TO_CENTER + EGO_LENGTH / 2, EGO_WIDTH / 2)
                assert not local_ego.intersects(poly), (stem, f["token"])


def test_connectors_join_their_lanes(world):
    root, _, logs = world
    for city in {frames[0]["map_location"] for _, frames in logs.values()}:
        m = load_map(root / "maps", city)
        for c in m.objects("LANE_CONNECTOR").values():
            exit_lane = m.get_one("LANE", c.incoming_ids[0])
            entry_lane = m.get_one("LANE", c.outgoing_ids[0])
            assert np.allclose(exit_lane.baseline_path.poses[-1, :2], c.baseline_path.poses[0, :2], atol=1e-6)
            assert np.allclose(c.baseline_path.poses[-1, :2], entry_lane.baseline_path.poses[0, :2], atol=1e-6)
            assert c.intersection_id is not None and c.stop_line_ids


def test_images_exist_and_show_the_scene(world):
    root, _, logs = world
    for stem, (path, frames) in logs.items():
        split = path.parent.name
        for f in frames[::6]:
            cam = f["cams"]["CAM_F0"]
            img = np.asarray(Image.open(root / "sensor_blobs" / split / cam["data_path"]))
            assert img.shape == (180, 320, 3) and img.dtype == np.uint8
            K = np.asarray(cam["cam_intrinsic"])
            assert (K[0, 2] * 2, K[1, 2] * 2) == (320, 180)
            top, bottom = img[:40].reshape(-1, 3).mean(0), img[-40:].reshape(-1, 3).mean(0)
            assert top[2] > top[0] + 30, "sky is blue above the horizon"
            assert abs(bottom[2] - top[2]) > 20, "ground differs from sky"
            assert img.std() > 20


def test_splits_are_disjoint_and_match_the_logs(world):
    root, manifest, logs = world
    docs = {n: yaml.safe_load((root / "splits" / f"{n}.yaml").read_text()) for n in ("navtrain", "navtest")}
    assert not set(docs["navtrain"]["log_names"]) & set(docs["navtest"]["log_names"])
    for name, doc in docs.items():
        assert doc["num_history_frames"] == 4 and doc["num_future_frames"] == 10
        assert doc["frame_interval"] == 1 and doc["has_route"] is True
        folder = root / "navsim_logs" / doc["data_split"]
        assert sorted(p.stem for p in folder.glob("*.pkl")) == sorted(doc["log_names"])
        expected = [fr[k + 3]["token"] for ln in doc["log_names"] for fr in [logs[ln][1]] for k in range(len(fr) - 13)]
        assert doc["tokens"] == expected
        assert manifest["scenes"][name] == len(expected)


def test_world_is_a_function_of_the_seed(tmp_path):
    """Same seed -> byte-identical logs, also with another number of worker processes."""
    cfg = WorldConfig(n_scenes=8, seed=11, frames_per_log=16, render=False)
    a = write_world(tmp_path / "a", cfg)
    b = write_world(tmp_path / "b", WorldConfig(n_scenes=8, seed=11, frames_per_log=16, render=False, workers=2))
    assert a["logs"] == b["logs"]
    for p in sorted((tmp_path / "a" / "navsim_logs").glob("*/*.pkl")):
        assert p.read_bytes() == (tmp_path / "b" / p.relative_to(tmp_path / "a")).read_bytes()
    for city, info in CITIES.items():
        rel = Path("maps") / city / info.version / "map.gpkg"
        fa = load_map(tmp_path / "a" / "maps", city)
        fb = load_map(tmp_path / "b" / "maps", city)
        assert sorted(fa.objects("LANE")) == sorted(fb.objects("LANE")), rel
    write_world(tmp_path / "c", WorldConfig(n_scenes=8, seed=12, frames_per_log=16, render=False))
    first = lambda root: pickle.loads(next(iter(sorted((root / "navsim_logs").glob("*/*.pkl")))).read_bytes())[0]
    assert first(tmp_path / "c")["token"] != first(tmp_path / "a")["token"]


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert cli_synth(["--out", str(tmp_path / "w"), "--scenes", "4", "--image-size", "big"]) == 2
    assert "--image-size must look like 640x360" in capsys.readouterr().err
    assert cli_synth(["--out", str(tmp_path / "w"), "--scenes", "4", "--frames-per-log", "14", "--no-images"]) == 0
    assert cli_synth(["--out", str(tmp_path / "w"), "--scenes", "4", "--no-images"]) == 2
    assert "pass overwrite=True / --overwrite" in capsys.readouterr().err


def test_velocities_agree_with_the_motion(world):
    """Ego speed and box velocities match the logged displacements (NAVSIM takes both as given)."""
    _, _, logs = world
    for stem, (_, frames) in logs.items():
        xy = np.array([f["ego2global_translation"][:2] for f in frames])
        yaw = np.unwrap([float(quaternion_yaw(f["ego2global_rotation"])) for f in frames])
        v = np.array([f["ego_dynamic_state"][0] for f in frames])
        moved = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.5
        assert np.abs(moved - 0.5 * (v[1:] + v[:-1])).max() < 0.3, stem
        assert np.abs(np.diff(yaw)).max() < 0.6, stem  # smooth headings (< 1.2 rad/s)
        # boxes: global displacement of each track vs its logged velocity (rotated back to the global frame)
        for a, b, ya in zip(frames[:-1], frames[1:], yaw[:-1]):
            ia = {t: k for k, t in enumerate(a["anns"]["track_tokens"])}
            yb = float(quaternion_yaw(b["ego2global_rotation"]))
            for k, t in enumerate(b["anns"]["track_tokens"]):
                if t not in ia:
                    continue
                def glob(frame, yw, row):
                    c, s = np.cos(yw), np.sin(yw)
                    bx = frame["anns"]["gt_boxes"][row]
                    return frame["ego2global_translation"][:2] + np.array([c * bx[0] - s * bx[1], s * bx[0] + c * bx[1]])
                step = (glob(b, yb, k) - glob(a, ya, ia[t])) / 0.5
                def gvel(frame, yw, row):
                    c, s = np.cos(yw), np.sin(yw)
                    vx, vy = frame["anns"]["gt_velocity_3d"][row][:2]
                    return np.array([c * vx - s * vy, s * vx + c * vy])
                mean_v = 0.5 * (gvel(a, ya, ia[t]) + gvel(b, yb, k))
                assert np.linalg.norm(step - mean_v) < 1.0, (stem, t, step, mean_v)
