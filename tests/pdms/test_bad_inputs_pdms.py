"""Bad input and faults for ``pdms-score``: every input it reads, one test per case.

Unusable input (a scene file, the trajectory file as a whole, an option, an output path, a result file to
resume from) must give exit status 2 and exactly one line ``pdms-score: error: ...`` naming the problem, with
no traceback. A problem confined to one trajectory (a row of the CSV) must not abort the run: that scene gets
an invalid row, and the problem is reported with its reason (csv_io's rule). The last tests kill the parent
of a worker pool and check that the workers die with it.

Scenes are the small hand-built ones of ``pdms_scenes.py``, so this file needs no golden set.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import pdms
from pdms.cli import main
from pdms.csv_io import read_results_csv, write_results_csv, write_trajectories
from pdms.parallel import die_with_parent

from pdms_scenes import box, candidate_straight, scene_dict

TOKENS = ("s0", "s1", "s2")
SRC = Path(pdms.__file__).resolve().parents[1]  # the sources under test, for subprocesses


def _scene(token: str = "s0", **kwargs) -> dict:
    objects = box("car", "vehicle", 30.0, -1.75, vx=8.0) if token == "s1" else ()
    return scene_dict(token=token, objects=objects, **kwargs)


def _jsonl(path: Path, scenes: list) -> Path:
    path.write_text("".join(json.dumps(s) + "\n" for s in scenes))
    return path


@pytest.fixture()
def scenes(tmp_path) -> Path:
    return _jsonl(tmp_path / "scenes.jsonl", [_scene(t) for t in TOKENS])


@pytest.fixture()
def trajectories(tmp_path) -> Path:
    path = tmp_path / "traj.csv"
    write_trajectories(path, {t: candidate_straight(10.0) for t in TOKENS})
    return path


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv] + ["--no-progress"])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _assert_one_line_error(code: int, stderr: str, *fragments: str) -> None:
    assert code == 2, stderr
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("pdms-score: error: "), stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def _fatal(capsys, tmp_path, *argv, fragments: tuple[str, ...]) -> None:
    out = tmp_path / "out" / "res.csv"
    code, _, stderr = _run(capsys, *argv, "--out", out)
    _assert_one_line_error(code, stderr, *fragments)
    assert not out.exists()


def _corrupt_deflate(data: bytes) -> bytes:
    """A gzip file whose header is fine but whose deflate stream is not (zlib.error when read)."""
    packed = bytearray(gzip.compress(data))
    packed[10:30] = b"\xff" * 20  # the first block header becomes the reserved block type 3
    return bytes(packed)


def _deep(depth: int = 200_000) -> str:
    return "[" * depth + "]" * depth


def _changed(change) -> dict:
    d = _scene("s0")
    change(d)
    return d


# ------------------------------------------------------------------------------------------- scene files


def _write_bytes(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


SCENE_FILE_CASES = {  # name -> (make the SCENES argument in tmp_path, fragments of the message)
    "missing_path": (lambda d: d / "nope.jsonl", ("nope.jsonl", "no such file or directory")),
    "empty_directory": (lambda d: (d / "empty").mkdir() or d / "empty",
                        ("no .json / .jsonl / .jsonl.gz scenario files",)),
    "wrong_suffix": (lambda d: _write_bytes(d / "scenes.txt", b"{}"), ("scenes.txt", "expected a .json")),
    "empty_jsonl": (lambda d: _write_bytes(d / "e.jsonl", b""), ("no scenes found",)),
    "blank_lines_only": (lambda d: _write_bytes(d / "e.jsonl", b"\n  \n"), ("no scenes found",)),
    "invalid_json_line": (lambda d: _write_bytes(d / "b.jsonl", b"{not json\n"), ("b.jsonl:1", "invalid JSON")),
    "invalid_json_file": (lambda d: _write_bytes(d / "b.json", b"[{]"), ("b.json", "invalid JSON")),
    "corrupt_deflate_jsonl_gz": (
        lambda d: _write_bytes(d / "c.jsonl.gz", _corrupt_deflate(json.dumps(_scene()).encode() + b"\n")),
        ("c.jsonl.gz", "corrupt gzip data")),
    "not_gzip_jsonl_gz": (lambda d: _write_bytes(d / "n.jsonl.gz", b"plain text, not gzip\n"),
                          ("n.jsonl.gz", "cannot read")),
    "truncated_jsonl_gz": (
        lambda d: _write_bytes(d / "t.jsonl.gz", gzip.compress(json.dumps(_scene()).encode() * 3)[:-30]),
        ("t.jsonl.gz", "ends early")),
    "nested_200000_deep_jsonl": (lambda d: _write_bytes(d / "deep.jsonl", _deep().encode() + b"\n"),
                                 ("deep.jsonl:1", "nested too deeply")),
    "nested_200000_deep_json": (lambda d: _write_bytes(d / "deep.json", _deep().encode()),
                                ("deep.json", "nested too deeply")),
    "nested_200000_deep_jsonl_gz": (lambda d: _write_bytes(d / "deep.jsonl.gz", gzip.compress(_deep().encode())),
                                    ("deep.jsonl.gz:1", "nested too deeply")),
    "not_utf8": (lambda d: _write_bytes(d / "latin.jsonl", b'{"token": "caf\xe9"}\n'), ("latin.jsonl", "UTF-8")),
    "json_array_of_numbers": (lambda d: _write_bytes(d / "nums.json", b"[1, 2]"),
                              ("nums.json[0]", "expected a JSON object, got int")),
    "missing_field": (lambda d: _jsonl(d / "m.jsonl", [_changed(lambda s: s["ego"].pop("velocity"))]),
                      ("m.jsonl:1", "missing field ego.velocity")),
    "missing_token": (lambda d: _jsonl(d / "m.jsonl", [_changed(lambda s: s.pop("token"))]),
                      ("missing field token",)),
    "nan_ego_coordinate": (lambda d: _jsonl(d / "n.jsonl", [_changed(lambda s: s["ego"]["rear_axle"].__setitem__(0, math.nan))]),
                           ("ego.rear_axle[0] is NaN",)),
    "inf_reference_pose": (lambda d: _jsonl(d / "n.jsonl", [_changed(lambda s: s["pdm_reference"]["poses"][3].__setitem__(1, math.inf))]),
                           ("pdm_reference.poses[3][1] is Inf",)),
    "nan_object_pose": (lambda d: _jsonl(d / "n.jsonl", [_changed(lambda s: s["observation"]["frames"].__setitem__(
        4, [{"token": "c", "type": "vehicle", "pose": [1.0, math.nan, 0.0], "size": [4, 2, 1.5]}]))]),
                        ("observation.frames[4][0].pose[1] is NaN",)),
    "nan_map_vertex": (lambda d: _jsonl(d / "n.jsonl", [_changed(lambda s: s["map"][0]["polygon"][2].__setitem__(0, math.nan))]),
                       ("map[0].polygon[2][0] is NaN",)),
    "string_instead_of_number": (lambda d: _jsonl(d / "s.jsonl", [_changed(lambda s: s["centerline"][5].__setitem__(0, "1.5"))]),
                                 ("centerline[5][0] must be a number, got '1.5'",)),
    "boolean_instead_of_number": (lambda d: _jsonl(d / "s.jsonl", [_changed(lambda s: s["observation"]["frames"].__setitem__(
        0, [{"token": "c", "type": "vehicle", "pose": [1.0, 2.0, True], "size": [4, 2, 1.5]}]))]),
                                  ("observation.frames[0][0].pose[2] must be a number, got True",)),
    "integer_beyond_float_range": (lambda d: _write_bytes(d / "big.jsonl", json.dumps(_scene()).replace(
        '"velocity": [10.0, 0.0]', '"velocity": [1' + "0" * 400 + ', 0.0]').encode() + b"\n"),
                                   ("ego.velocity[0] is too large",)),
    "deeply_nested_pose": (lambda d: _jsonl(d / "n.jsonl", [_changed(lambda s: s["observation"]["frames"].__setitem__(
        0, [{"token": "c", "type": "vehicle", "pose": json.loads(_deep(600)), "size": [4, 2, 1.5]}]))]),
                           ("observation.frames[0][0].pose must have length 3, got 1",)),
    "wrong_frame_count": (lambda d: _jsonl(d / "f.jsonl", [_changed(lambda s: s["observation"]["frames"].pop())]),
                          ("observation.frames must have 51 entries, got 50",)),
    "unknown_object_type": (lambda d: _jsonl(d / "u.jsonl", [_changed(lambda s: s["observation"]["frames"].__setitem__(
        0, [{"token": "c", "type": "spaceship", "pose": [1.0, 2.0, 0.0], "size": [4, 2, 1.5]}]))]),
                            ("type 'spaceship' is not one of",)),
    "token_twice_in_a_frame": (lambda d: _jsonl(d / "u.jsonl", [_changed(lambda s: s["observation"]["frames"].__setitem__(
        0, [{"token": "c", "type": "vehicle", "pose": [1.0, 2.0, 0.0], "size": [4, 2, 1.5]}] * 2))]),
                               ("token 'c' appears twice in frame 0",)),
    "wrong_object_size_length": (lambda d: _jsonl(d / "u.jsonl", [_changed(lambda s: s["observation"]["frames"].__setitem__(
        0, [{"token": "c", "type": "vehicle", "pose": [1.0, 2.0, 0.0], "size": [4]}]))]),
                                 ("frames[0][0].size must have length 3, got 1",)),
    "map_polygon_with_two_vertices": (lambda d: _jsonl(d / "p.jsonl", [_changed(lambda s: s["map"][0].__setitem__("polygon", [[0, 0], [1, 1]]))]),
                                      ("map[0].polygon must have at least 3 entries, got 2",)),
    "duplicate_map_token": (lambda d: _jsonl(d / "p.jsonl", [_changed(lambda s: s["map"].append(dict(s["map"][0])))]),
                            ("map[3].token 'rb' is not unique",)),
    "candidate_with_seven_poses": (lambda d: _jsonl(d / "c.jsonl", [_changed(lambda s: s["candidate"]["poses"].pop())]),
                                   ("candidate.poses must have 8 entries, got 7",)),
    "unknown_format_tag": (lambda d: _jsonl(d / "f.jsonl", [_changed(lambda s: s.__setitem__("format", "other"))]),
                           ("format is 'other'",)),
    "duplicate_scene_token": (lambda d: _jsonl(d / "dup.jsonl", [_scene("s0"), _scene("s0")]), ("token s0 appears twice",)),
    "reserved_average_token": (lambda d: _jsonl(d / "avg.jsonl", [_scene("average")]),
                               ("token 'average' is reserved",)),
}


@pytest.mark.parametrize("case", sorted(SCENE_FILE_CASES))
def test_bad_scene_file(tmp_path, capsys, case):
    make, fragments = SCENE_FILE_CASES[case]
    _fatal(capsys, tmp_path, make(tmp_path), fragments=fragments)


def test_same_token_in_two_scene_files(tmp_path, capsys, scenes):
    other = _jsonl(tmp_path / "other.jsonl", [_scene("s2")])
    _fatal(capsys, tmp_path, scenes, other, fragments=("token s2 appears twice", "scenes.jsonl"))


def test_scene_path_that_is_not_readable_as_a_file(tmp_path, capsys):
    weird = tmp_path / "dir.jsonl"
    weird.mkdir()  # a directory named like a file, holding nothing usable
    _fatal(capsys, tmp_path, weird, fragments=("dir.jsonl", "no .json / .jsonl / .jsonl.gz scenario files"))


# ------------------------------------------------------------------------------ trajectory file (whole)


TRAJECTORY_FILE_CASES = {  # name -> (write the file into tmp_path, fragments)
    "missing": (lambda d: d / "missing.csv", ("missing.csv: trajectory file not found",)),
    "directory": (lambda d: (d / "tdir").mkdir() or d / "tdir", ("tdir is a directory",)),
    "empty": (lambda d: _write_bytes(d / "t.csv", b""), ("t.csv: trajectory file is empty",)),
    "header_only_blank": (lambda d: _write_bytes(d / "t.csv", b"\n\n"), ("trajectory file is empty",)),
    "unknown_header": (lambda d: _write_bytes(d / "t.csv", b"id,a,b\n1,2,3\n"), ("t.csv: header is neither",)),
    "long_form_missing_heading": (lambda d: _write_bytes(d / "t.csv", b"token,step,x,y\ns0,1,1,0\n"),
                                  ("closest: long form", "missing heading")),
    "misspelt_column": (lambda d: _write_bytes(d / "t.csv", b"token,step,x,y,headng\n"), ("unexpected 'headng'",)),
    "duplicate_header_column": (lambda d: _write_bytes(d / "t.csv", b"token,step,x,x,heading\n"),
                                ("duplicate header column(s) x",)),
    "corrupt_deflate_csv_gz": (lambda d: _write_bytes(d / "t.csv.gz", _corrupt_deflate(b"token,step,x,y,heading\n" * 50)),
                               ("t.csv.gz", "corrupt gzip data")),
    "not_gzip_csv_gz": (lambda d: _write_bytes(d / "t.csv.gz", b"token,step,x,y,heading\n"),
                        ("t.csv.gz", "cannot read trajectory file")),
    "truncated_csv_gz": (lambda d: _write_bytes(d / "t.csv.gz", gzip.compress(b"token,step,x,y,heading\n" * 99)[:-12]),
                         ("t.csv.gz", "ends early")),
    "not_utf8": (lambda d: _write_bytes(d / "t.csv", b"token,step,x,y,heading\ncaf\xe9,1,1,1,1\n"), ("not UTF-8",)),
}


@pytest.mark.parametrize("case", sorted(TRAJECTORY_FILE_CASES))
def test_unusable_trajectory_file(tmp_path, capsys, scenes, case):
    make, fragments = TRAJECTORY_FILE_CASES[case]
    _fatal(capsys, tmp_path, scenes, "--trajectories", make(tmp_path), fragments=fragments)


# ------------------------------------------------------------------------- trajectory rows (invalid rows)


def _long_rows(token: str, poses=None) -> list[str]:
    poses = candidate_straight(10.0) if poses is None else poses
    return [f"{token},{k + 1},{x!r},{y!r},{h!r}" for k, (x, y, h) in enumerate(poses.tolist())]


def _traj(tmp_path: Path, rows: list[str], header: str = "token,step,x,y,heading") -> Path:
    path = tmp_path / "rows.csv"
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def _with(rows: list[str], index: int, text: str) -> list[str]:
    rows = list(rows)
    rows[index] = text
    return rows


GOOD = _long_rows("s0") + _long_rows("s2")
ROW_CASES = {  # name -> (rows of s1 (plus the good rows of s0 and s2), kind, fragment of the reported problem)
    "nan_coordinate": (_with(_long_rows("s1"), 2, "s1,3,nan,0.0,0.0"), "invalid_trajectory", "x is NaN"),
    "inf_coordinate": (_with(_long_rows("s1"), 4, "s1,5,1.0,-inf,0.0"), "invalid_trajectory", "y is infinite"),
    "non_numeric_value": (_with(_long_rows("s1"), 0, "s1,1,1.0,0.0,north"), "invalid_trajectory",
                          "heading is not a number: 'north'"),
    "empty_value": (_with(_long_rows("s1"), 1, "s1,2,,0.0,0.0"), "invalid_trajectory", "x is empty"),
    "seven_poses": (_long_rows("s1")[:7], "invalid_trajectory", "7 poses, expected steps 1..8 (missing 8)"),
    "nine_poses": (_long_rows("s1") + ["s1,3,1.0,0.0,0.0"], "invalid_trajectory", "duplicate step 3"),
    "step_out_of_range": (_with(_long_rows("s1"), 7, "s1,9,1.0,0.0,0.0"), "invalid_trajectory",
                          "step must be an integer in 1..8, got '9'"),
    "fractional_step": (_with(_long_rows("s1"), 7, "s1,7.5,1.0,0.0,0.0"), "invalid_trajectory",
                        "step must be an integer in 1..8"),
    "too_few_fields": (_with(_long_rows("s1"), 3, "s1,4,1.0"), "invalid_trajectory", "3 fields, header has 5"),
    "too_many_fields": (_with(_long_rows("s1"), 3, "s1,4,1.0,0.0,0.0,7"), "invalid_trajectory",
                        "6 fields, header has 5"),
    "missing_scene_trajectory": ([], "missing_trajectory", "no trajectory in rows.csv"),
}


@pytest.mark.parametrize("case", sorted(ROW_CASES))
def test_bad_trajectory_row_gives_an_invalid_row_with_its_reason(tmp_path, capsys, scenes, case):
    rows, kind, fragment = ROW_CASES[case]
    out = tmp_path / "res.csv"
    code, stdout, stderr = _run(capsys, scenes, "--trajectories", _traj(tmp_path, GOOD + rows), "--out", out)
    assert code == 0 and "Traceback" not in stderr
    result = {r["token"]: r for r in read_results_csv(out)}
    assert list(result) == list(TOKENS)  # the run went on: every scene has its row
    assert result["s0"]["valid"] and result["s2"]["valid"]
    assert not result["s1"]["valid"] and all(math.isnan(result["s1"][c]) for c in result["s1"] if c not in
                                             ("token", "valid"))
    assert fragment in stderr
    report = (tmp_path / "res.problems.csv").read_text()
    assert f"s1,{kind}," in report and fragment in report
    code, _, _ = _run(capsys, scenes, "--trajectories", _traj(tmp_path, GOOD + rows), "--out", out, "--strict",
                      "--no-resume")
    assert code == 1  # --strict turns any problem into a failing exit status


def test_duplicate_token_in_wide_form(tmp_path, capsys, scenes):
    header = "token," + ",".join(f"{c}{k}" for k in range(1, 9) for c in ("x", "y", "heading"))
    flat = ",".join(repr(v) for v in candidate_straight(10.0).reshape(-1).tolist())
    path = _traj(tmp_path, [f"s0,{flat}", f"s1,{flat}", f"s1,{flat}", f"s2,{flat}"], header=header)
    code, _, stderr = _run(capsys, scenes, "--trajectories", path, "--out", tmp_path / "res.csv")
    assert code == 0 and "duplicate token (first on line 3)" in stderr
    rows = {r["token"]: r for r in read_results_csv(tmp_path / "res.csv")}
    assert rows["s0"]["valid"] and not rows["s1"]["valid"] and rows["s2"]["valid"]


def test_unknown_token_gets_no_row_but_a_problem(tmp_path, capsys, scenes):
    path = _traj(tmp_path, GOOD + _long_rows("s1") + _long_rows("ghost"))
    code, _, stderr = _run(capsys, scenes, "--trajectories", path, "--out", tmp_path / "res.csv")
    assert code == 0 and "token ghost: trajectory given, but no such scene" in stderr
    assert [r["token"] for r in read_results_csv(tmp_path / "res.csv")] == list(TOKENS)
    assert "ghost,unknown_token," in (tmp_path / "res.problems.csv").read_text()


def test_row_without_token_is_reported(tmp_path, capsys, scenes):
    path = _traj(tmp_path, GOOD + _long_rows("s1") + [",1,1.0,0.0,0.0"])
    code, _, stderr = _run(capsys, scenes, "--trajectories", path, "--out", tmp_path / "res.csv")
    assert code == 0 and "token is empty" in stderr
    assert ",unnamed_row," in (tmp_path / "res.problems.csv").read_text()


def test_trajectory_for_the_reserved_average_token_is_unknown(tmp_path, capsys, scenes):
    path = _traj(tmp_path, GOOD + _long_rows("s1") + _long_rows("average"))
    code, _, stderr = _run(capsys, scenes, "--trajectories", path, "--out", tmp_path / "res.csv")
    assert code == 0 and "token average: trajectory given, but no such scene" in stderr
    assert [r["token"] for r in read_results_csv(tmp_path / "res.csv")] == list(TOKENS)


# -------------------------------------------------------------------------------------- config overrides


CONFIG_CASES = {  # name -> (options, fragments)
    "progress_weight_nan": (["--set", "progress_weight=nan"], ("progress_weight must be finite, got nan",)),
    "ep_weight_inf": (["--ep-weight", "inf"], ("progress_weight must be finite, got inf",)),
    "overflowing_literal": (["--set", "ttc_weight=1e400"], ("ttc_weight must be finite, got inf",)),
    "negative_weight": (["--set", "ttc_weight=-1"], ("weights must be >= 0",)),
    "all_weights_zero": (["--set", "progress_weight=0", "--set", "ttc_weight=0", "--set", "comfort_weight=0"],
                         ("positive sum",)),
    "static_collision_score_above_1": (["--set", "static_collision_score=2"],
                                       ("static_collision_score must lie in [0, 1], got 2.0",)),
    "negative_threshold": (["--set", "stopped_speed_threshold=-0.1"], ("stopped_speed_threshold must lie in",)),
    "angle_above_180": (["--set", "behind_angle_deg=270"], ("behind_angle_deg must lie in [0, 180]",)),
    "horizon_beyond_the_trajectory": (["--set", "driving_direction_horizon=1e9"],
                                      ("driving_direction_horizon must lie in [0, 4]",)),
    "violation_below_compliance": (["--set", "driving_direction_violation_threshold=1"],
                                   ("driving_direction_violation_threshold must lie in [2,",)),
    "unsupported_sampling": (["--set", "num_poses=41"], ("only the v1.1 sampling",)),
    "integer_field_given_a_float": (["--set", "num_poses=nan"], ("--set num_poses=nan: expected int",)),
    "not_a_number": (["--set", "ttc_weight=abc"], ("--set ttc_weight=abc: expected float",)),
    "unknown_field": (["--set", "no_such_field=1"], ("not a numeric PDMSConfig field",)),
    "tuple_field": (["--set", "ttc_future_steps=1"], ("ttc_future_steps: not a numeric PDMSConfig field",)),
    "missing_equals": (["--set", "ttc_weight"], ("expected NAME=VALUE",)),
    "missing_name": (["--set", "=5"], ("expected NAME=VALUE",)),
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_bad_config_override(tmp_path, capsys, scenes, case):
    options, fragments = CONFIG_CASES[case]
    _fatal(capsys, tmp_path, scenes, *options, fragments=fragments)


# ---------------------------------------------------------------------------------------------- options


def raising_loader(path):  # used through --loader test_bad_inputs_pdms:raising_loader
    raise RuntimeError("the cache server is down")


def tokenless_loader(path):
    return [object()]


OPTION_CASES = {
    "negative_workers": (["--workers", "-2"], ("--workers must be >= 0, got -2",)),
    "zero_chunk_size": (["--chunk-size", "0"], ("--chunk-size must be >= 1, got 0",)),
    "nan_flush_interval": (["--flush-every", "nan"], ("--flush-every must be a finite number",)),
    "negative_flush_interval": (["--flush-every", "-1"], ("--flush-every must be a finite number",)),
    "negative_show_problems": (["--show-problems", "-1"], ("--show-problems must be >= 0",)),
    "loader_not_importable": (["--loader", "no_such_module:load"], ("--loader no_such_module:load: cannot import",)),
    "loader_attribute_missing": (["--loader", "json:no_such_function"], ("cannot import",)),
    "loader_returns_a_non_list": (["--loader", "builtins:len"], ("cannot load scenes",)),
    "loader_raises": (["--loader", "test_bad_inputs_pdms:raising_loader"],
                      ("the scene loader raised RuntimeError: the cache server is down",)),
    "loader_items_without_token": (["--loader", "test_bad_inputs_pdms:tokenless_loader"],
                                   ("an item without a string token",)),
}


@pytest.mark.parametrize("case", sorted(OPTION_CASES))
def test_bad_option(tmp_path, capsys, scenes, case):
    options, fragments = OPTION_CASES[case]
    _fatal(capsys, tmp_path, scenes, *options, fragments=fragments)


def test_unparseable_option_value_is_argparse_usage_error(capsys, scenes):
    with pytest.raises(SystemExit) as exit_info:
        main([str(scenes), "--workers", "two"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "invalid int value: 'two'" in err and "Traceback" not in err


# ---------------------------------------------------------------------------------------------- outputs


def test_out_is_a_directory(tmp_path, capsys, scenes):
    code, _, stderr = _run(capsys, scenes, "--out", tmp_path)
    _assert_one_line_error(code, stderr, f"--out {tmp_path} is a directory")


def test_out_below_a_file(tmp_path, capsys, scenes):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, _, stderr = _run(capsys, scenes, "--out", blocker / "r.csv")
    _assert_one_line_error(code, stderr, "file")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs a non-root POSIX user")
def test_out_in_a_read_only_folder(tmp_path, capsys, scenes):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        code, _, stderr = _run(capsys, scenes, "--out", folder / "r.csv")
    finally:
        folder.chmod(0o700)
    _assert_one_line_error(code, stderr, "Permission denied")


def test_out_would_overwrite_a_scene_file(tmp_path, capsys, scenes):
    before = scenes.read_bytes()
    code, _, stderr = _run(capsys, scenes, "--out", scenes)
    _assert_one_line_error(code, stderr, "would overwrite the scene file")
    assert scenes.read_bytes() == before


def test_out_would_overwrite_the_trajectory_file(tmp_path, capsys, scenes, trajectories):
    code, _, stderr = _run(capsys, scenes, "--trajectories", trajectories, "--out", trajectories)
    _assert_one_line_error(code, stderr, "would overwrite the trajectory file")


def test_problems_report_would_overwrite_the_trajectory_file(tmp_path, capsys, scenes):
    report = tmp_path / "r.problems.csv"
    write_trajectories(report, {t: candidate_straight(10.0) for t in TOKENS})
    code, _, stderr = _run(capsys, scenes, "--trajectories", report, "--out", tmp_path / "r.csv")
    _assert_one_line_error(code, stderr, "would overwrite the trajectory file")


# ------------------------------------------------------------------------------------ resuming from OUT


@pytest.fixture()
def finished(tmp_path, capsys, scenes, trajectories) -> Path:
    """A completed run's OUT (with its run record)."""
    out = tmp_path / "res.csv"
    assert _run(capsys, scenes, "--trajectories", trajectories, "--out", out)[0] == 0
    return out


def _resume(capsys, scenes, trajectories, out, *extra) -> tuple[int, str, str]:
    return _run(capsys, scenes, "--trajectories", trajectories, "--out", out, *extra)


def test_torn_result_row_is_not_resumed_as_scored(capsys, scenes, trajectories, finished):
    text = finished.read_text()
    lines = text.splitlines(keepends=True)
    torn = "".join(lines[:2]) + lines[2][: len(lines[2]) // 2]  # killed mid-row by some other writer
    finished.write_text(torn)
    code, _, stderr = _resume(capsys, scenes, trajectories, finished)
    _assert_one_line_error(code, stderr, "cannot resume", "res.csv line 3", "torn", "--no-resume")
    assert finished.read_text() == torn  # left as it was for the user to look at
    code, _, _ = _resume(capsys, scenes, trajectories, finished, "--no-resume")
    assert code == 0 and [r["token"] for r in read_results_csv(finished)] == list(TOKENS)


def test_valid_row_with_empty_metrics_is_not_resumed(capsys, scenes, trajectories, finished):
    lines = finished.read_text().splitlines()
    lines[1] = ",".join(lines[1].split(",")[:3] + [""] * 7)  # index,token,True, then nothing
    finished.write_text("\n".join(lines) + "\n")
    code, _, stderr = _resume(capsys, scenes, trajectories, finished)
    _assert_one_line_error(code, stderr, "cannot resume", "a valid row needs a finite")


def test_result_row_with_a_non_numeric_metric(capsys, scenes, trajectories, finished):
    finished.write_text(finished.read_text().replace(",True,1.0,", ",True,one,", 1))
    code, _, stderr = _resume(capsys, scenes, trajectories, finished)
    _assert_one_line_error(code, stderr, "cannot resume", "is not a number: 'one'")


def test_result_row_with_a_bad_valid_flag(capsys, scenes, trajectories, finished):
    finished.write_text(finished.read_text().replace(",True,", ",yes,", 1))
    code, _, stderr = _resume(capsys, scenes, trajectories, finished)
    _assert_one_line_error(code, stderr, "cannot resume", "valid must be True or False, got 'yes'")


def test_result_with_a_token_twice(capsys, scenes, trajectories, finished):
    lines = finished.read_text().splitlines()
    finished.write_text("\n".join(lines[:2] + lines[1:2] + lines[2:]) + "\n")
    code, _, stderr = _resume(capsys, scenes, trajectories, finished)
    _assert_one_line_error(code, stderr, "cannot resume", "appears twice")


def test_out_that_is_not_a_result_file(tmp_path, capsys, scenes, trajectories):
    out = tmp_path / "res.csv"
    out.write_text("a,b\n1,2\n")
    code, _, stderr = _resume(capsys, scenes, trajectories, out, "--resume")
    _assert_one_line_error(code, stderr, "not a result CSV")


def test_empty_out_with_resume(tmp_path, capsys, scenes, trajectories):
    out = tmp_path / "res.csv"
    out.write_text("")
    code, _, stderr = _resume(capsys, scenes, trajectories, out, "--resume")
    _assert_one_line_error(code, stderr, "not a result CSV (the file is empty)")


def test_out_without_run_record_asks_first(tmp_path, capsys, scenes, trajectories):
    out = tmp_path / "res.csv"
    write_results_csv(out, [])
    code, _, stderr = _resume(capsys, scenes, trajectories, out)
    _assert_one_line_error(code, stderr, "has no run record", "--resume", "--no-resume")


@pytest.mark.parametrize("record", ["{broken", _deep(), "[1, 2]", ""])
def test_damaged_run_record_asks_first(capsys, scenes, trajectories, finished, record):
    (finished.parent / (finished.name + ".run")).write_text(record)
    code, _, stderr = _resume(capsys, scenes, trajectories, finished)
    _assert_one_line_error(code, stderr, "pass --resume to keep its rows")


def test_resume_keeps_rows_of_an_intact_file(capsys, scenes, trajectories, finished):
    before = read_results_csv(finished)
    code, _, stderr = _resume(capsys, scenes, trajectories, finished)
    assert code == 0 and "keeping 3 rows" in stderr
    assert read_results_csv(finished) == before


# ------------------------------------------------------------------------------------------------ faults


def _children(pid: int) -> list[int]:
    """Live (non-zombie) processes whose parent is ``pid`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc to find the workers")
def test_workers_die_when_pdms_score_is_killed(tmp_path, scenes):
    """SIGKILL of ``pdms-score --workers 2`` (scoring slowed down on purpose) must not leave its workers."""
    driver = textwrap.dedent(f"""
        import sys, time
        import pdms.parallel
        from pdms.cli import main

        def slow(pairs, **kwargs):  # a scorer that keeps the workers busy
            time.sleep(120)
            raise RuntimeError("not reached")

        pdms.parallel._default_batch_fn = lambda: slow
        sys.exit(main([{str(scenes)!r}, "--out", {str(tmp_path / 'res.csv')!r}, "--workers", "2",
                       "--chunk-size", "1", "--no-progress"]))
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")]))
    parent = subprocess.Popen([sys.executable, "-c", driver], env=env, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        workers = []
        while time.monotonic() < deadline and len(workers) < 2:
            time.sleep(0.2)
            assert parent.poll() is None, parent.stderr.read().decode()
            workers = _children(parent.pid)
        workers = [w for w in workers if _alive(w)]
        assert len(workers) >= 2, "the worker processes did not start"
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers), "workers outlived their killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        for w in _children(parent.pid):
            os.kill(w, signal.SIGKILL)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_die_with_parent_exits_when_the_parent_is_already_gone():
    pid = os.fork()
    if pid == 0:  # child: pretend to be the worker of a parent that no longer exists
        try:
            die_with_parent(parent_pid=os.getppid() + 10**6)
        finally:
            os._exit(0)  # reached only if die_with_parent did not exit: the test fails on status 0
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 1


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_die_with_parent_watchdog_notices_a_new_parent():
    """The portable fallback alone (prctl aside): the watchdog exits once getppid() changes."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read)
        grandchild = os.fork()
        if grandchild == 0:
            os.close(write)
            die_with_parent(os.getppid(), poll_s=0.05)
            import ctypes  # undo the kernel's death signal: only the watchdog may end this process

            ctypes.CDLL(None).prctl(1, 0, 0, 0, 0) if sys.platform.startswith("linux") else None
            time.sleep(30)
            os._exit(0)
        os.write(write, str(grandchild).encode())
        os._exit(0)  # the grandchild's parent ends normally: it is re-parented
    os.close(write)
    grandchild = int(os.read(read, 64).decode())
    os.close(read)
    os.waitpid(pid, 0)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _alive(grandchild):
        time.sleep(0.05)
    assert not _alive(grandchild)
