"""Paired, log-level bootstrap comparison of two agents' per-scene scores (navsim_bridge.compare)."""
from __future__ import annotations

import pytest

from navsim_bridge.compare import Margin, paired_log_bootstrap, pooled, read_scores, split_logs


def _scores(values):
    return {f"t{i}": v for i, v in enumerate(values)}


def test_constant_margin_has_a_zero_width_interval():
    a = _scores([0.9, 0.8, 0.7, 0.6])
    b = {t: v - 0.05 for t, v in a.items()}
    logs = {"t0": "A", "t1": "A", "t2": "B", "t3": "C"}
    m = paired_log_bootstrap(a, b, logs, samples=500)
    assert (m.scenes, m.logs) == (4, 3)
    assert m.mean == pytest.approx(0.05) and m.low == pytest.approx(0.05) and m.high == pytest.approx(0.05)


def test_mean_is_over_scenes_and_the_interval_resamples_logs():
    # log A: one scene 1 better; log B: three scenes equal -> scene mean 0.25; a resample is 0 (only B),
    # 1 (only A) or a mix, so the interval lies within [0, 1] and is wide
    a = {"a0": 1.0, "b0": 0.5, "b1": 0.5, "b2": 0.5}
    b = {"a0": 0.0, "b0": 0.5, "b1": 0.5, "b2": 0.5}
    logs = {"a0": "A", "b0": "B", "b1": "B", "b2": "B"}
    m = paired_log_bootstrap(a, b, logs, samples=4000)
    assert m.mean == pytest.approx(0.25)
    assert m.low == pytest.approx(0.0) and m.high == pytest.approx(1.0)


def test_copies_of_scenes_inside_their_logs_do_not_narrow_the_interval():
    """A scene-level bootstrap would narrow with every copy; resampling logs must not."""
    a = {"x": 0.9, "y": 0.4, "z": 0.7, "w": 0.2}
    b = {"x": 0.5, "y": 0.6, "z": 0.6, "w": 0.4}
    logs = {"x": "A", "y": "B", "z": "C", "w": "D"}
    once = paired_log_bootstrap(a, b, logs, samples=3000, seed=1)
    many_a = {f"{t}{k}": v for t, v in a.items() for k in range(6)}
    many_b = {f"{t}{k}": v for t, v in b.items() for k in range(6)}
    many_logs = {f"{t}{k}": v for t, v in logs.items() for k in range(6)}
    copied = paired_log_bootstrap(many_a, many_b, many_logs, samples=3000, seed=1)
    assert copied.scenes == 24 and copied.logs == 4
    assert (copied.mean, copied.low, copied.high) == pytest.approx((once.mean, once.low, once.high))
    assert once.high - once.low > 0.2


def test_only_scenes_both_scored_are_paired_and_pooling_keeps_worlds_apart():
    a = {"s1": 1.0, "s2": 0.0, "only_a": 1.0}
    b = {"s1": 0.0, "s2": 0.0, "only_b": 0.0}
    logs = {"s1": "L1", "s2": "L2", "only_a": "L1", "only_b": "L2"}
    m = paired_log_bootstrap(a, b, logs, samples=200)
    assert (m.scenes, m.logs, m.mean) == (2, 2, pytest.approx(0.5))
    both = pooled([(a, b, logs), (a, b, logs)], samples=200)  # same names in two worlds stay two logs each
    assert (both.scenes, both.logs, both.mean) == (4, 4, pytest.approx(0.5))
    with pytest.raises(ValueError, match="share no scene"):
        paired_log_bootstrap({"p": 1.0}, {"q": 1.0}, {"p": "L", "q": "L"})


def test_format_reads_in_pdms_points():
    text = Margin(0.052, 0.011, 0.093, 175, 25).format()
    assert text.startswith("+5.2 [+1.1, +9.3]") and "25 logs" in text


def test_read_scores_keeps_valid_token_rows(tmp_path):
    path = tmp_path / "scores.csv"
    path.write_text(",token,valid,score\n0,a,True,0.5\n1,b,False,\n2,c,True,0.25\n3,average,True,0.375\n")
    assert read_scores(path) == {"a": 0.5, "c": 0.25}
    bad = tmp_path / "bad.csv"
    bad.write_text("token,pdms\nx,1\n")
    with pytest.raises(ValueError, match="not a scores CSV"):
        read_scores(bad)


def test_split_logs_names_each_scenes_log(synth_world):
    from navsim_bridge.paths import resolve_paths
    from navsim_bridge.scenes import SceneLoader

    logs = split_logs(synth_world, "navtest")
    loader = SceneLoader.for_split_name("navtest", resolve_paths(data_root=str(synth_world)))
    expected = {t: log for log, tokens in loader.get_tokens_list_per_log().items() for t in tokens}
    assert logs == expected and len(set(logs.values())) >= 1
