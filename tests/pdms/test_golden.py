"""The official NAVSIM v1.1 scores of the 300 golden scenarios, reproduced number for number.

Discrete sub-scores must be equal, EP and PDMS within 1e-6; simulated states within 1e-6 and ego-area
flags equal at every step (sim.jsonl.gz); diagnostics (raw progress, first collision / TTC step, comfort
terms, contact steps, the reference's own sub-scores) equal as well. Nothing here looks at ``meta``.
"""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from golden_sets import golden_dir
from pdms import load_scenarios, score, score_batch

GOLDEN = golden_dir("pdms-v1.1", "PDMS_GOLDEN_DIR", "scores.jsonl")
pytestmark = pytest.mark.skipif(GOLDEN is None, reason="golden set (shared/golden/pdms-v1.1) not available")


@pytest.fixture(scope="module")
def golden():
    scenarios = load_scenarios(GOLDEN / "scenarios.jsonl.gz")
    with open(GOLDEN / "scores.jsonl") as fh:
        official = {d["token"]: d for d in map(json.loads, fh)}
    with gzip.open(GOLDEN / "sim.jsonl.gz", "rt") as fh:
        sim = {d["token"]: d for d in map(json.loads, fh)}
    results = score_batch(scenarios, details=True)
    return scenarios, results, official, sim


def test_all_tokens_present(golden):
    scenarios, results, official, sim = golden
    assert len(scenarios) == 300
    assert [s.token for s in scenarios] == [r.token for r in results]
    assert {s.token for s in scenarios} == set(official) == set(sim)


def test_subscores_equal_official(golden):
    scenarios, results, official, _ = golden
    mismatches = []
    for res in results:
        ref = official[res.token]
        for name in ("nc", "dac", "ddc", "ttc", "comfort"):
            if getattr(res, name)[0] != ref[name]:
                mismatches.append((res.token, name, getattr(res, name)[0], ref[name]))
        for name in ("ep", "score"):
            if abs(getattr(res, name)[0] - ref[name]) > 1e-6:
                mismatches.append((res.token, name, getattr(res, name)[0], ref[name]))
    assert not mismatches, mismatches[:10]


def test_simulated_states_match_step_by_step(golden):
    _, results, _, sim = golden
    worst = {}
    for res in results:
        expected = np.asarray(sim[res.token]["sim_states"])
        assert res.details.sim_states.shape == expected.shape == (2, 41, 11)
        err = np.abs(res.details.sim_states - expected).max()
        if err > 1e-6:
            worst[res.token] = err
    assert not worst, sorted(worst.items(), key=lambda kv: -kv[1])[:10]


def test_ego_area_flags_match_step_by_step(golden):
    _, results, _, sim = golden
    wrong = []
    for res in results:
        expected = np.asarray(sim[res.token]["ego_areas"], dtype=bool)
        diff = np.argwhere(res.details.ego_areas != expected)
        if len(diff):
            wrong.append((res.token, diff[:3].tolist()))
    assert not wrong, wrong[:10]


def _step(value: float):
    return None if np.isinf(value) else int(value)


def test_diagnostics_match(golden):
    _, results, official, _ = golden
    wrong = []
    for res in results:
        aux, m = official[res.token]["aux"], res.details.metrics
        got = {
            "progress_raw_ref": m.progress_raw[0],
            "progress_raw_cand": m.progress_raw[1],
            "ref_nc": m.nc[0],
            "ref_dac": m.dac[0],
            "ref_ttc": m.ttc[0],
            "ref_comfort": m.comfort[0],
            "collision_step": _step(m.collision_step[1]),
            "ttc_step": _step(m.ttc_step[1]),
            "overlap_steps_any": int(m.contact_steps[1]),
            "comfort_terms": m.comfort_terms[1].tolist(),
        }
        for key, value in got.items():
            expected = aux[key]
            same = abs(value - expected) <= 1e-6 if isinstance(value, float) else value == expected
            if not same:
                wrong.append((res.token, key, value, expected))
    assert not wrong, wrong[:10]


def test_single_scene_api_equals_batch(golden):
    scenarios, results, _, _ = golden
    for scenario, batched in list(zip(scenarios, results))[::37]:
        single = score(scenario.scene, scenario.candidate)
        for name in ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score"):
            np.testing.assert_allclose(getattr(single, name), getattr(batched, name), rtol=0, atol=1e-12)


def test_many_candidates_are_scored_pairwise(golden):
    """G candidates in one call give each candidate exactly its official batch-of-two score."""
    scenarios, results, official, _ = golden
    picked = list(range(0, 300, 23))
    for i in picked:
        scene = scenarios[i].scene
        others = [scenarios[j].candidate for j in picked]
        group = score(scene, np.stack([scenarios[i].candidate] + others))
        assert len(group) == len(picked) + 1
        assert abs(group.score[0] - official[scene.token]["score"]) <= 1e-6
        assert abs(group.ep[0] - official[scene.token]["ep"]) <= 1e-6


@pytest.mark.parametrize("metric_batch", [1, 16, 1000])
def test_batched_groups_equal_single_scene_scoring(golden, metric_batch):
    """Merged map / object tables across scenes give the same numbers as one scene at a time."""
    scenarios = golden[0]
    picked = scenarios[5:300:15]
    items = [(s.scene, np.stack([s.candidate, picked[(i + 1) % len(picked)].candidate, np.zeros((8, 3))]))
             for i, s in enumerate(picked)]
    batched = score_batch(items, metric_batch=metric_batch, details=True)
    for (scene, cand), res in zip(items, batched):
        single = score(scene, cand, details=True)
        for name in ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score"):
            np.testing.assert_allclose(getattr(res, name), getattr(single, name), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(res.details.ego_areas, single.details.ego_areas)
        np.testing.assert_array_equal(res.details.collision_step, single.details.collision_step)
        np.testing.assert_array_equal(res.details.ttc_step, single.details.ttc_step)
