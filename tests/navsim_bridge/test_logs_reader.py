"""OpenScene log pickles read back as NAVSIM reads them; bad logs fail with a clear error."""
import os
import pickle

import numpy as np
import pytest

from navsim_bridge.logs import (
    LogFormatError, frame_ego_pose, frame_objects_global, list_log_files, load_log, quaternion_yaw,
)
from pdms.safe_pickle import dump_portable
from pickle_digest import digest


def test_log_round_trip_and_ego_pose(tmp_path, log_factory, log_writer):
    frames = log_factory(6)
    path = log_writer(tmp_path / "logs", frames)
    loaded = load_log(path)
    assert [f["token"] for f in loaded] == [f["token"] for f in frames]
    np.testing.assert_allclose(frame_ego_pose(loaded[2]), [5.0, 0.0, 0.0])


def test_quaternion_yaw_normalises_like_pyquaternion():
    yaw = 2.5
    q = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]) * 3.0  # not unit
    assert quaternion_yaw(q) == pytest.approx(yaw)


def test_objects_to_global_rotate_by_ego_yaw(frame_factory):
    # ego at (100, 50) facing +y; object 10 m ahead (ego x) moving forward at 3 m/s
    frame = frame_factory("t0", 0, (100.0, 50.0, np.pi / 2), objects=[("car", "vehicle", 10, 0, 0.0, 4, 2, 3, 0)])
    objs = frame_objects_global(frame)
    np.testing.assert_allclose(objs.poses[0], [100.0, 60.0, np.pi / 2], atol=1e-9)
    np.testing.assert_allclose(objs.velocities[0], [0.0, 3.0], atol=1e-9)
    static = frame_factory("t1", 0, objects=[("cone", "traffic_cone", 5, 0, 0.0, 0.5, 0.5, 1, 1)])
    np.testing.assert_allclose(frame_objects_global(static).velocities[0], [0.0, 0.0])


def test_only_pkl_files_are_listed(tmp_path, log_factory, log_writer):
    log_writer(tmp_path, log_factory(3))
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "sub").mkdir()
    assert [p.name for p in list_log_files(tmp_path)] == ["log-a.pkl"]


def test_corrupt_pickle_names_the_file(tmp_path):
    bad = tmp_path / "broken.pkl"
    bad.write_bytes(b"not a pickle at all")
    with pytest.raises(LogFormatError, match="broken.pkl.*not a readable pickle"):
        load_log(bad)


class _Payload:
    """Unpickled unrestricted, runs a shell command (what a hostile "log" holds)."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


@pytest.mark.parametrize("where", ["whole file", "inside a frame"])
def test_log_with_a_code_payload_is_refused_unrun(tmp_path, frame_factory, where):
    marker = tmp_path / "pwned"
    payload = _Payload(f"touch {marker}")
    if where == "whole file":
        content = payload
    else:
        content = [frame_factory("tok", 0, log_name="evil")]
        content[0]["anns"]["instance_tokens"] = [payload]
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(content))
    with pytest.raises(LogFormatError, match=r"evil\.pkl is not a safe pickle: refuses global (os|posix)\.system") as info:
        load_log(path)
    assert "\n" not in str(info.value)
    assert not marker.exists()


def test_logs_numpy_writes_today_and_portable_logs_both_load(tmp_path, log_factory):
    frames = log_factory(4)
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "log-a.pkl").write_bytes(pickle.dumps(frames, protocol=5))
    with open(tmp_path / "log-a.pkl", "wb") as handle:
        dump_portable(frames, handle)
    for path in (tmp_path / "a" / "log-a.pkl", tmp_path / "log-a.pkl"):
        assert digest(load_log(path)) == digest(frames)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda f: f.pop("anns"), "missing key.*anns"),
        (lambda f: f.update(log_name="other"), "differs from the file name"),
        (lambda f: f.update(map_location="las_vegas"), "not a nuPlan city"),
        (lambda f: f.update(roadblock_ids=[1, 2]), "roadblock_ids must be strings"),
        (lambda f: f.update(ego_dynamic_state=[1, 2, 3]), "ego_dynamic_state"),
        (lambda f: f["cams"].pop("CAM_B0"), "cams must hold"),
        (lambda f: f.update(lidar_path=None), "lidar_path"),
        (lambda f: f["anns"]["gt_names"].__setitem__(0, "car"), "unknown object name"),
        (lambda f: f["anns"]["track_tokens"].append("x"), "annotation lengths differ"),
    ],
)
def test_bad_frames_raise(tmp_path, frame_factory, mutate, message):
    frames = [frame_factory("tok", 0, objects=[("a", "vehicle", 5, 0, 0, 4, 2, 0, 0)], log_name="log-b")]
    mutate(frames[0])
    path = tmp_path / "log-b.pkl"
    path.write_bytes(pickle.dumps(frames))
    with pytest.raises(LogFormatError, match=message):
        load_log(path)
