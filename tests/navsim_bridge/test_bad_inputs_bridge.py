"""Bad input and faults for `navsim-bridge` and `pdms-eval`: one test per case.

Every case ends in a one-line `<prog>: error: ...` naming the problem and a non-zero exit (never a traceback),
or, where a single scene is broken, in an invalid row whose reason says why. Commands run in-process through
`main([...])`; only the signal tests start subprocesses. The data is the small GPKG/OpenScene root of
conftest.py (`mini_root`: 2 logs, 10 scenes of split `minitest`), with its scoring caches built once.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from navsim_bridge.cache import store
from navsim_bridge.cli import main as bridge_main
from navsim_bridge.evaluate_cli import main as eval_main

SRC = Path(__file__).resolve().parents[2] / "src"
HERE = Path(__file__).resolve().parent


def _err_line(err: str, prog: str) -> str:
    """The error line; asserts there is no traceback and that the last stderr line is `<prog>: error: ...`."""
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert lines and lines[-1].startswith(f"{prog}: error: "), err
    return lines[-1]


def bridge(capsys, *args) -> str:
    code = bridge_main([str(a) for a in args])
    _, err = capsys.readouterr()
    assert code != 0
    return _err_line(err, "navsim-bridge")


def pdms_eval(capsys, *args) -> str:
    try:
        code = eval_main([str(a) for a in args] + ["--no-progress"])
    except SystemExit as exc:  # argparse: bad flag values
        code = exc.code
    _, err = capsys.readouterr()
    assert code not in (0, None)
    return _err_line(err, "pdms-eval")


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def caches(mini_root, tmp_path_factory) -> Path:
    """The scoring caches of minitest (read-only: tests that damage caches copy them)."""
    out = tmp_path_factory.mktemp("bad-input-caches")
    assert bridge_main(["cache", "--split", "minitest", "--data-root", str(mini_root), "--out", str(out),
                        "--no-progress"]) == 0
    return out


@pytest.fixture
def cache_copy(caches, tmp_path) -> Path:
    out = tmp_path / "caches"
    shutil.copytree(caches, out)
    return out


@pytest.fixture(scope="module")
def mlp_checkpoint(tmp_path_factory) -> Path:
    """An (untrained) ego-status MLP checkpoint: the format is what matters here."""
    torch = pytest.importorskip("torch")
    from diffadapter_agent.agent.baselines import EgoStatusMLPAgent

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("mlp") / "ckpt"
    EgoStatusMLPAgent(hidden_layer_dim=16).save(str(path))
    return path


@pytest.fixture
def truncated_checkpoint(mlp_checkpoint, tmp_path) -> Path:
    path = tmp_path / "truncated"
    shutil.copytree(mlp_checkpoint, path)
    model = path / "model.safetensors"
    model.write_bytes(model.read_bytes()[:100])
    return path


def eval_args(mini_root, cache_dir, out, *extra) -> list:
    return [str(a) for a in ("--split", "minitest", "--data-root", mini_root, "--cache-dir", cache_dir, "--out", out,
                             *extra)]


def first_log_cache(cache_dir: Path) -> Path:
    return sorted(cache_dir.glob("*.jsonl.gz"))[0]


def edit_first_scenario(cache_dir: Path, edit) -> str:
    """Apply `edit` to the first scenario of the first log's cache file; returns its token."""
    path = first_log_cache(cache_dir)
    scenarios = store.read_log(path)
    edit(scenarios[0])
    store.write_log(cache_dir, path.name[: -len(store.SUFFIX)], scenarios)
    return scenarios[0]["token"]


# ------------------------------------------------------------------------------------------------ data root


def test_cache_missing_data_root(capsys, tmp_path):
    line = bridge(capsys, "cache", "--split", "minitest", "--data-root", tmp_path / "nope")
    assert "data root" in line and "does not exist" in line and "unknown split" not in line


def test_eval_missing_data_root(capsys, tmp_path):
    line = pdms_eval(capsys, "--split", "navtest", "--data-root", tmp_path / "nope", "--out", tmp_path / "o")
    assert f"data root {tmp_path / 'nope'} does not exist" in line


def test_eval_data_root_is_a_file(capsys, tmp_path):
    (tmp_path / "root").write_text("x")
    line = pdms_eval(capsys, "--data-root", tmp_path / "root", "--out", tmp_path / "o")
    assert "is not a directory" in line


# ------------------------------------------------------------------------------------------------ logs folder


def test_cache_empty_log_folder_is_an_error(capsys, tmp_path):
    (tmp_path / "navsim_logs" / "mini").mkdir(parents=True)
    (tmp_path / "maps").mkdir()
    (tmp_path / "splits").mkdir()
    (tmp_path / "splits" / "minitest.yaml").write_text("data_split: mini\n")
    line = bridge(capsys, "cache", "--split", "minitest", "--data-root", tmp_path, "--out", tmp_path / "c")
    assert "selects no scenes" in line and "0 log file(s)" in line


def test_cache_missing_log_folder(capsys, mini_root, tmp_path):
    split = tmp_path / "other.yaml"
    split.write_text("data_split: nosuchfolder\n")
    line = bridge(capsys, "cache", "--split", split, "--data-root", mini_root, "--out", tmp_path / "c")
    assert "nosuchfolder" in line and "does not exist" in line


def test_eval_truncated_log_pickle(capsys, mini_root, caches, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(mini_root, root)
    log = sorted((root / "navsim_logs" / "mini").glob("*.pkl"))[0]
    log.write_bytes(log.read_bytes()[:100])
    line = pdms_eval(capsys, *eval_args(root, caches, tmp_path / "o", "--agent", "cv"))
    assert f"log {log} is not a readable pickle" in line


# ------------------------------------------------------------------------------------------------ maps


def test_eval_building_caches_without_maps(capsys, mini_root, tmp_path):
    (tmp_path / "maps").mkdir()
    line = pdms_eval(capsys, *eval_args(mini_root, tmp_path / "caches", tmp_path / "o", "--agent", "cv",
                                        "--maps-root", tmp_path / "maps"))
    assert "nuplan-maps-v1.0.json" in line


# ------------------------------------------------------------------------------------------------ split YAML


@pytest.mark.parametrize("text, expected", [
    ("data_split: mini\nlog_name: [mini-log-0]\n", "unknown key(s) ['log_name'] (did you mean 'log_name' -> 'log_names'"),
    ("data_split: mini\nscene_filter:\n  log_name: [mini-log-0]\n", "unknown scene-filter field(s) ['log_name']"),
    ("data_split: mini\nlog_names: [mini-log-0, mini-log-7]\n", "1 log(s) named by the split are not in"),
    ("data_split: mini\nscene_filter:\n  frame_interval: 1\n  tokens: [mini-log-0-003, nosuch-token]\n",
     "1 token(s) named by the split are not scenes"),
    ("data_split: mini\nscene_filter: [1, 2\n", "is not valid YAML"),
    ("- data_split\n", "must hold a mapping"),
    ("scene_filter: {}\n", "missing 'data_split'"),
], ids=["misspelt-top-level-key", "misspelt-filter-field", "unknown-log", "unknown-token", "invalid-yaml",
        "not-a-mapping", "no-data-split"])
def test_cache_bad_split_yaml(capsys, mini_root, tmp_path, text, expected):
    split = tmp_path / "bad.yaml"
    split.write_text(text)
    line = bridge(capsys, "cache", "--split", split, "--data-root", mini_root, "--out", tmp_path / "c")
    assert expected in line


def test_eval_split_yaml_with_unknown_token(capsys, mini_root, caches, tmp_path):
    split = tmp_path / "bad.yaml"
    split.write_text("data_split: mini\nscene_filter:\n  frame_interval: 1\n  tokens: [nosuch-token]\n")
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--split", split))
    assert "nosuch-token" in line


def test_missing_split_file(capsys, mini_root, tmp_path):
    line = bridge(capsys, "cache", "--split", tmp_path / "nope.yaml", "--data-root", mini_root)
    assert "nope.yaml does not exist" in line


# ------------------------------------------------------------------------------------------------ cache CLI flags


def test_cache_out_is_a_file(capsys, mini_root, tmp_path):
    (tmp_path / "file").write_text("x")
    line = bridge(capsys, "cache", "--split", "minitest", "--data-root", mini_root, "--out", tmp_path / "file")
    assert "is not a directory" in line


def test_cache_zero_workers(capsys, mini_root, tmp_path):
    line = bridge(capsys, "cache", "--split", "minitest", "--data-root", mini_root, "--workers", "0")
    assert "--workers must be >= 1" in line


def test_cache_missing_maps_root(capsys, mini_root, tmp_path):
    line = bridge(capsys, "cache", "--split", "minitest", "--data-root", mini_root, "--maps-root", tmp_path / "m",
                  "--out", tmp_path / "c")
    assert "maps root" in line and "is not a directory" in line


# ------------------------------------------------------------------------------------------------ scoring caches


def test_store_reports_corrupt_deflate_stream(cache_copy):
    path = first_log_cache(cache_copy)
    data = bytearray(path.read_bytes())
    data[10:40] = b"\xff" * 30  # valid gzip header, broken deflate stream -> zlib.error
    path.write_bytes(bytes(data))
    with pytest.raises(store.CacheStoreError, match="is corrupt"):
        store.read_log(path)
    with pytest.raises(store.CacheStoreError, match="is corrupt"):
        store.read_log_lines(path)


def test_eval_corrupt_deflate_stream_with_no_build(capsys, mini_root, cache_copy, tmp_path):
    path = first_log_cache(cache_copy)
    data = bytearray(path.read_bytes())
    data[10:40] = b"\xff" * 30
    path.write_bytes(bytes(data))
    line = pdms_eval(capsys, *eval_args(mini_root, cache_copy, tmp_path / "o", "--no-build-caches"))
    assert f"cache file {path} is corrupt" in line and "missing" not in line


def test_eval_truncated_cache_with_no_build_is_not_missing(capsys, mini_root, cache_copy, tmp_path):
    path = first_log_cache(cache_copy)
    path.write_bytes(path.read_bytes()[:200])
    line = pdms_eval(capsys, *eval_args(mini_root, cache_copy, tmp_path / "o", "--no-build-caches"))
    assert f"cache file {path} is corrupt" in line and "missing" not in line


def test_eval_cache_file_that_is_a_directory(capsys, mini_root, cache_copy, tmp_path):
    path = first_log_cache(cache_copy)
    path.unlink()
    path.mkdir()
    line = pdms_eval(capsys, *eval_args(mini_root, cache_copy, tmp_path / "o", "--no-build-caches"))
    assert "is a directory, not a file" in line


def test_eval_cache_dir_that_is_a_file(capsys, mini_root, tmp_path):
    (tmp_path / "caches").write_text("x")
    line = pdms_eval(capsys, *eval_args(mini_root, tmp_path / "caches", tmp_path / "o", "--no-build-caches"))
    assert "is not a directory" in line


def test_eval_missing_caches_with_no_build(capsys, mini_root, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, tmp_path / "empty", tmp_path / "o", "--no-build-caches"))
    assert "scoring caches missing" in line and "navsim-bridge cache" in line


def test_eval_corrupt_cache_is_rebuilt_when_building(capsys, mini_root, cache_copy, tmp_path):
    path = first_log_cache(cache_copy)
    path.write_bytes(b"\x1f\x8b\x08\x00garbage")
    assert eval_main(eval_args(mini_root, cache_copy, tmp_path / "o", "--agent", "cv", "--no-progress")) == 0
    frame = pd.read_csv(tmp_path / "o" / "scores.csv", index_col=0)
    assert len(frame) == 11 and frame.iloc[:-1]["valid"].all()


def _read_invalid(out: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    scores = pd.read_csv(out / "scores.csv", index_col=0)
    failures = pd.read_csv(out / "failures.csv")
    return scores, failures


def test_eval_empty_map_is_an_invalid_row_with_reason(capsys, mini_root, cache_copy, tmp_path):
    token = edit_first_scenario(cache_copy, lambda s: s.__setitem__("map", []))
    assert eval_main(eval_args(mini_root, cache_copy, tmp_path / "o", "--agent", "cv", "--no-build-caches",
                               "--no-progress")) == 0
    scores, failures = _read_invalid(tmp_path / "o")
    row = scores[scores["token"] == token].iloc[0]
    assert not row["valid"] and np.isnan(row["score"])
    assert scores[scores["token"] != token].iloc[:-1]["valid"].all()
    assert list(failures["token"]) == [token] and "the map is empty" in failures["error"][0]


def test_eval_ego_far_from_its_map_is_an_invalid_row_with_reason(capsys, mini_root, cache_copy, tmp_path):
    def move(scenario):  # as if the log were written in km while the map is in m (or another UTM zone)
        scenario["ego"]["rear_axle"][0] -= 3_000_000.0

    token = edit_first_scenario(cache_copy, move)
    assert eval_main(eval_args(mini_root, cache_copy, tmp_path / "o", "--agent", "cv", "--no-build-caches",
                               "--no-progress")) == 0
    scores, failures = _read_invalid(tmp_path / "o")
    assert not scores[scores["token"] == token].iloc[0]["valid"]
    assert list(failures["token"]) == [token]
    assert "3000 km from the nearest map polygon" in failures["error"][0]


# ------------------------------------------------------------------------------------------------ agents


@pytest.mark.parametrize("agent, expected", [
    ("json:dumps", "json:dumps is not an agent class but a function"),
    ("os:sep", "os:sep is not an agent class but a str"),
    ("collections:OrderedDict", "is not an agent: class OrderedDict has no initialize, get_sensor_config"),
    ("json:nosuch", "module 'json' has no attribute 'nosuch'"),
    ("nosuch_module_xyz:Agent", "cannot import agent module 'nosuch_module_xyz'"),
], ids=["function", "constant", "class-without-agent-methods", "missing-attribute", "missing-module"])
def test_eval_agent_that_is_not_an_agent(capsys, mini_root, caches, tmp_path, agent, expected):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", agent))
    assert expected in line


def test_eval_agent_arg_invalid_yaml(capsys, mini_root, caches, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent-arg", "hidden_layer_dim=[1,"))
    assert "argument --agent-arg: hidden_layer_dim: the value '[1,' is not valid YAML" in line


def test_eval_agent_arg_without_equals(capsys, mini_root, caches, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent-arg", "hidden"))
    assert "must look like KEY=VALUE" in line


def test_eval_agent_arg_of_the_wrong_type_names_the_argument(capsys, mini_root, caches, mlp_checkpoint, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "ego_status_mlp",
                                        "--checkpoint", mlp_checkpoint, "--agent-arg", "hidden_layer_dim=abc"))
    assert "argument hidden_layer_dim='abc' must be of type int" in line and "invalid literal" not in line


def test_eval_float_agent_arg_accepts_yaml_exponent_strings(mlp_checkpoint):
    from navsim_bridge.agent_registry import AgentSpec

    spec = AgentSpec.from_name("ego_status_mlp", checkpoint=str(mlp_checkpoint), lr="1e-4", hidden_layer_dim=16)
    assert spec.kwargs["lr"] == 1e-4


def test_eval_unknown_agent_arg(capsys, mini_root, caches, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv",
                                        "--agent-arg", "speed=3"))
    assert "has no argument(s) speed" in line


@pytest.mark.parametrize("agent", ["ego_status_mlp", "diffadapter"])
def test_eval_trained_agent_without_checkpoint_fails_up_front(capsys, mini_root, caches, tmp_path, agent):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", agent))
    assert "needs trained weights: pass --checkpoint" in line
    assert not (tmp_path / "o").exists()  # nothing started


def test_eval_unknown_device(capsys, mini_root, caches, mlp_checkpoint, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "ego_status_mlp",
                                        "--checkpoint", mlp_checkpoint, "--agent-arg", "hidden_layer_dim=16",
                                        "--device", "bogus"))
    assert "unknown device 'bogus'" in line


def test_eval_cuda_device_without_cuda(capsys, mini_root, caches, mlp_checkpoint, tmp_path, monkeypatch):
    torch = pytest.importorskip("torch")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "ego_status_mlp",
                                        "--checkpoint", mlp_checkpoint, "--agent-arg", "hidden_layer_dim=16",
                                        "--device", "cuda"))
    assert "device 'cuda' requested but CUDA is not available" in line


# ------------------------------------------------------------------------------------------------ checkpoints


def test_eval_truncated_checkpoint(capsys, mini_root, caches, truncated_checkpoint, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "ego_status_mlp",
                                        "--checkpoint", truncated_checkpoint, "--agent-arg", "hidden_layer_dim=16"))
    assert "model.safetensors is not a readable safetensors file" in line


@pytest.mark.slow
def test_eval_truncated_checkpoint_with_two_workers(capsys, mini_root, caches, truncated_checkpoint, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "ego_status_mlp",
                                        "--checkpoint", truncated_checkpoint, "--agent-arg", "hidden_layer_dim=16",
                                        "--workers", "2"))
    assert "model.safetensors is not a readable safetensors file" in line and "BrokenProcessPool" not in line


def test_eval_missing_checkpoint(capsys, mini_root, caches, tmp_path):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "ego_status_mlp",
                                        "--checkpoint", tmp_path / "nope"))
    assert "checkpoint not found" in line


# ------------------------------------------------------------------------------------------------ output folder


def test_eval_out_is_a_file(capsys, mini_root, caches, tmp_path):
    (tmp_path / "o").write_text("x")
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv"))
    assert f"--out {tmp_path / 'o'} exists and is not a directory" in line


def test_eval_out_of_another_run(capsys, mini_root, caches, tmp_path):
    assert eval_main(eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv", "--max-scenes", "2",
                               "--no-progress")) == 0
    capsys.readouterr()
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "log_replay"))
    assert "holds results of another run" in line


def test_eval_corrupt_run_file(capsys, mini_root, caches, tmp_path):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "run.json").write_text("{")
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv"))
    assert "run.json is corrupt" in line


@pytest.mark.parametrize("flag, value, expected", [
    ("--workers", "0", "workers must be >= 1"),
    ("--batch-size", "0", "batch_size must be >= 1"),
    ("--max-scenes", "0", "max_scenes must be >= 1"),
    ("--plots", "-1", "plots must be >= 0"),
    ("--ray-timeout", "0", "ray timeout must be a positive number"),
])
def test_eval_bad_numbers(capsys, mini_root, caches, tmp_path, flag, value, expected):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv", flag, value))
    assert expected in line


# ------------------------------------------------------------------------------------------------ resume CSVs


@pytest.fixture
def finished_run(mini_root, caches, tmp_path, capsys) -> Path:
    out = tmp_path / "run"
    assert eval_main(eval_args(mini_root, caches, out, "--agent", "cv", "--no-progress")) == 0
    capsys.readouterr()
    return out


def _scores(out: Path) -> pd.DataFrame:
    frame = pd.read_csv(out / "scores.csv", index_col=0)
    return frame[frame["token"] != "average"]


def test_resume_torn_scores_csv_rescores_the_torn_row(mini_root, caches, finished_run, capsys):
    before = _scores(finished_run)
    text = (finished_run / "scores.csv").read_text().splitlines()
    (finished_run / "scores.csv").write_text("\n".join(text[:5]) + "\n" + text[5][: len(text[5]) // 2])
    assert eval_main(eval_args(mini_root, caches, finished_run, "--agent", "cv", "--no-progress")) == 0
    out, err = capsys.readouterr()
    assert "resumed: 4 scenes were already scored" in out and "scored again" in err
    after = _scores(finished_run)
    assert after["valid"].all() and not after.isna().any().any() and after["token"].is_unique
    pd.testing.assert_frame_equal(after.reset_index(drop=True), before.reset_index(drop=True))


def test_resume_row_cut_short_inside_the_file_is_an_error(capsys, mini_root, caches, finished_run):
    """A row cut mid-way with its newline kept is not a torn last line: pdms' strict result reader refuses the
    file (a clear error naming the line) rather than reading NaN metrics into a valid row."""
    lines = (finished_run / "scores.csv").read_text().splitlines()
    lines[3] = ",".join(lines[3].split(",")[:5])
    (finished_run / "scores.csv").write_text("\n".join(lines) + "\n")
    line = pdms_eval(capsys, *eval_args(mini_root, caches, finished_run, "--agent", "cv"))
    assert "cannot resume from" in line and "line 4" in line and "delete" in line


def test_resume_row_without_its_trajectory_is_rescored(mini_root, caches, finished_run, capsys):
    trajs = pd.read_csv(finished_run / "trajectories.csv")
    dropped = trajs["token"].iloc[0]
    trajs[trajs["token"] != dropped].to_csv(finished_run / "trajectories.csv", index=False)
    assert eval_main(eval_args(mini_root, caches, finished_run, "--agent", "cv", "--no-progress")) == 0
    assert "resumed: 9 scenes" in capsys.readouterr().out
    trajs = pd.read_csv(finished_run / "trajectories.csv")
    assert (trajs.groupby("token").size() == 8).all() and trajs["token"].nunique() == 10


def test_resume_from_a_file_that_is_not_a_result_csv(capsys, mini_root, caches, finished_run):
    (finished_run / "scores.csv").write_text("a,b\n1,2\n")
    line = pdms_eval(capsys, *eval_args(mini_root, caches, finished_run, "--agent", "cv"))
    assert "cannot resume from" in line and "not a result CSV" in line


# ------------------------------------------------------------------------------------------------ Ray


@pytest.fixture
def fake_ray(monkeypatch):
    """A stand-in `ray` module (ray is not installed in the test environment): records `init` calls."""
    calls = []
    ray = types.ModuleType("ray")
    ray.init = lambda **kwargs: calls.append(kwargs)
    ray.shutdown = lambda: None
    ray.cluster_resources = lambda: {"CPU": 1}
    util = types.ModuleType("ray.util")
    util.ActorPool = object
    ray.util = util
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.setitem(sys.modules, "ray.util", util)
    return calls


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_refused_address_fails_fast(capsys, mini_root, caches, tmp_path, fake_ray):
    port = _closed_port()
    start = time.monotonic()
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv",
                                        "--ray", f"127.0.0.1:{port}"))
    assert f"cannot reach the Ray cluster at '127.0.0.1:{port}'" in line
    assert time.monotonic() - start < 30 and fake_ray == []  # ray.init never called


def test_ray_silent_address_times_out(capsys, mini_root, caches, tmp_path, fake_ray):
    """A head that never answers the TCP handshake (full accept queue): the connect timeout ends the wait."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(0)
    port = server.getsockname()[1]
    fillers = []
    try:
        for _ in range(8):  # fill the accept queue; later handshakes are dropped
            c = socket.socket()
            c.setblocking(False)
            c.connect_ex(("127.0.0.1", port))
            fillers.append(c)
        time.sleep(0.2)
        start = time.monotonic()
        line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv",
                                            "--ray", f"ray://127.0.0.1:{port}", "--ray-timeout", "1.5"))
        elapsed = time.monotonic() - start
    finally:
        for c in fillers:
            c.close()
        server.close()
    assert "no answer within 1.5 s" in line and elapsed < 30 and fake_ray == []


def test_ray_address_with_a_bad_port(capsys, mini_root, caches, tmp_path, fake_ray):
    line = pdms_eval(capsys, *eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv", "--ray", "head:abc"))
    assert "the port 'abc' is not a number" in line


def test_ray_reachable_address_is_passed_to_ray_init(mini_root, caches, tmp_path, fake_ray, capsys):
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    port = server.getsockname()[1]
    try:  # the fake ray has no actors: the run stops after init, which is what is checked
        eval_main(eval_args(mini_root, caches, tmp_path / "o", "--agent", "cv", "--ray", f"127.0.0.1:{port}",
                            "--no-progress"))
    except Exception:  # noqa: BLE001 - the fake cannot run tasks
        pass
    finally:
        server.close()
    assert fake_ray and fake_ray[0]["address"] == f"127.0.0.1:{port}"


# ------------------------------------------------------------------------------------------------ signals


class CountingAgent:
    """Constant velocity (numpy only: subprocesses stay light) that appends one line per scene to
    $COUNTING_AGENT_LOG and first sleeps $COUNTING_AGENT_SLEEP seconds."""

    requires_scene = False

    def initialize(self):
        pass

    def get_sensor_config(self):
        return types.SimpleNamespace()  # no cameras

    def compute_trajectories(self, agent_inputs, scenes=None):
        time.sleep(float(os.environ.get("COUNTING_AGENT_SLEEP", "0")))
        with open(os.environ["COUNTING_AGENT_LOG"], "a") as handle:
            handle.write("x\n" * len(agent_inputs))
            handle.flush()
            os.fsync(handle.fileno())
        speed = np.array([np.hypot(*np.asarray(a.ego_statuses[-1].ego_velocity)[:2]) for a in agent_inputs])
        poses = np.zeros((len(agent_inputs), 8, 3))
        poses[:, :, 0] = speed[:, None] * 0.5 * np.arange(1, 9)[None, :]
        return poses


KILLER = textwrap.dedent("""
    import os, signal, sys
    import navsim_bridge.evaluate as ev
    import pdms.resume as resume

    where, cache_dir, data_root, out = sys.argv[1:5]

    def killing(module, name):
        real = getattr(module, name)
        def wrapper(*args, **kwargs):
            real(*args, **kwargs)
            os.kill(os.getpid(), signal.SIGKILL)  # right after this file is written
        setattr(module, name, wrapper)

    if where == "scores":
        killing(resume, "write_results_csv")
    elif where == "trajectories":
        killing(ev, "write_trajectories")
    ev.evaluate(ev.EvalConfig(split="minitest", agent="test_bad_inputs_bridge:CountingAgent", data_root=data_root,
                              cache_dir=cache_dir, out=out, build_missing_caches=False, batch_size=1,
                              flush_interval_s=0.0, progress=False))
""")


def _subprocess_env(log: Path, sleep: float = 0.0) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(SRC), str(HERE), env.get("PYTHONPATH", "")])
    env["COUNTING_AGENT_LOG"] = str(log)
    env["COUNTING_AGENT_SLEEP"] = str(sleep)
    return env


def _calls(log: Path) -> int:
    return len(log.read_text().splitlines()) if log.exists() else 0


@pytest.mark.slow
@pytest.mark.parametrize("where", ["scores", "trajectories"])
def test_sigkill_between_result_files_resumes_exactly(mini_root, cache_copy, tmp_path, where):
    """Killed right after scores.csv (or right after the side files, before scores.csv) was first written:
    the resume scores only what is not finished, and every file ends with each token exactly once."""
    bad = edit_first_scenario(cache_copy, lambda s: s.__setitem__("map", []))  # one failure row as well
    out, log = tmp_path / "out", tmp_path / "calls.txt"
    env = _subprocess_env(log)
    run = subprocess.run([sys.executable, "-c", KILLER, where, str(cache_copy), str(mini_root), str(out)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == -signal.SIGKILL, run.stderr
    first_calls = _calls(log)
    finished = set(_scores(out)["token"]) if (out / "scores.csv").exists() else set()
    assert (where == "scores") == bool(finished)
    run = subprocess.run([sys.executable, "-c", KILLER, "none", str(cache_copy), str(mini_root), str(out)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    scores = _scores(out)
    assert len(scores) == 10 and scores["token"].is_unique
    agent_tokens = 10 - 1  # the broken-map scene never reaches the agent
    assert _calls(log) - first_calls == agent_tokens - len(finished - {bad})  # no finished scene is re-run
    trajs = pd.read_csv(out / "trajectories.csv")
    assert set(trajs["token"]) == set(scores["token"][scores["valid"]]) and (trajs.groupby("token").size() == 8).all()
    failures = pd.read_csv(out / "failures.csv")
    assert list(failures["token"]) == [bad]


def _descendants(pid: int) -> set[int]:
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                children = (task / "children").read_text().split()
            except OSError:
                continue
            for child in map(int, children):
                if child not in found:
                    found.add(child)
                    todo.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_sigkill_of_the_parent_ends_its_workers(mini_root, caches, tmp_path):
    log = tmp_path / "calls.txt"
    env = _subprocess_env(log, sleep=2.0)
    cmd = [sys.executable, "-m", "navsim_bridge.evaluate_cli", "--split", "minitest", "--data-root", str(mini_root),
           "--cache-dir", str(caches), "--out", str(tmp_path / "o"), "--no-build-caches", "--no-progress",
           "--agent", "test_bad_inputs_bridge:CountingAgent", "--workers", "2", "--batch-size", "1"]
    parent = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 240
        while _calls(log) < 2 and time.monotonic() < deadline:  # both workers are inside the agent
            time.sleep(0.2)
        assert _calls(log) >= 2, "workers never started"
        workers = _descendants(parent.pid)
        assert len(workers) >= 2
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 15
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not [p for p in workers if _alive(p)]
    finally:  # clean up whatever this test started and left running
        if parent.poll() is None:
            workers |= _descendants(parent.pid)
            parent.kill()
        for p in workers:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
