"""The binary scene cache (``pdms-score --scene-cache``) and the JSON decoder behind the scenario reader.

Scenes read from the cache must equal the parsed ones exactly (arrays bit for bit, polygons' WKB, strings,
``meta``), an edited or damaged input must never be served from an old entry, and ``json_loads`` must give
exactly what ``json.loads`` gives, with or without the optional orjson.
"""

from __future__ import annotations

import gzip
import itertools
import json
import math

import numpy as np
import pytest
import shapely

import pdms.scenario as scenario_module
from pdms import load_scenarios, save_scenarios
from pdms.cli import main
from pdms.scenario import ScenarioError, json_loads, scenario_from_dict
from pdms.scene_cache import entry_path, load_scenarios_cached, read_entry

from golden_sets import golden_dir
from pdms_scenes import box, rect, road_map, scene_dict

GOLDEN = golden_dir("pdms-v1.1", "PDMS_GOLDEN_DIR", "scores.jsonl")


def _arrays_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_same(x, y) -> None:
    """Two scenarios are the same objects, field by field, to the bit."""
    X, Y = x.scene, y.scene
    assert (X.token, X.route_lane_ids, X.red_lights, X.meta, X.reference_interval_s, X.v2) == \
           (Y.token, Y.route_lane_ids, Y.red_lights, Y.meta, Y.reference_interval_s, Y.v2)
    for name in ("timestamp_us", "tire_steering_angle", "tire_steering_rate", "angular_velocity",
                 "angular_acceleration"):
        u, v = getattr(X.ego, name), getattr(Y.ego, name)
        assert u == v and type(u) is type(v), name
    for name in ("rear_axle", "velocity", "acceleration"):
        assert _arrays_equal(getattr(X.ego, name), getattr(Y.ego, name)), name
    assert _arrays_equal(X.reference_poses, Y.reference_poses) and _arrays_equal(X.centerline, Y.centerline)
    ox, oy = X.observation, Y.observation
    assert (ox.num_frames, ox.tokens, ox.types, ox.interval_s, ox.collided_track_ids, ox.polygons) == \
           (oy.num_frames, oy.tokens, oy.types, oy.interval_s, oy.collided_track_ids, oy.polygons)
    for name in ("frame", "poses", "sizes", "velocities"):
        assert _arrays_equal(getattr(ox, name), getattr(oy, name)), name
    assert [(m.token, m.type, shapely.to_wkb(m.polygon)) for m in X.map_objects] == \
           [(m.token, m.type, shapely.to_wkb(m.polygon)) for m in Y.map_objects]
    assert (x.candidate is None) == (y.candidate is None)
    if x.candidate is not None:
        assert _arrays_equal(x.candidate, y.candidate)


@pytest.fixture(scope="module")
def golden_subset(tmp_path_factory):
    if GOLDEN is None:
        pytest.skip("golden set (shared/golden/pdms-v1.1) not available")
    path = tmp_path_factory.mktemp("golden") / "first40.jsonl.gz"
    with gzip.open(GOLDEN / "scenarios.jsonl.gz", "rt") as src, gzip.open(path, "wt") as dst:
        dst.writelines(itertools.islice(src, 40))
    return path


def test_cached_golden_scenes_equal_the_parsed_ones(golden_subset, tmp_path):
    parsed = load_scenarios(golden_subset)
    first = load_scenarios_cached(golden_subset, tmp_path)  # parses and writes the entry
    entry = entry_path(tmp_path, golden_subset)
    assert entry.is_file() and list(tmp_path.iterdir()) == [entry]
    cached = read_entry(entry)
    assert cached is not None and len(cached) == len(parsed) == len(first) == 40
    for a, b, c in zip(parsed, first, cached):
        assert_same(a, b)
        assert_same(a, c)


def test_holes_red_lights_meta_and_missing_candidates_round_trip(tmp_path):
    holed = {"token": "carpark", "type": "CARPARK_AREA", "polygon": rect(10, -30, 40, -10),
             "holes": [rect(20, -25, 25, -20), rect(30, -25, 35, -20)]}
    a = scene_dict(objects=box("car", "vehicle", 20.0, -1.75, vx=5.0), map_objects=road_map([holed]), token="a")
    a["red_lights"] = [["red_light_1"], [], ["red_light_1", "red_light_2"]]
    a["meta"] = {"source": "test", "numbers": [1, 2.5, -0.0], "nested": {"x": None}}
    b = scene_dict(token="b", map_objects=[], route=[])
    del b["candidate"]
    files = tmp_path / "in.jsonl"
    save_scenarios(files, [scenario_from_dict(a), scenario_from_dict(b)])
    parsed = load_scenarios(files)
    load_scenarios_cached(files, tmp_path / "cache")
    cached = read_entry(entry_path(tmp_path / "cache", files))
    assert cached is not None and len(cached) == 2
    for x, y in zip(parsed, cached):
        assert_same(x, y)
    assert len(cached[0].scene.map_objects[-1].polygon.interiors) == 2 and cached[1].candidate is None
    with pytest.raises(ScenarioError, match="missing field candidate"):  # the parser's own error, via the cache
        load_scenarios_cached(files, tmp_path / "cache", require_candidate=True)


def test_an_edited_file_is_parsed_again_and_a_damaged_entry_is_ignored(tmp_path):
    path = tmp_path / "in.jsonl"
    save_scenarios(path, [scenario_from_dict(scene_dict(speed=10.0))])
    cache = tmp_path / "cache"
    assert load_scenarios_cached(path, cache)[0].scene.ego.velocity[0] == 10.0
    save_scenarios(path, [scenario_from_dict(scene_dict(speed=12.0))])  # same token, other content
    assert load_scenarios_cached(path, cache)[0].scene.ego.velocity[0] == 12.0
    entry = entry_path(cache, path)
    entry.write_bytes(entry.read_bytes()[:200])  # torn
    assert read_entry(entry) is None
    assert load_scenarios_cached(path, cache)[0].scene.ego.velocity[0] == 12.0
    assert read_entry(entry) is not None  # rewritten


def test_bad_files_fail_the_same_way_through_the_cache(tmp_path):
    path = tmp_path / "bad.jsonl"
    d = scene_dict()
    d["ego"]["velocity"] = [float("nan"), 0.0]
    path.write_text(json.dumps(d) + "\n")
    with pytest.raises(ScenarioError) as plain:
        load_scenarios(path)
    with pytest.raises(ScenarioError) as cached:
        load_scenarios_cached(path, tmp_path / "cache")
    assert str(plain.value) == str(cached.value) and "NaN" in str(plain.value)
    assert not list((tmp_path / "cache").glob("*.npz"))


def test_cli_scene_cache_gives_the_same_csv(golden_subset, tmp_path, capsys):
    plain, cached = tmp_path / "plain.csv", tmp_path / "cached.csv"
    assert main([str(golden_subset), "-o", str(plain), "--no-progress"]) == 0
    for _ in range(2):  # the first run writes the entry, the second reads it
        assert main([str(golden_subset), "-o", str(cached), "--no-progress", "--no-resume",
                     "--scene-cache", str(tmp_path / "c")]) == 0
    assert len(list((tmp_path / "c").glob("*.npz"))) == 1
    assert cached.read_bytes() == plain.read_bytes()
    code = main([str(golden_subset), "-o", str(cached), "--scene-cache", str(tmp_path / "c"), "--loader",
                 "pdms.scenario:load_scenarios"])
    assert code == 2 and "--scene-cache works with the default loader" in capsys.readouterr().err


EDGE_TEXTS = ["1e400", "-1e400", "NaN", "[Infinity, -Infinity]", '{"a": 1, "a": 2}', "-0", "-0.0",
              "123456789012345678901234567890", "-9223372036854775809", "18446744073709551616",
              "9223372036854775807", '"\\ud800"', '"a\\u0000b"', "[1.0000000000000002, 5e-324, 1e-400]",
              "0.12345678901234567890123", '"tab\there"', "\ufeff{}", "[" * 5000 + "]" * 5000, "[1, 2", "",
              '{"x": [1.5, 2, "s", null, true]}', "1" + "0" * 400]


def _outcome(fn, text):
    try:
        value = fn(text)
    except RecursionError:
        return ("RecursionError",)
    except json.JSONDecodeError as exc:
        return ("JSONDecodeError", exc.msg, exc.pos)
    return ("ok", repr(value), type(value).__name__)


@pytest.mark.parametrize("with_orjson", [True, False])
def test_json_loads_is_json_loads(monkeypatch, with_orjson):
    if not with_orjson:
        monkeypatch.setattr(scenario_module, "orjson", None)
    elif scenario_module.orjson is None:
        pytest.skip("orjson is not installed")
    for text in EDGE_TEXTS:
        assert _outcome(json_loads, text) == _outcome(json.loads, text), text[:40]
    rng = np.random.default_rng(0)
    numbers = [float(v) for v in rng.standard_normal(2000) * 10.0 ** rng.integers(-300, 300, 2000)]
    floats = json.dumps({"v": numbers, "ints": [int(v) for v in rng.integers(-2**59, 2**59, 200)]})
    back = json_loads(floats)  # no 19-digit run: decoded by orjson when installed
    assert back == json.loads(floats) and all(math.copysign(1, a) == math.copysign(1, b)
                                              for a, b in zip(back["v"], numbers))
    ints = json.dumps([int(v) for v in rng.integers(-2**63, 2**63 - 1, 200, dtype=np.int64)] + [2**64, -2**70])
    assert _outcome(json_loads, ints) == _outcome(json.loads, ints)


def test_json_loads_gives_floats_with_long_fractions_to_orjson(monkeypatch):
    """repr of a small float has 19 and more digits after the point (0.0028450643497557582); such lines were sent
    to json.loads, 4x slower, and most scoring-cache lines have them."""
    if scenario_module.orjson is None:
        pytest.skip("orjson is not installed")
    text = '{"x": [0.0028450643497557582, -1.2345678901234567e-05, 0.12345678901234567890123], "n": 12}'
    expected = json.loads(text)

    def refuse(*args, **kwargs):
        raise AssertionError("json.loads called")

    rng = np.random.default_rng(1)  # long fractions at every scale: orjson must round them as Python does
    digits = ["".join(rng.choice(list("0123456789"), int(n))) for n in rng.integers(19, 80, 500)]
    numbers = "[" + ",".join(f"{int(i)}.{d}e{int(e)}" for i, d, e in
                             zip(rng.integers(0, 1000, 500), digits, rng.integers(-330, 300, 500))) + "]"
    long_fractions = json.loads(numbers)
    monkeypatch.setattr(scenario_module.json, "loads", refuse)
    assert json_loads(text) == expected
    assert [repr(v) for v in json_loads(numbers)] == [repr(v) for v in long_fractions]
    with pytest.raises(AssertionError, match="json.loads called"):  # a 19-digit integer still goes to json
        json_loads('{"n": 1234567890123456789}')
