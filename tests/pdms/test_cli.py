"""`pdms-score` end to end on a few golden scenarios: output layout, problem accounting, resume, workers."""

from __future__ import annotations

import os
import gzip
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import pdms
import pdms.parallel
import pdms.results
from pdms.cli import main
from pdms.csv_io import METRIC_COLUMNS, read_results_csv, write_results_csv, write_trajectories

GOLDEN = Path(__file__).resolve().parents[3] / "shared" / "golden" / "pdms-v1.1" / "scenarios.jsonl.gz"
if not GOLDEN.exists():  # the repository may sit elsewhere; the shared folder is a sibling of it
    GOLDEN = Path(os.environ.get("PDMS_GOLDEN_DIR", "shared/golden/pdms-v1.1")) / "scenarios.jsonl.gz"
COUNT = 6
HEADER = ",token,valid," + ",".join(METRIC_COLUMNS)


@pytest.fixture(scope="module")
def scenes_file(tmp_path_factory) -> Path:
    """The first COUNT golden scenarios as a plain .jsonl file."""
    if not GOLDEN.exists():
        pytest.skip("golden set not available")
    path = tmp_path_factory.mktemp("scenes") / "scenes.jsonl"
    with gzip.open(GOLDEN, "rt") as src:
        path.write_text("".join(itertools.islice(src, COUNT)))
    return path


@pytest.fixture(scope="module")
def scenarios(scenes_file):
    return pdms.load_scenarios(scenes_file)


@pytest.fixture(scope="module")
def expected(scenarios) -> dict[str, dict]:
    """token -> row, computed with the library API."""
    rows = {}
    for item in scenarios:
        result = pdms.score(item.scene, np.asarray(item.candidate)[None])
        rows[item.scene.token] = pdms.results.result_rows(result, [item.scene.token])[0]
    return rows


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv] + ["--no-progress"])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _tokens(scenarios):
    return [s.scene.token for s in scenarios]


def test_stored_candidates_navsim_layout_and_values(tmp_path, capsys, scenes_file, scenarios, expected):
    out = tmp_path / "res.csv"
    code, stdout, _ = _run(capsys, scenes_file, "--out", out)
    assert code == 0
    lines = out.read_text().splitlines()
    assert lines[0] == HEADER
    assert len(lines) == COUNT + 2 and lines[-1].startswith(f"{COUNT},average,True,")
    rows = read_results_csv(out)
    assert [r["token"] for r in rows] == _tokens(scenarios)
    assert rows == [expected[t] for t in _tokens(scenarios)]  # exactly the API's numbers
    frame = pd.read_csv(out, index_col=0)
    for column in METRIC_COLUMNS:  # NAVSIM's average row
        assert frame[column].iloc[-1] == pytest.approx(frame[column].iloc[:-1].mean(), abs=1e-15)
    pdms_mean = np.mean([expected[t]["score"] for t in expected])
    assert f"PDMS     {pdms_mean:.4f}" in stdout and f"{COUNT} valid, 0 invalid" in stdout


@pytest.mark.parametrize("form", ["long", "wide"])
def test_trajectory_csv_gives_the_same_scores(tmp_path, capsys, scenes_file, scenarios, expected, form):
    traj = tmp_path / f"traj_{form}.csv"
    write_trajectories(traj, {s.scene.token: s.candidate for s in scenarios}, form=form)
    out = tmp_path / "res.csv"
    code, _, _ = _run(capsys, scenes_file, "--trajectories", traj, "--out", out, "--strict")
    assert code == 0
    assert read_results_csv(out) == [expected[t] for t in _tokens(scenarios)]


def test_problems_are_rows_or_reported_and_counted(tmp_path, capsys, scenes_file, scenarios, expected):
    tokens = _tokens(scenarios)
    good = {t: s.candidate for t, s in zip(tokens, scenarios)}
    nan_token, short_token, missing_token = tokens[1], tokens[3], tokens[4]
    lines = ["token,step,x,y,heading"]
    for token, poses in good.items():
        if token == missing_token:
            continue
        for step in range(1, 9):
            if token == short_token and step == 6:
                continue
            values = [repr(float(v)) for v in poses[step - 1]]
            if token == nan_token and step == 2:
                values[2] = "nan"
            lines.append(",".join([token, str(step), *values]))
    lines += [f"ghost,{k},1.0,0.0,0.0" for k in range(1, 9)]
    traj = tmp_path / "trajectories.csv"
    traj.write_text("\n".join(lines) + "\n")
    out = tmp_path / "res.csv"

    code, stdout, stderr = _run(capsys, scenes_file, "--trajectories", traj, "--out", out)
    assert code == 0
    rows = {r["token"]: r for r in read_results_csv(out)}
    assert list(rows) == tokens  # every scene has a row, the unknown token has none
    for token in (nan_token, short_token, missing_token):
        assert rows[token]["valid"] is False and all(math.isnan(rows[token][c]) for c in METRIC_COLUMNS)
    for token in set(tokens) - {nan_token, short_token, missing_token}:
        assert rows[token] == expected[token]
    assert out.read_text().splitlines()[-1].split(",")[2] == "False"  # average: valid = all(valid)

    problems = pd.read_csv(tmp_path / "res.problems.csv", keep_default_na=False)
    kinds = dict(zip(problems["token"], problems["kind"]))
    assert kinds == {nan_token: "invalid_trajectory", short_token: "invalid_trajectory",
                     missing_token: "missing_trajectory", "ghost": "unknown_token"}
    messages = " | ".join(problems["message"])
    assert f"trajectories.csv line 11 (token {nan_token}): heading is NaN" in messages
    assert f"token {short_token}): 7 poses, expected steps 1..8 (missing 6)" in messages
    assert "token ghost: trajectory given, but no such scene" in stderr
    assert f"{COUNT - 3} valid, 3 invalid" in stdout
    counts = {line.rsplit(None, 1)[0].strip(): int(line.rsplit(None, 1)[1])
              for line in stdout.splitlines() if line.startswith("    ")}
    assert counts["trajectory for an unknown token (no row)"] == 1
    assert counts["scene without a trajectory (invalid row)"] == 1
    assert counts["rejected trajectory (invalid row)"] == 2

    code, _, _ = _run(capsys, scenes_file, "--trajectories", traj, "--out", out, "--strict")
    assert code == 1  # same inputs: resumed, and --strict turns the problems into a failure


@pytest.mark.parametrize("make_args, fragment", [
    (lambda d, s: [d / "nope.jsonl"], "nope.jsonl: no such file or directory"),
    (lambda d, s: [s, "--trajectories", d / "missing.csv"], "missing.csv: trajectory file not found"),
    (lambda d, s: [s, "--trajectories", _text(d / "h.csv", "id,a,b\n1,2,3\n")], "h.csv: header is neither"),
    (lambda d, s: [_text(d / "bad.jsonl", "{not json\n")], "bad.jsonl"),
    (lambda d, s: [s, "--set", "no_such_field=1"], "not a numeric PDMSConfig field"),
    (lambda d, s: [s, "--ep-weight", "-1"], "invalid scorer configuration"),
    (lambda d, s: [s, "--workers", "-2"], "--workers must be >= 0"),
    (lambda d, s: [s, s], "appears twice"),
    (lambda d, s: [s, "--trajectories", d / "r.csv"], "would overwrite the trajectory file"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, scenes_file, make_args, fragment):
    code, stdout, stderr = _run(capsys, *make_args(tmp_path, scenes_file), "--out", tmp_path / "r.csv")
    assert code == 2
    assert stderr.startswith("pdms-score: error: ") and fragment in stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert not (tmp_path / "r.csv").exists()


def test_unwritable_output_is_one_line_and_exit_2(tmp_path, capsys, scenes_file):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, _, stderr = _run(capsys, scenes_file, "--out", blocker / "sub" / "r.csv")  # parent is a file
    assert code == 2 and stderr.startswith("pdms-score: error: ") and len(stderr.strip().splitlines()) == 1


def _text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _counting_scorer(monkeypatch, interrupt_at: int | None = None) -> list[str]:
    """Replace the batch scorer behind the CLI by pdms.score_batch plus a log of the scenes it was given;
    optionally raise KeyboardInterrupt (Ctrl-C) when it is handed scene number ``interrupt_at``."""
    calls: list[str] = []

    def scorer(pairs, **kwargs):
        for scene, _ in pairs:
            calls.append(scene.token)
            if interrupt_at is not None and len(calls) == interrupt_at:
                raise KeyboardInterrupt
        return pdms.score_batch(pairs, **kwargs)

    monkeypatch.setattr(pdms.parallel, "_default_batch_fn", lambda: scorer)
    return calls


def test_resume_after_interruption_loses_and_repeats_nothing(tmp_path, capsys, monkeypatch, scenes_file,
                                                            scenarios, expected):
    out = tmp_path / "res.csv"
    first = _counting_scorer(monkeypatch, interrupt_at=4)
    code, _, stderr = _run(capsys, scenes_file, "--out", out, "--flush-every", "3600")
    assert code == 130 and "run the same command to resume" in stderr
    assert [r["token"] for r in read_results_csv(out)] == _tokens(scenarios)[:3]  # flushed on interrupt

    second = _counting_scorer(monkeypatch)
    code, _, stderr = _run(capsys, scenes_file, "--out", out)
    assert code == 0 and "keeping 3 rows" in stderr
    assert second == _tokens(scenarios)[3:]  # only the missing ones, each once
    assert read_results_csv(out) == [expected[t] for t in _tokens(scenarios)]
    assert first[:3] + second == _tokens(scenarios)


def test_resume_from_prewritten_partial_output(tmp_path, capsys, monkeypatch, scenes_file, scenarios, expected):
    tokens = _tokens(scenarios)
    out = tmp_path / "res.csv"
    marker = {"token": tokens[2], "valid": True, **{c: 0.125 for c in METRIC_COLUMNS}}
    write_results_csv(out, [marker, expected[tokens[0]]])  # e.g. written by another tool: no run record
    code, _, stderr = _run(capsys, scenes_file, "--out", out)
    assert code == 2 and "pass --resume" in stderr

    calls = _counting_scorer(monkeypatch)
    code, _, _ = _run(capsys, scenes_file, "--out", out, "--resume")
    assert code == 0
    assert sorted(calls) == sorted(set(tokens) - {tokens[0], tokens[2]})
    rows = read_results_csv(out)
    assert [r["token"] for r in rows] == tokens  # rewritten in scene order
    assert rows[2] == marker  # kept, not rescored
    assert [r for r in rows if r["token"] != tokens[2]] == [expected[t] for t in tokens if t != tokens[2]]

    calls.clear()
    code, _, _ = _run(capsys, scenes_file, "--out", out, "--no-resume")
    assert code == 0 and calls == tokens
    assert read_results_csv(out) == [expected[t] for t in tokens]


def test_workers_give_identical_output(tmp_path, capsys, scenes_file):
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"res_{workers}.csv"
        code, _, _ = _run(capsys, scenes_file, "--out", out, "--workers", workers, "--chunk-size", "2")
        assert code == 0
        outs.append(out.read_text())
    assert outs[0] == outs[1]


def test_ep_weight_changes_the_score(tmp_path, capsys, scenes_file, scenarios):
    out = tmp_path / "res.csv"
    assert _run(capsys, scenes_file, "--out", out, "--ep-weight", "10")[0] == 0
    config = pdms.PDMSConfig(progress_weight=10.0) if hasattr(pdms, "PDMSConfig") else None
    if config is None:
        from pdms.config import PDMSConfig

        config = PDMSConfig(progress_weight=10.0)
    rows = read_results_csv(out)
    for row, item in zip(rows, scenarios):
        result = pdms.score(item.scene, np.asarray(item.candidate)[None], config=config)
        assert row["score"] == float(np.asarray(result.score)[0])


def test_python_dash_m_pdms(tmp_path, scenes_file):
    out = tmp_path / "res.csv"
    done = subprocess.run([sys.executable, "-m", "pdms", str(scenes_file), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert out.read_text().splitlines()[0] == HEADER and "PDMS" in done.stdout
    assert json.loads((tmp_path / "res.csv.run").read_text())["format"] == "pdms-score-run"


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--trajectories", "--out", "--workers", "--chunk-size", "--resume", "--no-resume",
                   "--ep-weight", "--set", "--loader", "--flush-every", "--strict", "--progress", "--show-problems",
                   "long form", "wide form", "examples:"):
        assert option in text


def test_plan_run_classifies_every_case():
    from types import SimpleNamespace

    from pdms.cli import plan_run
    from pdms.csv_io import TrajectoryProblem, TrajectorySet

    good = np.zeros((8, 3))
    scenes = [(t, SimpleNamespace(scene=f"scene-{t}", candidate=c))
              for t, c in (("a", good), ("b", None), ("c", np.zeros((7, 3))), ("d", good))]
    plan = plan_run(scenes, None)  # stored candidates
    assert [i.token for i in plan.items] == ["a", "d"] and plan.items[0].scene == "scene-a"
    assert plan.items[0].candidates.shape == (1, 8, 3)
    assert [r["token"] for r in plan.invalid_rows] == ["b", "c"]
    assert [(p.token, p.kind) for p in plan.problems] == [("b", "missing_trajectory"), ("c", "invalid_trajectory")]

    problems = [TrajectoryProblem("t.csv", 5, "d", "x is NaN"), TrajectoryProblem("t.csv", 9, None, "token is empty")]
    csv_set = TrajectorySet("t.csv", "long", {"a": good, "zz": good}, problems)
    plan = plan_run(scenes, csv_set)
    assert [i.token for i in plan.items] == ["a"]
    assert [(p.token, p.kind) for p in plan.problems] == [
        ("b", "missing_trajectory"), ("c", "missing_trajectory"), ("d", "invalid_trajectory"),
        ("zz", "unknown_token"), (None, "unnamed_row")]
    assert plan.problems[2].message == "t.csv line 5 (token d): x is NaN"
    assert plan.order == ["a", "b", "c", "d"]


def test_output_inside_the_scene_folder_still_resumes(tmp_path, capsys, scenes_file, scenarios, expected):
    folder = tmp_path / "scenes"
    folder.mkdir()
    (folder / "part.jsonl").write_text(scenes_file.read_text())
    out = folder / "res.csv"
    assert _run(capsys, folder, "--out", out)[0] == 0
    tokens = _tokens(scenarios)
    write_results_csv(out, [expected[t] for t in tokens[:2]])  # as if interrupted after two scenes
    code, _, stderr = _run(capsys, folder, "--out", out)  # run record, problems file and CSV sit in SCENES
    assert code == 0 and "keeping 2 rows" in stderr
    assert read_results_csv(out) == [expected[t] for t in tokens]
