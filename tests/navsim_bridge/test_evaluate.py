"""pdms-eval end to end on a tiny synthetic navtest: CSV format, resume, privileged baselines, errors, workers."""
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from navsim_bridge.agent_registry import AgentLoadError, AgentSpec, resolve_agent_path
from navsim_bridge.eval_workers import LocalPool, camera_request
from navsim_bridge.evaluate import EvalConfig, EvaluationError, evaluate, format_summary_table
from navsim_bridge.evaluate_cli import main as cli_main
from pdms.csv_io import RESULT_COLUMNS

NAVSIM_HEADER = ("," + ",".join(RESULT_COLUMNS))


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    """The tiny synthetic world (4 logs, navtest = 6 scenes), without images: these agents need none. Its
    signals follow the fixed-time rule: under the clearance rule its one navtest log is a red stop (the ego slows
    to a stop at a red light while cross traffic turns into its arm beside it), where PDM-Closed scores 0.62
    (one collision, TTC 0 on four of six scenes), so the bar below would test that log's traffic rather than
    the pipeline."""
    from navsim_bridge.synth import FrameOptions, WorldConfig, write_world

    root = tmp_path_factory.getbasetemp() / "synth-tiny-noimages-fixed-time"
    if not (root / "world.json").exists():
        write_world(root, WorldConfig(n_scenes=24, seed=0, render=False, frames=FrameOptions(160, 90),
                                      signals="fixed-time"))
    return root


@pytest.fixture(scope="session")
def cv_run(world, tmp_path_factory):
    exp = tmp_path_factory.mktemp("exp")
    cfg = EvalConfig(split="navtest", agent="cv", data_root=str(world), exp_root=str(exp), progress=False, plots=1)
    return cfg, evaluate(cfg)


def test_cv_on_navtest_writes_navsims_csv(cv_run):
    cfg, result = cv_run
    text = result.csv_path.read_text().splitlines()
    assert text[0] == NAVSIM_HEADER
    frame = pd.read_csv(result.csv_path, index_col=0)
    assert list(frame["token"])[-1] == "average" and len(frame) == result.summary["scenes"] + 1 == 7
    rows = frame.iloc[:-1]
    assert rows["token"].is_unique and rows["valid"].all()
    np.testing.assert_allclose(frame.iloc[-1]["score"], rows["score"].mean())
    expected = rows["no_at_fault_collisions"] * rows["drivable_area_compliance"] * (
        5 * rows["ego_progress"] + 5 * rows["time_to_collision_within_bound"] + 2 * rows["comfort"]) / 12
    np.testing.assert_allclose(rows["score"], expected, atol=1e-9)
    assert math.isclose(result.summary["PDMS"], rows["score"].mean())
    trajs = pd.read_csv(result.out_dir / "trajectories.csv")
    assert set(trajs["token"]) == set(rows["token"]) and len(trajs) == 8 * len(rows)
    assert len(result.plots) == 2 and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in result.plots)
    table = format_summary_table({"cv": result.summary})
    assert table.splitlines()[0].split()[:7] == ["agent", "NC", "DAC", "TTC", "C", "EP", "PDMS"]


def test_resume_scores_only_missing_tokens_once(cv_run):
    cfg, first = cv_run
    lines = first.csv_path.read_text().splitlines()
    first.csv_path.write_text("\n".join(lines[:3]) + "\n")  # as if interrupted after 2 scenes
    again = evaluate(cfg)
    assert again.skipped == 2
    before = pd.read_csv(first.csv_path, index_col=0)  # rewritten by the resumed run
    assert before["token"].is_unique and len(before) == 7
    pd.testing.assert_frame_equal(before.iloc[:-1].sort_values("token").reset_index(drop=True),
                                  pd.DataFrame(first.rows).sort_values("token").reset_index(drop=True)
                                  .astype(before.dtypes.to_dict()), check_exact=False)
    other = EvalConfig(split="navtest", agent="log_replay", data_root=cfg.data_root, out=str(first.out_dir),
                       progress=False)
    with pytest.raises(EvaluationError, match="holds results of another run"):
        evaluate(other)


def test_privileged_baselines_score_high(world, cv_run, tmp_path):
    summaries = {"cv": cv_run[1].summary}
    for name in ("log_replay", "pdm_closed"):
        cfg = EvalConfig(split="navtest", agent=name, data_root=str(world), exp_root=str(tmp_path), progress=False)
        summaries[name] = evaluate(cfg).summary
    assert summaries["pdm_closed"]["valid"] == summaries["pdm_closed"]["scenes"] == 6
    # PDM-Closed sampled at 0.5 s nearly reproduces the reference it is scored against; the human is sound.
    assert summaries["pdm_closed"]["PDMS"] > 0.9
    assert summaries["log_replay"]["PDMS"] >= min(0.8, summaries["cv"]["PDMS"])


def test_two_worker_processes_give_the_same_rows(world, cv_run, tmp_path):
    cfg, first = cv_run
    result = evaluate(EvalConfig(split="navtest", agent="cv", data_root=str(world), exp_root=cfg.exp_root,
                                 out=str(tmp_path / "pool"), workers=2, batch_size=2, progress=False))
    key = lambda rows: sorted((r["token"], round(r["score"], 12)) for r in rows)  # noqa: E731
    assert key(result.rows) == key(first.rows)


def test_one_pool_runs_several_evaluations_in_the_same_processes(world, cv_run, tmp_path):
    """diffadapter-demo evaluates seven agents in one `LocalPool`: each process starts once, builds each agent at
    its first task, and an agent that cannot be built fails its own evaluation only."""
    cfg, first = cv_run
    key = lambda rows: sorted((r["token"], r["score"]) for r in rows)  # noqa: E731
    replay = evaluate(replace(cfg, agent="log_replay", out=str(tmp_path / "replay-alone"), plots=0))
    bad_checkpoint = tmp_path / "not-a-checkpoint"
    bad_checkpoint.mkdir()
    with LocalPool(2) as pool:
        cv = evaluate(replace(cfg, out=str(tmp_path / "cv"), plots=0, batch_size=2), pool=pool)
        processes = set(pool._executor._processes)
        with pytest.raises(EvaluationError, match="not-a-checkpoint"):
            evaluate(replace(cfg, agent="ego_status_mlp", checkpoint=str(bad_checkpoint), out=str(tmp_path / "mlp"),
                             plots=0), pool=pool)
        again = evaluate(replace(cfg, agent="log_replay", out=str(tmp_path / "replay"), plots=0), pool=pool)
        assert set(pool._executor._processes) == processes  # no process started again
    assert key(cv.rows) == key(first.rows) and key(again.rows) == key(replay.rows)


def test_eval_pool_benchmark_runs_both_ways(world, cv_run, tmp_path):
    """Keeps benchmarks/bench_eval_pool.py from rotting: one round each way on the session's world (no timing is
    checked); the two ways give the same rows."""
    import importlib.util

    pytest.importorskip("torch")
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_eval_pool.py"
    spec = importlib.util.spec_from_file_location("bench_eval_pool", script)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    exp = Path(cv_run[0].exp_root)
    _, own = bench._round(world, exp, tmp_path / "own", workers=2, shared=False)
    _, shared = bench._round(world, exp, tmp_path / "shared", workers=2, shared=True)
    assert own == shared and set(own) == set(bench.AGENTS) and all(len(r) == 6 for r in own.values())


def test_a_worker_limits_the_threads_of_a_torch_its_parent_module_already_imported():
    # a spawned worker re-imports its parent's main module (diffadapter-demo's imports torch) before the pool's
    # initializer runs: OMP_NUM_THREADS alone came too late, and two workers ran two threads each on two cores
    pytest.importorskip("torch")
    code = ("import torch; from navsim_bridge.eval_workers import limit_threads; limit_threads(3); "
            "import os; print(torch.get_num_threads(), os.environ['OMP_NUM_THREADS'])")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["3", "3"]


def test_agent_names_and_errors(world, tmp_path, capsys):
    assert resolve_agent_path("cv") == "diffadapter_agent.agent.baselines:ConstantVelocityAgent"
    assert resolve_agent_path("pkg.mod.Cls") == "pkg.mod:Cls"
    with pytest.raises(AgentLoadError, match="Did you mean constant_velocity"):
        resolve_agent_path("constant_velocty")
    with pytest.raises(AgentLoadError, match="takes no checkpoint"):
        AgentSpec.from_name("cv", checkpoint="x")
    assert camera_request(type("S", (), {"cam_f0": [3], "cam_b0": True})()) == (("CAM_F0", "CAM_B0"), (0, 1, 2, 3))
    code = cli_main(["--split", "navtest", "--agent", "nope", "--data-root", str(world), "--out", str(tmp_path)])
    assert code == 1 and "unknown agent 'nope'" in capsys.readouterr().err
    code = cli_main(["--split", "nosuch", "--data-root", str(world), "--out", str(tmp_path / "x")])
    assert code == 1 and "unknown split 'nosuch'" in capsys.readouterr().err


def test_ray_backend_without_ray_says_how_to_install(world, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    cfg = EvalConfig(split="navtest", agent="cv", data_root=str(world), exp_root=str(tmp_path), ray_address="local",
                     progress=False)
    with pytest.raises(EvaluationError, match="pip install"):
        evaluate(cfg)


@pytest.mark.slow
def test_ray_local_gives_the_same_table_as_one_process(cv_run, tmp_path):
    """Ray actors against the session's one-process run (`cv_run`: same split and agent, its scoring caches)."""
    pytest.importorskip("ray", reason="needs ray (pip install 'diffadapter-vla[ray]')")
    cfg, one = cv_run
    dirs = {"ray": tmp_path / "ray", "one": one.out_dir}
    assert cli_main(["--split", "navtest", "--agent", "cv", "--data-root", cfg.data_root, "--exp-root", cfg.exp_root,
                     "--no-progress", "--out", str(dirs["ray"]), "--ray", "local", "--workers", "2"]) == 0
    ours, theirs = (pd.read_csv(dirs[d] / "scores.csv", index_col=0) for d in ("ray", "one"))
    by_token = lambda frame: frame.iloc[:-1].sort_values("token").reset_index(drop=True)  # noqa: E731
    assert len(ours) == 7 and ours.iloc[:-1]["valid"].all()
    pd.testing.assert_frame_equal(by_token(ours), by_token(theirs), check_exact=True)
    pd.testing.assert_series_equal(ours.iloc[-1], theirs.iloc[-1], check_exact=False, rtol=0, atol=1e-15)
    trajs = [pd.read_csv(dirs[d] / "trajectories.csv").sort_values(["token", "step"]).reset_index(drop=True)
             for d in ("ray", "one")]
    pd.testing.assert_frame_equal(*trajs, check_exact=True)


def test_epdms_builds_v2_caches_of_its_own_and_a_folder_serves_one_metric(world, cv_run, tmp_path, capsys):
    """--metric epdms on the synthetic world: the bridge builds v2 caches in their own default folder, the CSV
    has NAVSIM v2's one-stage columns; the PDMS run's v1 folder given to an EPDMS run, and the v2 folder given
    to a PDMS run, are one-line errors."""
    from pdms.epdms import COLUMNS as EPDMS_COLUMNS

    cfg, _ = cv_run
    exp = tmp_path / "exp"
    base = ["--split", "navtest", "--agent", "cv", "--data-root", str(world), "--no-progress"]
    assert cli_main(base + ["--metric", "epdms", "--exp-root", str(exp)]) == 0
    frame = pd.read_csv(exp / "pdms_eval" / "cv-navtest-epdms" / "scores.csv", index_col=0)
    assert list(frame.columns) == list(EPDMS_COLUMNS) and frame.iloc[-1]["token"] == "average_all_frames"
    assert len(frame) == 7 and frame.iloc[:-1]["valid"].all()
    assert (exp / "metric_cache_v2" / "navtest").is_dir() and not (exp / "metric_cache").exists()
    capsys.readouterr()
    v1_folder = Path(cfg.exp_root) / "metric_cache" / "navtest"  # the v1.1 caches cv_run built
    for metric, folder, held in (("epdms", v1_folder, "pdms"), ("pdms", exp / "metric_cache_v2" / "navtest", "epdms")):
        code = cli_main(base + ["--metric", metric, "--cache-dir", str(folder), "--out", str(tmp_path / metric)])
        err = capsys.readouterr().err.strip()
        assert code == 1 and len(err.splitlines()) == 1 and f"holds {held} caches" in err, err
