"""The training run log shared by SFT (metrics.jsonl) and RFT (rft_log.jsonl)."""
import json

import pytest

from diffadapter_agent.training.runlog import RunLog


def test_truncate_after_drops_later_steps_keeps_the_order_and_replaces_the_file(tmp_path):
    log = RunLog(tmp_path / "log.jsonl")
    for record in ({"kind": "eval", "step": 0}, {"step": 1}, {"step": 2}, {"kind": "eval", "step": 2}, {"step": 3}):
        log.append(record)
    inode = (tmp_path / "log.jsonl").stat().st_ino
    log.truncate_after(2)
    assert log.records() == [{"kind": "eval", "step": 0}, {"step": 1}, {"step": 2}, {"kind": "eval", "step": 2}]
    assert (tmp_path / "log.jsonl").stat().st_ino != inode  # rewritten beside and renamed over: atomic
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.jsonl"]  # no temporary file left behind
    log.append({"step": 3, "loss": float("nan")})
    assert [r["step"] for r in RunLog(tmp_path / "log.jsonl").records()] == [0, 1, 2, 2, 3]


def test_a_disabled_log_writes_and_reads_nothing(tmp_path):
    RunLog(tmp_path / "log.jsonl").append({"step": 1})
    other_rank = RunLog(tmp_path / "log.jsonl", enabled=False)
    other_rank.append({"step": 2})
    other_rank.truncate_after(0)
    assert other_rank.records() == []
    assert [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()] == [{"step": 1}]


def test_a_damaged_line_is_named(tmp_path):
    (tmp_path / "log.jsonl").write_text('{"step": 1}\n{"step": 2, \n')
    with pytest.raises(ValueError, match=r"log.jsonl:2: not valid JSON"):
        RunLog(tmp_path / "log.jsonl").records()
    (tmp_path / "log.jsonl").write_text('[1, 2]\n')
    with pytest.raises(ValueError, match=r"log.jsonl:1: not a JSON object"):
        RunLog(tmp_path / "log.jsonl").records()
