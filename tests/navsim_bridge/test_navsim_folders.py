"""NAVSIM's own metric-cache folders in the bridge: `ScoringCache` reads them lazily per token, and `pdms-eval`
(`--metric pdms|epdms --cache-dir DIR`) scores the agent against them and reproduces the official CSVs.

Fast: one or two logs of the golden world (11 tokens each), the cache pickles read only for those tokens."""
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pdms"))
from navsim_world import GOLDEN, cache_subset, log_tokens, needs_golden, split_of_logs  # noqa: E402

from navsim_bridge.cache.reader import MissingCacheError, ScoringCache  # noqa: E402
from navsim_bridge.evaluate_cli import main as cli_main  # noqa: E402
from pdms.epdms import COLUMNS as EPDMS_COLUMNS  # noqa: E402
from pdms.navsim_cache import load_scene  # noqa: E402

pytestmark = needs_golden
FILTER_LOG = "synth-0078-00003-intersection"  # the human filter sets TLC to 1 on 10 of its tokens
CORRIDOR_LOG = "synth-0078-00000-corridor"


def _official(name: str) -> pd.DataFrame:
    return pd.read_csv(GOLDEN / name, index_col=0)


def _assert_rows_match(ours: pd.DataFrame, official: pd.DataFrame, tokens) -> None:
    """Our per-token rows equal the official rows of the same tokens (1e-6; NaN where NAVSIM has NaN), and our
    last row is the mean of ours, named as NAVSIM names it."""
    assert list(ours.columns) == list(official.columns)
    body, average = ours.iloc[:-1].set_index("token"), ours.iloc[-1]
    assert sorted(body.index) == sorted(tokens)
    theirs = official.set_index("token").loc[body.index]
    assert (body["valid"] == theirs["valid"]).all()
    metrics = [c for c in body.columns if c != "valid"]
    np.testing.assert_allclose(body[metrics].to_numpy(float), theirs[metrics].to_numpy(float), atol=1e-6,
                               rtol=0)
    assert average["token"] == official.iloc[-1]["token"]
    np.testing.assert_allclose(average[metrics].to_numpy(float), body[metrics].mean().to_numpy(float), atol=1e-12)


def test_reader_opens_a_navsim_folder_lazily_per_token(tmp_path, monkeypatch):
    tokens = log_tokens("v2.2", FILTER_LOG)
    folder = cache_subset("v2.2", tokens[:4], tmp_path / "cache")
    reads = []
    import navsim_bridge.cache.reader as reader_module

    monkeypatch.setattr(reader_module, "load_navsim_scene", lambda p, t, log: reads.append(t) or load_scene(p, t, log))
    cache = ScoringCache(folder, {t: FILTER_LOG for t in tokens}, log_capacity=2)
    assert cache.is_navsim and reads == []  # the metadata only
    assert cache.available() == set(tokens[:4])
    assert cache.missing({FILTER_LOG: tokens}) == tokens[4:]
    scene = cache.scene(tokens[1])
    assert scene.v2 is not None and scene.v2.log_name == FILTER_LOG and scene.token == tokens[1]
    assert cache.scenario(tokens[1])["v2"]["log_name"] == FILTER_LOG  # interchange dict of the same scene
    assert reads == [tokens[1]]  # kept: scenario() did not read it again
    cache.scene(tokens[2]), cache.scene(tokens[3]), cache.scene(tokens[1])
    assert reads == [tokens[1], tokens[2], tokens[3], tokens[1]]  # capacity 2: the oldest went
    with pytest.raises(MissingCacheError, match=f"token {tokens[5]} has no metric cache in the NAVSIM folder"):
        cache.scene(tokens[5])


def test_pdms_eval_epdms_on_navsims_v22_folder_equals_the_official_one_stage_csv(tmp_path, capsys):
    """Constant velocity through the bridge, scored with EPDMS against the official v2.2 caches: the official
    one-stage CSV's rows (EC pairs across the three tasks the log is cut into); then a resumed run (rows cut
    from scores.csv; EC pairs old rows with new ones) writes the same file. (Worker processes only carry the
    tasks' results, frames included; checked by hand on all 88 tokens with --workers 2, docs/bridge.md.)"""
    split = split_of_logs(tmp_path, [FILTER_LOG])
    out = tmp_path / "out"
    args = ["--split", str(split), "--agent", "cv", "--data-root", str(GOLDEN / "world"), "--metric", "epdms",
            "--cache-dir", str(GOLDEN / "v2.2" / "metric_cache"), "--out", str(out), "--no-progress",
            "--batch-size", "1"]
    assert cli_main(args) == 0
    assert "EPDMS" in capsys.readouterr().out
    ours = pd.read_csv(out / "scores.csv", index_col=0)
    assert list(ours.columns) == list(EPDMS_COLUMNS)
    _assert_rows_match(ours, _official("v2.2/official_one_stage_constant_velocity.csv"),
                       log_tokens("v2.2", FILTER_LOG))
    assert ours["two_frame_extended_comfort"].isna().sum() == 1  # the log's first token has no predecessor

    full = (out / "scores.csv").read_text()
    lines = full.splitlines(keepends=True)
    (out / "scores.csv").write_text("".join(lines[:6]))  # as if killed after five tokens
    assert cli_main(args) == 0
    assert "resumed: 5 scenes" in capsys.readouterr().out
    assert (out / "scores.csv").read_text() == full


def test_pdms_eval_pdms_on_navsims_v11_folder_scores_the_tokens_it_holds(tmp_path, capsys):
    tokens = log_tokens("v1.1", CORRIDOR_LOG)
    folder = cache_subset("v1.1", tokens[:7], tmp_path / "cache")  # 4 of the split's tokens are not cached
    split = split_of_logs(tmp_path, [CORRIDOR_LOG])
    out = tmp_path / "out"
    code = cli_main(["--split", str(split), "--agent", "cv", "--data-root", str(GOLDEN / "world"), "--cache-dir",
                     str(folder), "--out", str(out), "--no-progress"])
    assert code == 0
    err = capsys.readouterr().err
    assert "4 token(s) of split 'navtest' have no metric cache" in err
    _assert_rows_match(pd.read_csv(out / "scores.csv", index_col=0), _official("v1.1/official_constant_velocity.csv"),
                       tokens[:7])
    assert sorted(p.name for p in folder.iterdir()) == ["metadata", CORRIDOR_LOG]  # nothing built into it


def test_epdms_on_a_v11_folder_is_a_one_line_error(tmp_path, capsys):
    split = split_of_logs(tmp_path, [CORRIDOR_LOG])
    code = cli_main(["--split", str(split), "--agent", "cv", "--data-root", str(GOLDEN / "world"), "--metric", "epdms",
                     "--cache-dir", str(GOLDEN / "v1.1" / "metric_cache"), "--out", str(tmp_path / "out"),
                     "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1
    assert "needs NAVSIM v2 scenes" in err and "NAVSIM v1.1 metric-cache folder" in err
    assert not (tmp_path / "out" / "scores.csv").exists()


def test_pdms_on_a_v22_folder_is_a_one_line_error(tmp_path, capsys):
    split = split_of_logs(tmp_path, [CORRIDOR_LOG])
    code = cli_main(["--split", str(split), "--agent", "cv", "--data-root", str(GOLDEN / "world"), "--cache-dir",
                     str(GOLDEN / "v2.2" / "metric_cache"), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1
    assert "PDMS (v1.1) needs NAVSIM v1.1 scenes" in err and "NAVSIM v2.2 metric-cache folder" in err
    assert not (tmp_path / "out" / "scores.csv").exists()
