"""Incremental result files, run records and the resume decision of pdms-score (pdms.resume)."""

from __future__ import annotations

import math

import pytest

from pdms.csv_io import METRIC_COLUMNS, read_results_csv
from pdms.resume import IncrementalResults, ResumeError, check_resume, fingerprint, write_fingerprint


def test_incremental_results_order_flush_and_duplicates(tmp_path):
    out = tmp_path / "res.csv"
    flushed = []
    existing = [{"token": "b", "valid": True, **{c: 1.0 for c in METRIC_COLUMNS}}]
    writer = IncrementalResults(out, ["a", "b", "c"], existing, flush_interval_s=0.0,
                                on_flush=lambda: flushed.append(1))
    writer.add([{"token": "s000", "valid": True, **{c: 0.25 for c in METRIC_COLUMNS}}])  # not in order -> last
    assert out.exists() and flushed == [1]
    writer.add([{"token": "c", "valid": False, **{c: math.nan for c in METRIC_COLUMNS}}])
    writer.add([{"token": "a", "valid": True, **{c: 0.5 for c in METRIC_COLUMNS}}])
    assert [r["token"] for r in read_results_csv(out)] == ["a", "b", "c", "s000"]
    with pytest.raises(ValueError, match="token b: scored twice"):
        writer.add([{"token": "b", "valid": True}])
    assert "b" in writer and "zz" not in writer


def test_incremental_results_waits_for_interval(tmp_path):
    out = tmp_path / "res.csv"
    writer = IncrementalResults(out, ["a"], flush_interval_s=3600.0)
    writer.add([{"token": "a", "valid": True, **{c: 0.5 for c in METRIC_COLUMNS}}])
    assert not out.exists()
    writer.flush()
    assert [r["token"] for r in read_results_csv(out)] == ["a"]
    assert not list(tmp_path.glob(".*tmp"))  # no temporary files left behind


def test_resume_decision(tmp_path):
    traj = tmp_path / "t.csv"
    traj.write_text("token,step,x,y,heading\n")
    out = tmp_path / "res.csv"
    stamp = fingerprint(["scenes"], ["a", "b"], str(traj), None, "pdms:load_scenarios")
    assert check_resume(out, stamp, None) is False  # nothing to resume
    out.write_text("x")
    with pytest.raises(ResumeError, match="has no run record"):
        check_resume(out, stamp, None)
    assert check_resume(out, stamp, True) is True and check_resume(out, stamp, False) is False
    write_fingerprint(out, stamp)
    assert (tmp_path / "res.csv.run").exists()
    assert check_resume(out, stamp, None) is True
    assert fingerprint(["scenes"], ["a", "b"], str(traj), None, "pdms:load_scenarios") == stamp
    traj.write_text("token,step,x,y,heading\nq,1,0,0,0\n")
    changed = fingerprint(["scenes"], ["a", "b"], str(traj), None, "pdms:load_scenarios")
    with pytest.raises(ResumeError, match="other inputs"):
        check_resume(out, changed, None)
    others = [fingerprint(["scenes"], ["b", "a"], str(traj), None, "pdms:load_scenarios"),
              fingerprint(["other"], ["a", "b"], str(traj), None, "pdms:load_scenarios"),
              fingerprint(["scenes"], ["a", "b"], str(traj), "PDMSConfig(progress_weight=10)", "pdms:load_scenarios"),
              fingerprint(["scenes"], ["a", "b"], None, None, "pdms:load_scenarios")]
    assert all(other != changed for other in others)
