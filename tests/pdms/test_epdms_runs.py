"""``pdms-score --metric epdms`` as a long run: worker processes and resume give the one-process CSV byte for byte.

Two-frame extended comfort pairs each token with its predecessor in the log, so the driver scores whole logs
(one chunk per log, pdms.epdms_cli); a resumed run scores again every log that still has a missing token and
keeps the finished rows. The inputs are the first tokens of two logs of the official v2.2 cache of navsim-world.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from pdms.cli import main
from pdms.csv_io import read_results_csv, write_results_csv
from pdms.epdms_cli import log_chunks
from pdms.navsim_cache import cache_files
from pdms.parallel import ScoreItem
from pdms.results import EPDMS

from navsim_world import GOLDEN, needs_golden

pytestmark = needs_golden
SRC = Path(__file__).resolve().parents[2] / "src"
LOGS = 2
TOKENS_PER_LOG = 5  # of 11: enough for EC pairs and gaps inside a log, and fast to load


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    """A v2.2 metric-cache folder with the tokens of the first LOGS logs (symlinks to the golden files)."""
    src = GOLDEN / "v2.2" / "metric_cache"
    files = cache_files(src)
    logs = list(dict.fromkeys(log for _, log, _ in files))[:LOGS]
    root = tmp_path_factory.mktemp("epdms_runs") / "cache"
    (root / "metadata").mkdir(parents=True)
    listed = ["file_name"]
    taken = {log: 0 for log in logs}
    for _, log, file in files:
        if log in taken and taken[log] < TOKENS_PER_LOG:
            taken[log] += 1
            target = root / file.relative_to(src)
            target.parent.mkdir(parents=True)
            target.symlink_to(file)
            listed.append(f"/elsewhere/{file.relative_to(src)}")
    (root / "metadata" / "node_0.csv").write_text("\n".join(listed) + "\n")
    return root


def _args(folder: Path, out: Path, *extra: str) -> list[str]:
    return [str(folder), "-t", str(GOLDEN / "trajectories" / "constant_velocity.csv"), "--metric", "epdms",
            "-o", str(out), "--no-progress", *extra]


@pytest.fixture(scope="module")
def one_process(folder, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("epdms_one") / "one.csv"
    assert main(_args(folder, out, "--workers", "1")) == 0
    return out


def test_workers_give_the_one_process_csv(folder, one_process, tmp_path, capsys):
    out = tmp_path / "two.csv"
    assert main(_args(folder, out, "--workers", "2")) == 0
    assert out.read_bytes() == one_process.read_bytes()
    rows = read_results_csv(out, EPDMS)
    ec = [r["two_frame_extended_comfort"] for r in rows]
    assert len(rows) == TOKENS_PER_LOG * LOGS and all(r["valid"] for r in rows)
    assert LOGS <= sum(e != e for e in ec) < len(ec)  # EC paired inside each log, NaN at least for its first token
    assert "2 workers" in capsys.readouterr().out


def test_resume_of_a_partial_file_scores_the_rest_and_equals_one_run(folder, one_process, tmp_path, capsys):
    rows = read_results_csv(one_process, EPDMS)
    # what an interrupted run may leave: tokens of both logs done, with gaps inside each log
    kept = [rows[i] for i in (0, 2, 3, TOKENS_PER_LOG + 1)]
    out = tmp_path / "resumed.csv"
    write_results_csv(out, kept, EPDMS)
    Path(f"{out}.run").write_text(Path(f"{one_process}.run").read_text())  # same inputs, same run record
    code = main(_args(folder, out, "--workers", "2"))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"keeping {len(kept)} rows" in captured.err
    assert f"{len(rows) - len(kept)} scenes scored in this run" in captured.out
    assert out.read_bytes() == one_process.read_bytes()


def test_log_chunks_skip_finished_logs_and_keep_logs_whole():
    class V2:
        def __init__(self, log):
            self.log_name = log

    class Scene:
        def __init__(self, log):
            self.v2 = V2(log)

    items = [ScoreItem(t, Scene(log), np.zeros((1, 8, 3))) for t, log in (("a1", "A"), ("b1", "B"), ("a2", "A"), ("b2", "B"),
                                                           ("c1", "C"))]
    ordered, bounds = log_chunks(items, done={"b1", "b2", "a1"})
    assert [i.token for i in ordered] == ["a1", "a2", "c1"] and bounds == [(0, 2), (2, 3)]


@pytest.mark.slow
def test_resume_after_sigkill_loses_and_repeats_nothing(folder, one_process, tmp_path):
    """SIGKILL while the second log is being scored (slowed down on purpose), then the same command again."""
    out = tmp_path / "killed.csv"
    driver = textwrap.dedent(f"""
        import sys, time
        import pdms.epdms_cli as epdms_cli
        from pdms.cli import main

        real, calls = epdms_cli.score_epdms_chunk, []

        def slow_after_first_log(items, first, config):
            calls.append(first)
            if len(calls) > 1:
                time.sleep(120)
            return real(items, first, config)

        epdms_cli.score_epdms_chunk = slow_after_first_log
        sys.exit(main({_args(folder, out, "--workers", "1", "--flush-every", "0")!r}))
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", driver], env=env, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read().decode()
            if out.exists() and len(read_results_csv(out, EPDMS)) == TOKENS_PER_LOG:  # the first log is on disk
                break
            time.sleep(0.2)
        else:
            pytest.fail("the first log's rows never reached the result file")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert main(_args(folder, out, "--workers", "1")) == 0
    assert out.read_bytes() == one_process.read_bytes()
