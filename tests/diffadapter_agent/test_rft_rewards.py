"""The RFT reward is pdms's score, for the same trajectories, on golden scenes; weights and caching."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import pdms
from diffadapter_agent.training.rft.rewards import PDMSReward, RewardConfig, parse_weights
from pdms.epdms import score_epdms

GOLDEN = Path(__file__).resolve().parents[3] / "shared" / "golden" / "pdms-v1.1" / "scenarios.jsonl.gz"  # ../shared


@pytest.fixture(scope="module")
def golden():
    if not GOLDEN.exists():
        pytest.skip(f"golden set not found at {GOLDEN}")
    items = pdms.load_scenarios(GOLDEN)[:12]
    return {it.token: it for it in items}


def _groups(golden, g=6, seed=0):
    """Per scene: the stored candidate, perturbed copies (lateral/longitudinal noise) -> (b, g, 8, 3)."""
    rng = np.random.default_rng(seed)
    tokens = list(golden)[:4]
    groups = []
    for tok in tokens:
        base = golden[tok].candidate
        noise = rng.normal(0.0, [1.5, 0.6, 0.05], size=(g - 1, 8, 3)) * np.linspace(0.2, 1.0, 8)[None, :, None]
        groups.append(np.concatenate([base[None], base[None] + noise]))
    return tokens, np.stack(groups)


def test_reward_equals_pdms_score_per_trajectory(golden):
    tokens, traj = _groups(golden)
    loads = []

    def loader(tok):
        loads.append(tok)
        return golden[tok].scene

    reward = PDMSReward(loader)
    out = reward(tokens, traj)
    assert out.reward.shape == (4, 6)
    for b, tok in enumerate(tokens):
        for g in range(6):  # each trajectory alone, as NAVSIM scores it
            single = pdms.score(golden[tok].scene, traj[b, g][None])
            assert out.reward[b, g] == pytest.approx(float(single.score[0]), abs=1e-12)
            for name in ("nc", "dac", "ep", "ttc", "comfort"):
                assert getattr(out, name)[b, g] == pytest.approx(float(getattr(single, name)[0]), abs=1e-12)
    np.testing.assert_array_equal(out.score, out.reward)  # 5:5:2 reward == evaluation PDMS
    assert len(np.unique(out.reward)) > 3  # the perturbations really change the score

    reward(tokens, traj)  # cached: no second read
    assert loads == tokens


def test_shaped_reward_weights_log_the_evaluation_score(golden):
    tokens, traj = _groups(golden, seed=1)
    shaped = PDMSReward(lambda t: golden[t].scene, RewardConfig(progress_weight=10.0))(tokens, traj)
    plain = PDMSReward(lambda t: golden[t].scene)(tokens, traj)
    np.testing.assert_allclose(shaped.score, plain.reward, atol=1e-12)
    expected = shaped.nc * shaped.dac * (10 * shaped.ep + 5 * shaped.ttc + 2 * shaped.comfort) / 17
    np.testing.assert_allclose(shaped.reward, expected, atol=1e-12)


def test_lru_evicts_the_oldest_scene(golden):
    loads = []
    reward = PDMSReward(lambda t: loads.append(t) or golden[t].scene, RewardConfig(cache_capacity=2))
    tokens = list(golden)[:3]
    for tok in tokens + tokens[-1:] + tokens[:1]:
        reward.scenes.get(tok)
    assert loads == tokens + tokens[:1] and len(reward.scenes) == 2


def test_bad_inputs_are_named(golden):
    reward = PDMSReward(lambda t: golden[t].scene)
    tokens, traj = _groups(golden)
    with pytest.raises(ValueError, match="shape"):
        reward(tokens, traj[:, :, :7])
    bad = traj.copy()
    bad[1, 2, 3, 0] = np.nan
    with pytest.raises(ValueError, match=tokens[1]):
        reward(tokens, bad)
    assert parse_weights("10,5,2") == (10.0, 5.0, 2.0)
    for text in ("5,5", "a,b,c", "-1,5,2"):
        with pytest.raises(ValueError, match="weights"):
            parse_weights(text)


NAVSIM_V22 = Path(__file__).resolve().parents[3] / "shared" / "golden" / "navsim-world" / "v2.2" / "metric_cache"
FILTER_LOG = "synth-0078-00003-intersection"  # the logged human fails TLC there: the filter sets it to 1


def test_epdms_reward_is_each_candidates_epdms_without_ec_human_filter_on(tmp_path):
    """EPDMS reward read straight from NAVSIM's own v2.2 folder (ScoringCache): each candidate's reward is its
    EPDMS scored alone (EC left out, the weight dropped to 14), with the human filter as NAVSIM applies it."""
    if not NAVSIM_V22.exists():
        pytest.skip(f"golden set not found at {NAVSIM_V22}")
    from navsim_bridge.cache.reader import ScoringCache

    cache = ScoringCache(NAVSIM_V22)
    tokens = [t for t, (log, _) in cache.navsim_files().items() if log == FILTER_LOG][:3]
    scenes = {t: cache.scene(t) for t in tokens}
    rng = np.random.default_rng(0)
    poses = np.zeros((3, 5, 8, 3))
    for b, token in enumerate(tokens):  # constant speed along the ego heading, different speeds per candidate
        speed = np.hypot(*scenes[token].ego.velocity)
        for g in range(5):
            poses[b, g, :, 0] = (speed * rng.uniform(0.3, 1.5)) * 0.5 * np.arange(1, 9)
    reward = PDMSReward(cache, RewardConfig(metric="epdms"))
    out = reward(tokens, poses)
    assert out.reward.shape == (3, 5)
    filtered = 0
    for b, token in enumerate(tokens):
        for g in range(5):
            alone = score_epdms(scenes[token], poses[b, g])
            assert math.isnan(alone.ec[0])
            assert out.reward[b, g] == alone.score[0] and out.comfort[b, g] == alone.hc[0]
            mult = alone.nc[0] * alone.dac[0] * alone.ddc[0] * alone.tlc[0]
            weighted = (5 * alone.ep[0] + 5 * alone.ttc[0] + 2 * alone.lk[0] + 2 * alone.hc[0]) / 14
            assert out.reward[b, g] == pytest.approx(mult * weighted, abs=1e-12)
        filtered += "tlc" in score_epdms(scenes[token], poses[b]).overridden
    assert filtered >= 1  # the filter did act on this log
    np.testing.assert_array_equal(out.score, out.reward)
    assert len(np.unique(out.reward)) > 3


def test_epdms_reward_config():
    assert isinstance(RewardConfig(metric="epdms").scorer_config(), pdms.EPDMSConfig)
    assert isinstance(RewardConfig().scorer_config(), pdms.PDMSConfig)
    with pytest.raises(ValueError, match="apply to PDMS only"):
        RewardConfig(metric="epdms", progress_weight=10.0)
    with pytest.raises(ValueError, match="metric"):
        RewardConfig(metric="v3")


def test_scoring_scenes_read_a_navsim_folder_as_it_is(tmp_path, monkeypatch):
    """RFT's scoring scenes from NAVSIM's own folder: nothing is built into it, the tokens it lacks are left out,
    and a v1.1 folder under the EPDMS reward is a one-line error."""
    if not NAVSIM_V22.exists():
        pytest.skip(f"golden set not found at {NAVSIM_V22}")
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pdms"))
    from navsim_world import cache_subset, log_tokens

    from diffadapter_agent.agent.feature_cache import CacheEntry
    from diffadapter_agent.training import data
    from navsim_bridge.cache.reader import ScoringSceneError, check_serves_metric

    monkeypatch.setattr(data, "build_caches", lambda *a, **k: pytest.fail("built into a NAVSIM folder"))
    tokens = log_tokens("v2.2", FILTER_LOG)
    entries = [CacheEntry(FILTER_LOG, t) for t in tokens]
    scenes = data.scoring_scenes(entries, None, None, cache_subset("v2.2", tokens[:3], tmp_path / "v22"),
                                 metric="epdms")
    assert scenes.available() == set(tokens[:3])
    check_serves_metric(scenes, tokens[0], "epdms")
    old = data.scoring_scenes(entries, None, None, cache_subset("v1.1", tokens[:1], tmp_path / "v11"))
    with pytest.raises(ScoringSceneError, match="EPDMS needs NAVSIM v2 scenes.*NAVSIM v1.1 metric-cache folder"):
        check_serves_metric(old, tokens[0], "epdms")
