"""The bridge's v2 caches and `pdms-eval --metric epdms` against official NAVSIM v2.2 on a world whose red
lights matter (redlight_golden/README.md): the human stops at red and keeps TLC 1, constant velocity runs the
red light and gets TLC 0, every sub-score as the official one-stage CSV (1e-6)."""
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from navsim_bridge.evaluate_cli import main as cli_main

GOLDEN = Path(__file__).resolve().parent / "redlight_golden"


@pytest.mark.parametrize("agent, official", [("human", "human"), ("cv", "constant_velocity")])
def test_epdms_on_bridge_caches_equals_official_v22_with_red_lights(agent, official, tmp_path, capsys):
    out = tmp_path / "out"
    code = cli_main(["--split", "navtest", "--agent", agent, "--data-root", str(GOLDEN / "world"), "--metric",
                     "epdms", "--exp-root", str(tmp_path), "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    ours = pd.read_csv(out / "scores.csv", index_col=0).iloc[:-1].set_index("token")
    theirs = pd.read_csv(GOLDEN / f"official_one_stage_{official}.csv", index_col=0).set_index("token")
    assert sorted(ours.index) == sorted(theirs.index) and len(ours) == 22
    ours = ours.loc[theirs.index]
    assert list(ours.columns) == list(theirs.columns) and ours["valid"].all()
    metrics = [c for c in theirs.columns if c != "valid"]
    np.testing.assert_allclose(ours[metrics].to_numpy(float), theirs[metrics].to_numpy(float), atol=1e-6, rtol=0)
    tlc = ours["traffic_light_compliance"]
    if agent == "human":
        assert (tlc == 1).all()  # the logged human never drives into a red connector
    else:
        assert (tlc == 0).sum() == 7  # running the red light costs TLC: the metric tells agents apart
