"""NAVSIM's own metric-cache folders, read without navsim / nuplan (pdms.navsim_cache).

Parity: the official v1.1 cache folder of shared/golden/navsim-world, scored with the v1.1 scorer, gives
the official ``pdm_score()`` of both candidates on all 88 tokens. Security: any global outside the
stand-in table is refused; paths inside the metadata never escape the folder given.
"""

from __future__ import annotations

import lzma
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from pdms import ScenarioError, load_scenarios, score_batch
from pdms.csv_io import read_trajectories
from pdms.navsim_cache import STAND_INS, MetricCacheError, cache_files, load_metric_cache, load_scene

from navsim_world import CANDIDATES, GOLDEN, needs_golden, official_scores


@pytest.fixture(scope="module")
def v11_scenes():
    return load_scenarios(GOLDEN / "v1.1" / "metric_cache")


@needs_golden
def test_v11_cache_scores_equal_official(v11_scenes):
    official = official_scores("v1.1")
    assert len(v11_scenes) == 88 and all(s.scene.v2 is None for s in v11_scenes)
    wrong = []
    for cand in CANDIDATES:
        trajectories = read_trajectories(GOLDEN / "trajectories" / f"{cand}.csv").trajectories
        results = score_batch([(s.scene, trajectories[s.token]) for s in v11_scenes])
        for s, r in zip(v11_scenes, results):
            ref = official[(s.token, cand)]
            for name in ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score"):
                if abs(getattr(r, name)[0] - ref[name]) > 1e-6:
                    wrong.append((s.token, cand, name, getattr(r, name)[0], ref[name]))
    assert not wrong, wrong[:10]


@needs_golden
def test_pickles_are_found_relative_to_the_folder(tmp_path):
    """The metadata names /datasets/navsim-exp/... paths; a copied folder still works."""
    src = GOLDEN / "v1.1" / "metric_cache"
    files = cache_files(src)
    assert len(files) == 88
    assert all(f.is_relative_to(src) for _, _, f in files)
    meta = next((src / "metadata").glob("*.csv")).read_text()
    assert "/datasets/navsim-exp/" in meta
    copy = tmp_path / "copied"
    token, log, file = files[0]
    (copy / file.relative_to(src)).parent.mkdir(parents=True)
    shutil.copy(file, copy / file.relative_to(src))
    (copy / "metadata").mkdir()
    (copy / "metadata" / "m.csv").write_text(f"file_name\n/elsewhere/x/{log}/unknown/{token}/metric_cache.pkl\n")
    scenes = load_scenarios(copy)
    assert [s.token for s in scenes] == [token]


def _write_cache(path: Path, payload: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with lzma.open(path, "wb") as fh:
        fh.write(payload)


class _Evil:
    def __reduce__(self):
        import os
        return (os.system, ("echo pwned",))


def test_foreign_globals_are_refused(tmp_path):
    file = tmp_path / "log" / "unknown" / "tok" / "metric_cache.pkl"
    _write_cache(file, pickle.dumps(_Evil()))
    with pytest.raises(MetricCacheError, match="refused"):
        load_metric_cache(file)


def test_a_mapped_class_name_in_another_module_is_refused(tmp_path):
    """Only the exact (module, name) pairs NAVSIM writes are mapped."""
    assert ("navsim.planning.metric_caching.metric_cache", "MetricCache") in STAND_INS
    payload = b"\x80\x04\x8c\x08builtins\x8c\x0bMetricCache\x93)\x81."
    file = tmp_path / "l" / "unknown" / "t" / "metric_cache.pkl"
    _write_cache(file, payload)
    with pytest.raises(MetricCacheError, match="refused"):
        load_metric_cache(file)


def test_broken_files_give_one_line_errors(tmp_path):
    file = tmp_path / "l" / "unknown" / "t" / "metric_cache.pkl"
    file.parent.mkdir(parents=True)
    file.write_bytes(b"not lzma")
    with pytest.raises(MetricCacheError, match="cannot read"):
        load_metric_cache(file)
    _write_cache(file, pickle.dumps({"a": 1}))
    with pytest.raises(MetricCacheError, match="expected a NAVSIM MetricCache"):
        load_metric_cache(file)


def test_metadata_problems_name_the_line(tmp_path):
    (tmp_path / "metadata").mkdir()
    (tmp_path / "metadata" / "m.csv").write_text("file_name\n/a/log/unknown/tok/metric_cache.pkl\n")
    with pytest.raises(ScenarioError, match=r"m.csv:2: .* does not exist"):
        load_scenarios(tmp_path)
    (tmp_path / "metadata" / "m.csv").write_text("file_name\n/a/../unknown/tok/metric_cache.pkl\n")
    with pytest.raises(ScenarioError, match="unsafe component"):
        load_scenarios(tmp_path)
    (tmp_path / "metadata" / "m.csv").write_text("path\nx\n")
    with pytest.raises(ScenarioError, match="'file_name' column"):
        load_scenarios(tmp_path)


@needs_golden
def test_observation_keeps_the_cached_polygons():
    file = next((GOLDEN / "v1.1" / "metric_cache").glob("*/unknown/*/metric_cache.pkl"))
    scene = load_scene(file)
    obs = scene.observation
    assert obs.polygons is not None and len(obs.polygons) == len(obs.tokens) > 0
    assert obs.num_frames == 51
    table = obs.table
    assert table.polygons is obs.polygons  # exact footprints, not rebuilt from poses
    # the derived poses rebuild the same boxes to far below the geometry tolerance
    from pdms.geometry import box_coords
    coords = box_coords(obs.poses[:, :2], obs.poses[:, 2], obs.sizes[:, 0] / 2, obs.sizes[:, 1] / 2)
    import shapely
    exact = shapely.get_coordinates(obs.polygons).reshape(-1, 5, 2)[:, :4]
    assert np.abs(coords[:, :4] - exact).max() < 1e-8


def _partial_copy(src: Path, dst: Path, count: int) -> Path:
    """The first ``count`` caches of ``src`` as a new folder (links), listed under another machine's paths."""
    (dst / "metadata").mkdir(parents=True)
    listed = ["file_name"]
    for token, log, file in cache_files(src)[:count]:
        target = dst / file.relative_to(src)
        target.parent.mkdir(parents=True)
        target.symlink_to(file)
        listed.append(f"/other/machine/{file.relative_to(src)}")
    (dst / "metadata" / "m.csv").write_text("\n".join(listed) + "\n")
    return dst


@needs_golden
def test_pdms_score_cli_on_a_cache_folder(tmp_path, capsys):
    """``pdms-score FOLDER`` on part of the official v1.1 folder writes the official rows; a v2.2 folder
    needs --metric epdms."""
    import pandas as pd

    from pdms.cli import main

    folder = _partial_copy(GOLDEN / "v1.1" / "metric_cache", tmp_path / "v11", 5)
    out = tmp_path / "human.csv"
    assert main([str(folder), "-t", str(GOLDEN / "trajectories" / "human.csv"), "-o", str(out), "--no-progress"]) == 0
    ours = pd.read_csv(out, index_col=0).iloc[:-1].set_index("token")
    official = pd.read_csv(GOLDEN / "v1.1" / "official_human.csv", index_col=0).set_index("token")
    assert len(ours) == 5
    metrics = [c for c in ours.columns if c != "valid"]
    assert (ours[metrics] - official.loc[ours.index, metrics]).abs().to_numpy().max() <= 1e-6
    capsys.readouterr()
    v22 = _partial_copy(GOLDEN / "v2.2" / "metric_cache", tmp_path / "v22", 2)
    code = main([str(v22), "-t", str(GOLDEN / "trajectories" / "human.csv"), "-o", str(tmp_path / "x.csv"),
                 "--no-progress"])
    assert code == 2 and "score them with --metric epdms" in capsys.readouterr().err


def test_a_cache_missing_a_field_names_it(tmp_path):
    """An allowed class with unexpected content is a one-line error naming the class and field."""
    from pdms.navsim_cache import load_scene

    module = b"navsim.planning.metric_caching.metric_cache"
    payload = (b"\x80\x04\x8c" + bytes([len(module)]) + module + b"\x8c\x0bMetricCache\x93)\x81"  # MetricCache()
               b"}\x8c\x0atrajectoryK\x01sb.")  # state {"trajectory": 1}
    file = tmp_path / "log" / "unknown" / "tok" / "metric_cache.pkl"
    _write_cache(file, payload)
    assert load_metric_cache(file).fields == {"trajectory": 1}
    with pytest.raises(MetricCacheError, match="MetricCache has no field 'ego_state'"):
        load_scene(file)
