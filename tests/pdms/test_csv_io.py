"""Trajectory CSV reading (both forms, every problem path) and NAVSIM result CSV writing."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pandas as pd
import pytest

from pdms.csv_io import (METRIC_COLUMNS, RESULT_COLUMNS, TrajectoryCSVError, format_results_csv, read_results_csv,
                         read_trajectories, write_results_csv, write_trajectories)
from pdms.results import invalid_row

LONG_HEADER = "token,step,x,y,heading\n"


def _poses(seed: float) -> np.ndarray:
    """(8, 3) poses with non-round values (repr round trip matters)."""
    k = np.arange(1, 9, dtype=np.float64)
    return np.stack([k * (2.0 + seed) / 3.0, np.sin(k * seed) / 7.0, k * 0.01 * seed - 1e-9], axis=1)


def _long_lines(token: str, poses: np.ndarray, steps=range(1, 9)) -> str:
    return "".join(f"{token},{s}," + ",".join(repr(float(v)) for v in poses[s - 1]) + "\n" for s in steps)


def _write(tmp_path, text: str, name: str = "traj.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("form", ["long", "wide"])
def test_write_read_round_trip_is_exact(tmp_path, form):
    trajectories = {"tok_a": _poses(0.3), "tok_b": _poses(1.7), "7f3e": _poses(-2.1)}
    path = tmp_path / f"t_{form}.csv"
    write_trajectories(path, trajectories, form=form)
    result = read_trajectories(path)
    assert result.form == form
    assert result.problems == []
    assert list(result.trajectories) == list(trajectories)
    for token, poses in trajectories.items():
        assert result.trajectories[token].dtype == np.float64
        np.testing.assert_array_equal(result.trajectories[token], poses)


def test_long_form_rows_in_any_order_and_columns_permuted(tmp_path):
    poses = _poses(0.9)
    x, y, h = (poses[:, j].tolist() for j in range(3))
    lines = [f"{h[s - 1]!r},{s},tok,{y[s - 1]!r},{x[s - 1]!r}\n" for s in (5, 1, 8, 2, 7, 3, 6, 4)]
    result = read_trajectories(_write(tmp_path, "Heading,STEP,token,y,x\n" + "".join(lines)))
    np.testing.assert_array_equal(result.trajectories["tok"], poses)


def test_pandas_index_column_and_float_steps_are_accepted(tmp_path):
    poses = _poses(0.4)
    frame = pd.DataFrame({"token": ["t"] * 8, "step": np.arange(1, 9, dtype=float),
                          "x": poses[:, 0], "y": poses[:, 1], "heading": poses[:, 2]})
    path = tmp_path / "navsim_style.csv"
    frame.to_csv(path)  # writes the unnamed index column and steps as 1.0, 2.0, ...
    result = read_trajectories(path)
    assert result.problems == []
    np.testing.assert_array_equal(result.trajectories["t"], poses)


def test_wide_form_with_unnamed_0_header_and_gzip(tmp_path):
    poses = _poses(1.1)
    frame = pd.DataFrame([["w", *poses.reshape(-1)]],
                         columns=["token"] + [f"{c}{k}" for k in range(1, 9) for c in ("x", "y", "heading")])
    plain = tmp_path / "wide.csv"
    frame.to_csv(plain)
    text = plain.read_text().replace(",token", "Unnamed: 0,token", 1)
    gz = tmp_path / "wide.csv.gz"
    with gzip.open(gz, "wt") as handle:
        handle.write(text)
    result = read_trajectories(gz)
    assert result.form == "wide" and result.problems == []
    np.testing.assert_array_equal(result.trajectories["w"], poses)


def test_blank_lines_and_spaces_are_tolerated(tmp_path):
    poses = _poses(0.2)
    body = _long_lines("t", poses).replace(",", ", ")
    result = read_trajectories(_write(tmp_path, LONG_HEADER + "\n" + body + "\n\n"))
    assert result.problems == []
    np.testing.assert_array_equal(result.trajectories["t"], poses)


def _single_problem(result, token):
    assert token not in result.trajectories
    problems = result.problems_of(token)
    assert len(problems) == 1, [str(p) for p in result.problems]
    return problems[0]


@pytest.mark.parametrize("value, expected", [
    ("nan", "heading is NaN"), ("NaN", "heading is NaN"), ("inf", "heading is infinite"),
    ("-Infinity", "heading is infinite"), ("abc", "heading is not a number: 'abc'"), ("", "heading is empty"),
])
def test_long_form_bad_values_name_line_column_and_token(tmp_path, value, expected):
    good = _long_lines("good", _poses(0.5))
    lines = _long_lines("bad", _poses(0.6)).splitlines()
    lines[3] = lines[3].rsplit(",", 1)[0] + "," + value  # step 4's heading
    text = LONG_HEADER + good + "\n".join(lines) + "\n"
    result = read_trajectories(_write(tmp_path, text, "trajectories.csv"))
    assert list(result.trajectories) == ["good"]
    problem = _single_problem(result, "bad")
    assert problem.line == 1 + 8 + 4
    assert str(problem) == f"trajectories.csv line 13 (token bad): {expected}"
    assert result.rejected_tokens == ["bad"]


def test_long_form_missing_poses(tmp_path):
    text = LONG_HEADER + _long_lines("short", _poses(0.1), steps=[1, 2, 3, 4, 5, 6, 8])
    problem = _single_problem(read_trajectories(_write(tmp_path, text)), "short")
    assert problem.line is None
    assert problem.message == "7 poses, expected steps 1..8 (missing 7)"


def test_long_form_duplicate_step(tmp_path):
    text = LONG_HEADER + _long_lines("dup", _poses(0.1)) + _long_lines("dup", _poses(0.2), steps=[3])
    problem = _single_problem(read_trajectories(_write(tmp_path, text)), "dup")
    assert (problem.line, problem.message) == (10, "duplicate step 3 (first on line 4)")


@pytest.mark.parametrize("step", ["0", "9", "2.5", "-1", "two"])
def test_long_form_bad_step(tmp_path, step):
    lines = _long_lines("s", _poses(0.3)).splitlines()
    lines[0] = "s," + step + "," + lines[0].split(",", 2)[2]
    problems = read_trajectories(_write(tmp_path, LONG_HEADER + "\n".join(lines) + "\n")).problems_of("s")
    assert problems[0].line == 2
    assert "step" in problems[0].message


def test_wrong_field_count_and_empty_token(tmp_path):
    text = LONG_HEADER + _long_lines("a", _poses(0.3)) + "b,1,0.0,0.0\n" + ",1,0,0,0\n"
    result = read_trajectories(_write(tmp_path, text))
    assert list(result.trajectories) == ["a"]
    assert [(p.line, p.token, p.message) for p in result.problems] == [
        (10, "b", "4 fields, header has 5"), (11, None, "token is empty")]
    assert result.rejected_tokens == ["b"]


def test_wide_form_problems(tmp_path):
    header = "token," + ",".join(f"x{k},y{k},heading{k}" for k in range(1, 9)) + "\n"

    def row(token, values):
        return token + "," + ",".join(values) + "\n"

    ok = [repr(v) for v in _poses(0.7).reshape(-1).tolist()]
    nan = list(ok)
    nan[3 * 4 + 1] = "nan"  # y5
    text = (header + row("ok", ok) + row("nan", nan) + row("short", ok[:-3]) + row("twice", ok)
            + row("twice", ok))
    result = read_trajectories(_write(tmp_path, text, "w.csv"))
    assert list(result.trajectories) == ["ok"]
    messages = {p.token: str(p) for p in result.problems}
    assert messages == {"nan": "w.csv line 3 (token nan): y5 is NaN",
                        "short": "w.csv line 4 (token short): 22 fields, header has 25",
                        "twice": "w.csv line 6 (token twice): duplicate token (first on line 5)"}


def test_one_bad_token_does_not_reject_others(tmp_path):
    text = LONG_HEADER + _long_lines("a", _poses(0.1)) + "b,1,x,0,0\n" + _long_lines("c", _poses(0.2))
    result = read_trajectories(_write(tmp_path, text))
    assert sorted(result.trajectories) == ["a", "c"]
    assert result.rejected_tokens == ["b"]


@pytest.mark.parametrize("text, fragment", [
    ("", "empty"),
    ("\n\n", "empty"),
    ("token,x,y\n", "missing step, heading"),
    ("token,step,x,y,heading,speed\n", "unexpected 'speed'"),
    ("token,step,x,y,heading,x\n", "duplicate header column(s) x"),
    ("id,x1,y1\n", "neither the long form"),
])
def test_unusable_files_raise_with_the_file_name(tmp_path, text, fragment):
    path = _write(tmp_path, text, "broken.csv")
    with pytest.raises(TrajectoryCSVError, match="broken.csv") as info:
        read_trajectories(path)
    assert fragment in str(info.value)


def test_missing_file_raises(tmp_path):
    with pytest.raises(TrajectoryCSVError, match="not found"):
        read_trajectories(tmp_path / "nope.csv")


def test_write_trajectories_rejects_wrong_shape(tmp_path):
    with pytest.raises(ValueError, match="token t: trajectory has shape \\(7, 3\\)"):
        write_trajectories(tmp_path / "x.csv", {"t": np.zeros((7, 3))})
    with pytest.raises(ValueError, match="form"):
        write_trajectories(tmp_path / "x.csv", {"t": np.zeros((8, 3))}, form="tall")


def _row(token, nc, dac, ep, ttc, c, ddc, score):
    return {"token": token, "valid": True, "no_at_fault_collisions": nc, "drivable_area_compliance": dac,
            "ego_progress": ep, "time_to_collision_within_bound": ttc, "comfort": c,
            "driving_direction_compliance": ddc, "score": score}


def test_result_csv_matches_navsim_layout(tmp_path):
    rows = [_row("a", 1.0, 1.0, 0.25, 1.0, 1.0, 1.0, 0.6875), invalid_row("b"),
            _row("c", 0.5, 1.0, 0.75, 0.0, 1.0, 0.5, 0.28125)]
    text = format_results_csv(rows)
    lines = text.splitlines()
    assert lines[0] == (",token,valid,no_at_fault_collisions,drivable_area_compliance,ego_progress,"
                        "time_to_collision_within_bound,comfort,driving_direction_compliance,score")
    assert lines[1] == "0,a,True,1.0,1.0,0.25,1.0,1.0,1.0,0.6875"
    assert lines[2] == "1,b,False,,,,,,,"
    assert lines[3] == "2,c,True,0.5,1.0,0.75,0.0,1.0,0.5,0.28125"
    assert lines[4] == "3,average,False,0.75,1.0,0.5,0.5,1.0,0.75,0.484375"
    assert len(lines) == 5

    # NAVSIM's own recipe (run_pdm_score.py) on the same rows gives the same table.
    frame = pd.DataFrame([{k: v for k, v in r.items() if r["valid"] or k in ("token", "valid")} for r in rows])
    average = frame.drop(columns=["token", "valid"]).mean(skipna=True).astype(object)
    average["token"], average["valid"] = "average", frame["valid"].all()
    frame.loc[len(frame)] = average
    path = tmp_path / "r.csv"
    write_results_csv(path, rows)
    ours = pd.read_csv(path, index_col=0)
    theirs = pd.read_csv(pd.io.common.StringIO(frame.to_csv()), index_col=0)
    assert list(ours.columns) == list(RESULT_COLUMNS)
    pd.testing.assert_frame_equal(ours, theirs[list(RESULT_COLUMNS)])


def test_result_csv_all_valid_average_and_read_back(tmp_path):
    rows = [_row("x", 1.0, 1.0, 1 / 3, 1.0, 1.0, 1.0, 0.1234567890123456), invalid_row("y")]
    rows[0]["valid"] = True
    path = tmp_path / "r.csv"
    write_results_csv(path, rows[:1])
    assert path.read_text().splitlines()[-1].startswith("1,average,True,")
    write_results_csv(path, rows)
    back = read_results_csv(path)
    assert [r["token"] for r in back] == ["x", "y"]
    assert back[0] == rows[0]  # floats survive exactly
    assert back[1]["valid"] is False and all(math.isnan(back[1][c]) for c in METRIC_COLUMNS)


def test_result_csv_with_only_invalid_rows_keeps_all_columns():
    lines = format_results_csv([invalid_row("z")]).splitlines()
    assert lines[0].count(",") == len(RESULT_COLUMNS)
    assert lines[2] == "1,average,False,,,,,,,"


def test_read_results_rejects_other_files(tmp_path):
    path = _write(tmp_path, "a,b\n1,2\n", "other.csv")
    with pytest.raises(TrajectoryCSVError, match="other.csv: not a result CSV"):
        read_results_csv(path)
