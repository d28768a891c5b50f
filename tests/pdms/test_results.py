"""The result vocabulary (pdms.results): the metric tables, the row builder, the average row's values."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from pdms.csv_io import METRIC_COLUMNS
from pdms.results import EPDMS, PDMS, mean_metrics, result_rows


def test_result_tables_name_result_attributes():
    from dataclasses import fields

    from pdms import EPDMSResult, PDMSResult

    for table, result in ((PDMS, PDMSResult), (EPDMS, EPDMSResult)):
        assert set(table.keys) <= {f.name for f in fields(result)}
        assert len(set(table.columns)) == len(table.columns)


def test_result_rows_checks_lengths():
    result = SimpleNamespace(**{k: np.zeros(2) for k in ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score")})
    with pytest.raises(ValueError, match="2 values of no_at_fault_collisions for 3 candidates"):
        result_rows(result, ["a", "b", "c"])


def test_mean_metrics_skips_nan():
    rows = [{c: 1.0 for c in METRIC_COLUMNS}, {c: math.nan for c in METRIC_COLUMNS}, {c: 0.0 for c in METRIC_COLUMNS}]
    assert mean_metrics(rows)["score"] == 0.5
    assert math.isnan(mean_metrics(rows[1:2])["score"])


def test_score_with_reaggregates_the_sub_scores():
    from pdms import PDMSConfig, score
    from pdms_scenes import candidate_straight, make_scene

    scene = make_scene()
    candidates = np.stack([candidate_straight(10.0), candidate_straight(4.0), candidate_straight(10.0, dy=3.0)])
    result = score(scene, candidates)
    reward_cfg = PDMSConfig(progress_weight=10.0)
    np.testing.assert_array_equal(result.score_with(PDMSConfig()), result.score)
    np.testing.assert_allclose(result.score_with(reward_cfg), score(scene, candidates, reward_cfg).score, atol=1e-12)
    assert not np.allclose(result.score_with(reward_cfg), result.score)
