"""Worker-process scoring: order, failures as invalid rows, parallel == sequential, batched chunks, benchmarks."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from pdms.csv_io import METRIC_COLUMNS
from pdms.parallel import ScoreItem, iter_scores, score_items


def fake_score(scene, candidates, config=None):
    """A stand-in scorer: metrics are simple functions of the poses; scenes marked 'boom' raise."""
    if scene.get("boom"):
        raise RuntimeError(f"cannot score {scene['token']}")
    g = len(candidates)
    x_end = candidates[:, -1, 0]
    return SimpleNamespace(nc=np.ones(g), dac=np.ones(g), ddc=np.full(g, 0.5), ttc=np.zeros(g),
                           comfort=np.ones(g), ep=x_end / 100.0, score=x_end / 1000.0 + scene["offset"])


def _items(count: int, candidates: int = 1, boom=()):
    items = []
    for i in range(count):
        token = f"s{i:03d}"
        poses = np.zeros((candidates, 8, 3))
        poses[:, :, 0] = np.linspace(1, 8, 8) * (i + 1) + np.arange(candidates)[:, None]
        items.append(ScoreItem(token, {"token": token, "offset": i * 1e-3, "boom": token in boom}, poses))
    return items


def _rows(results):
    return [row for result in results for row in result.rows]


def test_sequential_scoring_rows_and_order():
    results = score_items(_items(5), score_fn=fake_score)
    assert [r.index for r in results] == list(range(5))
    assert [r.token for r in results] == [f"s{i:03d}" for i in range(5)]
    row = results[2].rows[0]
    assert row["token"] == "s002" and row["valid"] is True
    assert row["ego_progress"] == pytest.approx(24 / 100) and row["driving_direction_compliance"] == 0.5
    assert all(r.error is None for r in results)


def test_failing_scene_becomes_invalid_rows_with_error():
    results = score_items(_items(4, candidates=2, boom={"s001"}), score_fn=fake_score)
    failed = results[1]
    assert "RuntimeError: cannot score s001" in failed.error
    assert [r["token"] for r in failed.rows] == ["s001_0", "s001_1"]
    assert all(r["valid"] is False and all(math.isnan(r[c]) for c in METRIC_COLUMNS) for r in failed.rows)
    assert all(r.error is None for i, r in enumerate(results) if i != 1)


@pytest.mark.parametrize("workers, chunk_size", [(2, 1), (2, 3), (2, None)])
def test_parallel_equals_sequential(workers, chunk_size):
    items = _items(11, candidates=3, boom={"s004"})
    sequential = score_items(items, score_fn=fake_score)
    parallel = score_items(items, score_fn=fake_score, workers=workers, chunk_size=chunk_size)
    assert [r.index for r in parallel] == list(range(11))
    assert [r.error for r in parallel] == [r.error for r in sequential]
    assert repr(_rows(parallel)) == repr(_rows(sequential))  # repr: NaN == NaN, exact floats


def test_consumer_can_stop_early_without_hanging():
    iterator = iter_scores(_items(40), score_fn=fake_score, workers=2, chunk_size=1)
    first = [next(iterator) for _ in range(3)]
    iterator.close()  # terminates the pool
    assert [r.index for r in first] == [0, 1, 2]


def dying_score(scene, candidates, config=None):
    """A scorer whose process dies on one scene (as if killed for memory)."""
    if scene["token"] == "s002":
        import os

        os._exit(3)
    return fake_score(scene, candidates, config)


def test_dead_worker_raises_scoring_aborted():
    from pdms.parallel import ScoringAborted

    with pytest.raises(ScoringAborted, match="worker process died"):
        score_items(_items(6), score_fn=dying_score, workers=2, chunk_size=1)


def fake_batch(pairs, config=None):
    """A stand-in for pdms.score_batch built on fake_score; any 'boom' scene makes the whole call raise."""
    fake_batch.calls.append(len(pairs))
    return [fake_score(scene, candidates, config) for scene, candidates in pairs]


fake_batch.calls = []


@pytest.mark.parametrize("workers", [1, 2])
def test_batched_chunks_equal_per_scene_calls_and_isolate_failures(workers):
    items = _items(10, candidates=2, boom={"s006"})
    per_scene = score_items(items, score_fn=fake_score)
    fake_batch.calls.clear()
    batched = score_items(items, batch_fn=fake_batch, chunk_size=4, workers=workers)
    assert repr(_rows(batched)) == repr(_rows(per_scene))
    assert [r.error for r in batched] == [r.error for r in per_scene]
    assert "cannot score s006" in batched[6].error
    if workers == 1:  # chunks of 4, 4, 2; the failing chunk (s004..s007) is retried one scene at a time
        assert fake_batch.calls == [4, 4, 1, 1, 1, 1, 2]


def test_batch_result_count_is_checked():
    def short_batch(pairs, config=None):
        return [fake_score(s, c) for s, c in pairs][:-1]

    results = score_items(_items(3), batch_fn=short_batch, chunk_size=3)
    # the whole-chunk call is rejected, then every scene alone returns nothing -> an error per scene
    assert all("batch scorer returned 0 results for 1 scenes" in r.error for r in results)


def _bench_and_golden():
    """benchmarks/bench_pdms.py loaded as a module, and the golden set it runs on (skips without it)."""
    import importlib.util
    from pathlib import Path

    from golden_sets import golden_dir

    golden = golden_dir("pdms-v1.1", "PDMS_GOLDEN_DIR", "scenarios.jsonl.gz")
    if golden is None:
        pytest.skip("golden set not available")
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_pdms.py"
    spec = importlib.util.spec_from_file_location("bench_pdms", script)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench, golden


def test_benchmark_script_runs_on_a_subset(tmp_path, capsys):
    """Keeps benchmarks/bench_pdms.py from rotting (a smoke run on 4 scenes; no timing is checked)."""
    import json

    bench, golden = _bench_and_golden()
    out = tmp_path / "bench.json"
    args = ["--golden", str(golden), "--scenes", "4", "--single", "2", "--repeat", "1", "--worker-copies", "1",
            "--json", str(out)]
    assert bench.main(args) == 0
    text = capsys.readouterr().out
    assert "vs official `pdm_score()`" in text and "where the time goes" in text
    figures = json.loads(out.read_text())["figures"]
    assert figures["scenes"] == 4 and figures["amortised_1_ms"] > 0 and figures["workers_2_scenes_per_s"] > 0


def test_benchmark_end_to_end_mode_runs_on_a_subset(tmp_path, capsys):
    """benchmarks/bench_pdms.py --end-to-end (the whole pdms-score command) on 3 scenes; no timing is checked."""
    import json

    bench, golden = _bench_and_golden()
    out = tmp_path / "bench.json"
    assert bench.main(["--golden", str(golden), "--end-to-end", "--scenes", "3", "--repeat", "1", "--profile",
                       "--top", "3", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "pdms-score end to end" in text and "CPU time of the process" in text and "--trajectories" in text
    figures = json.loads(out.read_text())["figures"]
    assert figures["scenes"] == 3 and figures["e2e_cpu_ms"] > 0 and figures["e2e_wall_ms"] > 0
    assert len(figures["profile_self"]) == 3
