"""`navsim-bridge cache`: builds, resumes, parallelises, reports failures, and fails cleanly on bad input."""
import gzip
import json
import os
import pickle
import shutil
import sqlite3

import pdms
import pytest

from navsim_bridge.cache import store
from navsim_bridge.cli import main


def _run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def built(mini_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache1")
    assert main(["cache", "--split", "minitest", "--data-root", str(mini_root), "--out", str(out),
                 "--no-progress"]) == 0
    return out


def test_cache_is_readable_by_pdms_and_scores_the_human(built):
    files = sorted(p.name for p in built.iterdir())
    assert files == ["cache_format.yaml", "cache_info.yaml", "failures.tsv", "mini-log-0.jsonl.gz",
                     "mini-log-1.jsonl.gz"]
    scenarios = pdms.load_scenarios(built)
    assert len(scenarios) == 10
    assert [s.scene.token for s in scenarios[:5]] == [f"mini-log-0-{i:03d}" for i in range(3, 8)]
    for item in scenarios:
        result = pdms.score(item.scene, item.candidate[None])
        assert result.nc[0] == 1.0 and result.dac[0] == 1.0 and result.score[0] > 0.75


def test_rerun_skips_finished_tokens(built, mini_root, capsys):
    before = (built / "mini-log-0.jsonl.gz").read_bytes()
    code, out, _ = _run(capsys, "cache", "--split", "minitest", "--data-root", str(mini_root), "--out", str(built),
                        "--no-progress")
    assert code == 0 and "0 built, 10 already cached, 0 failed of 10" in out
    assert (built / "mini-log-0.jsonl.gz").read_bytes() == before


def test_partial_cache_is_completed(built, mini_root, tmp_path, capsys):
    out = tmp_path / "partial"
    shutil.copytree(built, out)
    rows = store.read_log(out / "mini-log-1.jsonl.gz")
    store.write_log(out, "mini-log-1", rows[:2])
    code, text, _ = _run(capsys, "cache", "--split", "minitest", "--data-root", str(mini_root), "--out", str(out),
                         "--no-progress")
    assert code == 0 and "3 built, 7 already cached" in text
    assert store.read_log(out / "mini-log-1.jsonl.gz") == store.read_log(built / "mini-log-1.jsonl.gz")


def test_workers_give_identical_caches(built, mini_root, tmp_path):
    out = tmp_path / "parallel"
    assert main(["cache", "--split", "minitest", "--data-root", str(mini_root), "--out", str(out), "--workers", "2",
                 "--no-progress"]) == 0
    for name in ("mini-log-0.jsonl.gz", "mini-log-1.jsonl.gz"):
        assert (out / name).read_bytes() == (built / name).read_bytes()


def test_tokens_subset_and_unknown_token(mini_root, tmp_path, capsys):
    code, _, _ = _run(capsys, "cache", "--split", "minitest", "--data-root", str(mini_root), "--out",
                      str(tmp_path / "sub"), "--tokens", "mini-log-1-004", "--no-progress")
    assert code == 0 and [s["token"] for s in store.iter_cache(tmp_path / "sub")] == ["mini-log-1-004"]
    code, _, err = _run(capsys, "cache", "--split", "minitest", "--data-root", str(mini_root), "--out",
                        str(tmp_path / "sub"), "--tokens", "nope", "--no-progress")
    assert code == 2 and err.strip() == "navsim-bridge: error: unknown token 'nope' for split minitest"


def test_metric_epdms_writes_v2_scenarios_in_a_folder_of_its_own(built, mini_root, tmp_path, capsys):
    out = tmp_path / "v2"
    code, _, _ = _run(capsys, "cache", "--split", "minitest", "--metric", "epdms", "--data-root", str(mini_root),
                      "--out", str(out), "--tokens", "mini-log-0-004", "mini-log-0-005", "--no-progress")
    assert code == 0 and store.folder_metric(out) == "epdms"
    rows = list(store.iter_cache(out))
    assert [r["format_version"] for r in rows] == [2, 2] and "red_lights" not in rows[0]
    first, second = (item.scene for item in pdms.load_scenarios(out))
    assert first.observation.num_frames == 41 and len(first.v2.red_lights) == 41
    assert first.v2.log_name == "mini-log-0" and first.v2.frame_type == "original"
    assert second.v2.start_time_s - first.v2.start_time_s == pytest.approx(0.5)
    assert first.v2.past_human.states.shape == (4, 8) and first.v2.past_human.time_us[-1] == first.ego.timestamp_us
    # a v1.1 folder is not completed with v2.2 caches, nor the other way round
    code, _, err = _run(capsys, "cache", "--split", "minitest", "--metric", "epdms", "--data-root", str(mini_root),
                        "--out", str(built), "--no-progress")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert f"scoring-cache folder {built} holds pdms caches (format version 1), not epdms caches" in err
    code, _, err = _run(capsys, "cache", "--split", "minitest", "--data-root", str(mini_root), "--out", str(out),
                        "--no-progress")
    assert code == 2 and "holds epdms caches (format version 2), not pdms caches" in err


def test_folder_metric_without_marker_and_with_a_bad_one(built, tmp_path):
    folder = tmp_path / "legacy"
    shutil.copytree(built, folder)
    (folder / store.FORMAT_FILE).unlink()
    assert store.folder_metric(folder) == "pdms"  # judged by its scenarios
    v2 = dict(store.read_log(folder / "mini-log-1.jsonl.gz")[0], format_version=2)
    store.write_log(folder, "mini-log-1", [v2])
    with pytest.raises(store.CacheStoreError, match="mixes format versions 1 and 2"):
        store.folder_metric(folder)
    (folder / store.FORMAT_FILE).write_text("metric: v9\n")
    with pytest.raises(store.CacheStoreError, match="names no known metric"):
        store.folder_metric(folder)
    assert store.folder_metric(tmp_path / "empty") is None


def _copy_root(mini_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(mini_root, root)
    return root


def test_unknown_split(mini_root, capsys):
    code, _, err = _run(capsys, "cache", "--split", "navnothing", "--data-root", str(mini_root), "--no-progress")
    assert code == 2 and "unknown split 'navnothing'" in err and len(err.strip().splitlines()) == 1


def test_missing_map(mini_root, tmp_path, capsys):
    root = _copy_root(mini_root, tmp_path)
    (root / "maps" / "nuplan-maps-v1.0.json").unlink()
    code, _, err = _run(capsys, "cache", "--split", "minitest", "--data-root", str(root), "--out", str(tmp_path / "c"),
                        "--no-progress")
    assert code == 2 and "nuplan-maps-v1.0.json" in err and len(err.strip().splitlines()) == 1


def test_missing_layer(mini_root, tmp_path, capsys):
    root = _copy_root(mini_root, tmp_path)
    gpkg = next((root / "maps" / "us-pa-pittsburgh-hazelwood").rglob("map.gpkg"))
    with sqlite3.connect(gpkg) as con:
        con.execute("DROP TABLE baseline_paths")
        con.execute("DELETE FROM gpkg_contents WHERE table_name = 'baseline_paths'")
        con.execute("DELETE FROM gpkg_geometry_columns WHERE table_name = 'baseline_paths'")
    code, _, err = _run(capsys, "cache", "--split", "minitest", "--data-root", str(root), "--out", str(tmp_path / "c"),
                        "--no-progress")
    assert code == 2 and "baseline_paths" in err and len(err.strip().splitlines()) == 1


def test_corrupt_pickle(mini_root, tmp_path, capsys):
    root = _copy_root(mini_root, tmp_path)
    (root / "navsim_logs" / "mini" / "mini-log-1.pkl").write_bytes(b"\x80\x04garbage")
    code, _, err = _run(capsys, "cache", "--split", "minitest", "--data-root", str(root), "--out", str(tmp_path / "c"),
                        "--no-progress")
    assert code == 2 and "mini-log-1.pkl is not a readable pickle" in err


class _Payload:
    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


def test_log_holding_a_code_payload_is_refused_and_not_run(mini_root, tmp_path, capsys):
    root = _copy_root(mini_root, tmp_path)
    marker = tmp_path / "pwned"
    (root / "navsim_logs" / "mini" / "mini-log-1.pkl").write_bytes(pickle.dumps(_Payload(f"touch {marker}")))
    code, _, err = _run(capsys, "cache", "--split", "minitest", "--data-root", str(root), "--out", str(tmp_path / "c"),
                        "--no-progress")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "mini-log-1.pkl is not a safe pickle: refuses global " in err and ".system" in err
    assert not marker.exists()


def test_failed_scene_is_reported_and_the_rest_built(mini_root, tmp_path, capsys):
    root = _copy_root(mini_root, tmp_path)
    path = root / "navsim_logs" / "mini" / "mini-log-1.pkl"
    frames = pickle.loads(path.read_bytes())
    frames[5]["roadblock_ids"] = ["424242"]  # current frame of token mini-log-1-005
    path.write_bytes(pickle.dumps(frames))
    out = tmp_path / "c"
    code, text, err = _run(capsys, "cache", "--split", "minitest", "--data-root", str(root), "--out", str(out),
                           "--no-progress")
    assert code == 1 and "9 built" in text and "1 scene(s) failed" in err
    rows = (out / "failures.tsv").read_text().splitlines()
    assert rows[0] == "token\tlog_name\terror"
    assert rows[1].startswith("mini-log-1-005\tmini-log-1\tRouteError: token mini-log-1-005: route roadblock 424242")
    with gzip.open(out / "mini-log-1.jsonl.gz", "rt") as fh:
        assert [json.loads(l)["token"] for l in fh] == ["mini-log-1-003", "mini-log-1-004", "mini-log-1-006",
                                                        "mini-log-1-007"]


def test_store_readers(built):
    lines = store.cached_lines(built, "mini-log-0")
    dicts = store.cached_tokens(built, "mini-log-0")
    assert list(lines) == list(dicts) == [f"mini-log-0-{i:03d}" for i in range(3, 8)]
    assert dicts["mini-log-0-004"]["token"] == "mini-log-0-004"
    assert store.read_token(built, "mini-log-1-005")["meta"]["log_name"] == "mini-log-1"
    assert store.cached_tokens(built, "no-such-log") == {}
    with pytest.raises(KeyError, match="not in the cache"):
        store.read_token(built, "nope")
