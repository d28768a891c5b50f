"""NAVSIM v2.2's extended score (pdms.epdms) against the official one-stage EPDMS of navsim-world.

Every sub-score, before and after the human filter, the filter's own details, the PDM-Closed reference's
sub-scores, raw progress, EC pairing and the final EPDMS equal the official ones (<= 1e-6) on the 88 tokens
for log replay and constant velocity, read from the official v2.2 metric-cache folder.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from pdms import EPDMSConfig, ScenarioError, load_scenarios, scene_from_dict, scene_to_dict, score_epdms
from pdms.cli import main
from pdms.csv_io import read_trajectories
from pdms.epdms import (AVERAGE_TOKEN, COLUMNS, METRICS, add_extended_comfort, predecessors, score_epdms_batch)

from navsim_world import CANDIDATES, GOLDEN, needs_golden, official_scores

pytestmark = needs_golden
TOL = 1e-6


@pytest.fixture(scope="module")
def scenes():
    return load_scenarios(GOLDEN / "v2.2" / "metric_cache")


@pytest.fixture(scope="module")
def trajectories():
    return {c: read_trajectories(GOLDEN / "trajectories" / f"{c}.csv").trajectories for c in CANDIDATES}


@pytest.fixture(scope="module")
def results(scenes, trajectories):
    return {c: score_epdms_batch([(s.scene, trajectories[c][s.token]) for s in scenes]) for c in CANDIDATES}


def _same(got, expected) -> bool:
    if expected is None:
        return got is None or (isinstance(got, float) and math.isnan(got))
    return abs(float(got) - float(expected)) <= TOL


@pytest.mark.parametrize("candidate", CANDIDATES)
def test_every_subscore_equals_official(scenes, results, candidate):
    official = official_scores("v2.2")
    assert len(scenes) == 88 and all(s.scene.v2 is not None for s in scenes)
    wrong = []
    for s, r in zip(scenes, results[candidate]):
        ref = official[(s.token, candidate)]
        got = {m: getattr(r, m)[0] for m in (*METRICS, "ec")} | {"epdms": r.score[0]}
        for name, value in got.items():
            if not _same(value, ref[name]):
                wrong.append((s.token, name, value, ref[name]))
        checks = [("raw_" + m, r.raw[m][0], ref["raw"][m]) for m in METRICS]
        checks += [("ref_" + m, r.reference[m][0], ref["reference_pdm_closed"][m]) for m in METRICS]
        checks += [("pdm_score_scorer", r.pdm_score_scorer[0], ref["pdm_score_scorer"]),
                   ("multiplicative", r.multiplicative_metrics_prod[0], ref["multiplicative_metrics_prod"]),
                   ("weighted_average", r.weighted_average[0], ref["weighted_average"]),
                   ("progress_ref", r.progress_raw[0], ref["progress_raw_m"]["pdm_closed"]),
                   ("progress_cand", r.progress_raw[1], ref["progress_raw_m"]["candidate"])]
        checks += [("w_" + k, r.weights_used[0][i], ref["weights_used"][k])
                   for i, k in enumerate(("ep", "ttc", "lk", "hc", "ec"))]
        collision = None if np.isinf(r.collision_step[0]) else r.collision_step[0] * 0.1
        ttc = None if np.isinf(r.ttc_step[0]) else r.ttc_step[0] * 0.1
        checks += [("t_collision", collision, ref["time_to_at_fault_collision_s"]),
                   ("t_ttc", ttc, ref["time_to_ttc_infraction_s"])]
        wrong += [(s.token, *c) for c in checks if not _same(c[1], c[2])]
        if r.ec_previous_token != ref["ec_previous_token"]:
            wrong.append((s.token, "ec_previous_token", r.ec_previous_token, ref["ec_previous_token"]))
        if ref["ec_terms"] is not None:
            for i, term in enumerate(("acceleration", "jerk", "yaw_rate", "yaw_accel")):
                if not _same(r.ec_rms[0][i], ref["ec_terms"][term]["rms"]):
                    wrong.append((s.token, "ec_rms_" + term, r.ec_rms[0][i], ref["ec_terms"][term]["rms"]))
        if list(r.hc_terms[0]) != list(ref["hc_terms"].values()):
            wrong.append((s.token, "hc_terms", r.hc_terms[0], ref["hc_terms"]))
        flt = ref["human_filter"]
        if flt["applied"] != (r.human is not None) or sorted(flt["overridden"]) != sorted(r.overridden):
            wrong.append((s.token, "filter", r.overridden, flt))
        elif r.human is not None:
            wrong += [(s.token, "human_" + m, r.human[m], v) for m, v in flt["human"].items()
                      if not _same(r.human[m], v)]
    assert not wrong, wrong[:10]


def test_the_filter_really_overrides_something(results):
    """The golden set exercises the filter (human TLC 0) and EC both ways; the test above is not vacuous."""
    cv = results["constant_velocity"]
    assert sum("tlc" in r.overridden for r in cv) >= 10
    ec = np.array([r.ec[0] for r in cv])
    assert np.isnan(ec).sum() == 8 and (ec == 0).sum() > 0 and (ec == 1).sum() > 0


def test_filter_off_keeps_the_raw_metrics(scenes, trajectories, results):
    config = EPDMSConfig(human_penalty_filter=False)
    overridden = [s for s, r in zip(scenes, results["constant_velocity"]) if r.overridden]
    assert overridden
    for s in overridden[:4]:
        r = score_epdms(s.scene, trajectories["constant_velocity"][s.token], config)
        assert r.human is None and r.overridden == ()
        for m in METRICS:
            np.testing.assert_array_equal(getattr(r, m), r.raw[m])


def test_cli_writes_the_official_one_stage_csv(tmp_path, capsys):
    """One log's tokens (a copied cache folder, EC pairs inside it) through ``pdms-score --metric epdms``."""
    from pdms.navsim_cache import cache_files

    src = GOLDEN / "v2.2" / "metric_cache"
    files = cache_files(src)
    log = files[0][1]
    folder = tmp_path / "cache"
    (folder / "metadata").mkdir(parents=True)
    listed = ["file_name"]
    for token, log_name, file in files:
        if log_name == log:
            target = folder / file.relative_to(src)
            target.parent.mkdir(parents=True)
            target.symlink_to(file)
            listed.append(f"/somewhere/else/{file.relative_to(src)}")
    (folder / "metadata" / "node_0.csv").write_text("\n".join(listed) + "\n")
    out = tmp_path / "cv.csv"
    code = main([str(folder), "-t", str(GOLDEN / "trajectories" / "constant_velocity.csv"),
                 "--metric", "epdms", "-o", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    ours = pd.read_csv(out, index_col=0)
    official = pd.read_csv(GOLDEN / "v2.2" / "official_one_stage_constant_velocity.csv", index_col=0)
    assert list(ours.columns) == list(official.columns) == list(COLUMNS)
    assert ours["token"].iloc[-1] == official["token"].iloc[-1] == AVERAGE_TOKEN
    metrics = list(COLUMNS[2:])
    np.testing.assert_allclose(ours[metrics].iloc[-1].to_numpy(float), ours[metrics].iloc[:-1].mean().to_numpy(float))
    ours, official = ours.iloc[:-1].set_index("token"), official.set_index("token")
    assert len(ours) == len(listed) - 1 >= 10
    diff = (ours[metrics] - official.loc[ours.index, metrics]).abs()
    assert np.nanmax(diff.to_numpy()) <= TOL
    assert (ours[metrics].isna() == official.loc[ours.index, metrics].isna()).all().all()
    assert ours["two_frame_extended_comfort"].isna().sum() == 1  # the log's first token


def test_interchange_v2_round_trip_scores_the_same(scenes, trajectories):
    """A v2 scene written as format_version 2 JSON and read back gives the same EPDMS."""
    for s in scenes[::11]:
        d = scene_to_dict(s.scene)
        assert d["format_version"] == 2 and len(d["observation"]["frames"]) == 41
        back = scene_from_dict(d)
        cand = trajectories["constant_velocity"][s.token]
        a, b = score_epdms(s.scene, cand), score_epdms(back, cand)
        for m in (*METRICS, "score"):
            np.testing.assert_allclose(getattr(a, m), getattr(b, m), atol=1e-9, rtol=0)


def test_many_candidates_are_scored_pairwise(scenes, trajectories, results):
    s = scenes[20]
    both = np.stack([trajectories["constant_velocity"][s.token], trajectories["human"][s.token]])
    group = score_epdms(s.scene, both)
    single = {c: results[c][20] for c in CANDIDATES}
    for g, c in enumerate(("constant_velocity", "human")):
        for m in METRICS:
            assert getattr(group, m)[g] == getattr(single[c], m)[0]


def test_ec_pairs_only_close_original_tokens_of_one_log(results):
    cv = results["constant_velocity"]
    pairs = predecessors(cv)
    assert len(pairs) == 80
    late = [replace(r, start_time_s=r.start_time_s + (10.0 if i % 2 else 0.0)) for i, r in enumerate(cv)]
    assert len(predecessors(late)) < 80
    synthetic = [replace(r, frame_type="synthetic") for r in cv]
    assert predecessors(synthetic) == {}
    unpaired = add_extended_comfort([replace(r, ec=np.full(1, np.nan)) for r in synthetic])
    assert all(np.isnan(r.ec).all() for r in unpaired)


def test_v11_scenes_are_refused_with_a_clear_message():
    from pdms.navsim_cache import load_scene

    v11 = load_scene(next((GOLDEN / "v1.1" / "metric_cache").glob("*/unknown/*/metric_cache.pkl")))
    with pytest.raises(ScenarioError, match="EPDMS needs a NAVSIM v2 scene"):
        score_epdms(v11, np.zeros((8, 3)))


def test_human_filter_triggers_on_exactly_zero_only():
    from pdms.epdms import human_penalty_filter

    raw = {m: np.array([0.0, 0.5, 1.0]) for m in METRICS}
    human = {m: 1.0 for m in METRICS} | {"tlc": 0.0, "ddc": 0.5, "nc": 0.5, "lk": 0.0}
    final, overridden = human_penalty_filter(raw, human)
    assert overridden == ("tlc", "lk")
    for m in METRICS:
        expected = np.ones(3) if m in ("tlc", "lk") else raw[m]
        np.testing.assert_array_equal(final[m], expected)
    assert raw["tlc"][0] == 0.0  # the raw values are left alone
