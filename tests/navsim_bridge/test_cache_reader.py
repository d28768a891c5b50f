"""`cache.reader.ScoringCache`: scenarios and scenes by token, the LRU over logs, missing caches, clear errors."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pdms"))
from pdms_scenes import scene_dict  # noqa: E402

from navsim_bridge.cache import store  # noqa: E402
from navsim_bridge.cache.reader import (MissingCacheError, ScoringCache, ScoringSceneError,  # noqa: E402
                                        check_scoring_scene)


@pytest.fixture
def cache_dir(tmp_path):
    store.write_log(tmp_path, "log-a", [scene_dict(token="a1"), scene_dict(token="a2")])
    store.write_log(tmp_path, "log-b", [scene_dict(token="b1")])
    return tmp_path


def test_scenario_and_scene_by_token(cache_dir):
    cache = ScoringCache(cache_dir, {"a1": "log-a", "a2": "log-a", "b1": "log-b"})
    assert cache.scenario("a2")["token"] == "a2"
    scene = cache.scene("b1")
    assert scene.token == "b1" and cache(scene.token).token == "b1"
    assert cache.scene("a1", "log-a").token == "a1"  # the log given instead of looked up
    assert cache.available() == {"a1", "a2", "b1"}


def test_logs_are_read_once_and_evicted_least_recently_used(cache_dir, monkeypatch):
    reads = []
    real = store.cached_tokens
    monkeypatch.setattr(store, "cached_tokens", lambda d, log, strict=False: reads.append(log) or real(d, log, strict))
    cache = ScoringCache(cache_dir, {"a1": "log-a", "a2": "log-a", "b1": "log-b"}, log_capacity=1)
    cache.scenario("a1"), cache.scenario("a2")
    assert reads == ["log-a"]
    cache.scenario("b1")
    cache.scenario("a1")
    assert reads == ["log-a", "log-b", "log-a"]  # capacity 1: log-a was evicted by log-b
    big = ScoringCache(cache_dir, {"a1": "log-a", "b1": "log-b"}, log_capacity=2)
    reads.clear()
    big.scenario("a1"), big.scenario("b1"), big.scenario("a1")
    assert reads == ["log-a", "log-b"]


def test_missing_caches_are_found_and_named(cache_dir):
    cache = ScoringCache(cache_dir, {"a1": "log-a", "a9": "log-a", "c1": "log-c"})
    assert cache.missing({"log-a": ["a1", "a9"], "log-c": ["c1"]}) == ["a9", "c1"]
    assert cache.available() == {"a1"}
    with pytest.raises(MissingCacheError, match=r"token a9 has no scoring cache in .* \(log log-a\)"):
        cache.scene("a9")
    with pytest.raises(MissingCacheError, match="token zz: its log is not known"):
        cache.scenario("zz")
    assert isinstance(MissingCacheError("x"), ValueError)  # callers that catch ValueError keep working


def test_the_tokens_of_a_cache_file_are_decoded_once_until_the_file_changes(cache_dir, monkeypatch):
    reads = []
    real = store.read_log_tokens
    monkeypatch.setattr(store, "read_log_tokens", lambda path: reads.append(path.name.split(".")[0]) or real(path))
    per_log = {"log-a": ["a1", "a2", "a3"], "log-b": ["b1"]}
    assert ScoringCache(cache_dir).missing(per_log) == ["a3"]
    assert ScoringCache(cache_dir).missing(per_log) == ["a3"]  # a new reader, a new evaluation: nothing decoded
    assert ScoringCache(cache_dir, {"a1": "log-a", "b1": "log-b"}).available() == {"a1", "b1"}
    assert sorted(reads) == ["log-a", "log-b"]
    store.write_log(cache_dir, "log-a", [scene_dict(token=t) for t in ("a1", "a2", "a3")])  # rebuilt: read again
    assert ScoringCache(cache_dir).missing(per_log) == [] and sorted(reads) == ["log-a", "log-a", "log-b"]
    assert store.log_tokens(cache_dir, "log-z") == frozenset()  # no file yet


def test_tokens_are_read_from_a_lines_first_bytes_and_decoded_when_they_are_not_the_writers(tmp_path, monkeypatch):
    plain = scene_dict(token="t-1")
    reordered = {"token": "t-2", **{k: v for k, v in scene_dict(token="t-2").items() if k != "token"}}
    escaped = scene_dict(token='t"3')
    store.write_log(tmp_path, "log", [plain, reordered, escaped])
    decoded = []
    real = store.json.loads
    monkeypatch.setattr(store.json, "loads", lambda text: decoded.append(text[:12]) or real(text))
    assert store.read_log_tokens(store.log_file(tmp_path, "log")) == {"t-1", "t-2", 't"3'}
    assert len(decoded) == 2  # the writers' own line was not decoded
    assert {s["token"] for s in store.read_log(store.log_file(tmp_path, "log"))} == {"t-1", "t-2", 't"3'}


def test_corrupt_cache_file_counts_as_missing_unless_strict(cache_dir):
    assert ScoringCache(cache_dir).missing({"log-b": ["b1"]}) == []  # its tokens are known, then it breaks
    (cache_dir / "log-b.jsonl.gz").write_bytes(b"not gzip")
    assert ScoringCache(cache_dir).missing({"log-b": ["b1"]}) == ["b1"]
    with pytest.raises(store.CacheStoreError, match="log-b.jsonl.gz is corrupt"):
        ScoringCache(cache_dir, strict=True).missing({"log-b": ["b1"]})
    with pytest.raises(store.CacheStoreError, match="is corrupt"):
        ScoringCache(cache_dir, {"b1": "log-b"}, strict=True).scene("b1")


def test_check_scoring_scene_refuses_an_empty_map(cache_dir):
    store.write_log(cache_dir, "log-e", [scene_dict(token="e1", map_objects=[])])
    cache = ScoringCache(cache_dir, {"a1": "log-a", "e1": "log-e"})
    assert check_scoring_scene(cache.scene("a1")).token == "a1"
    with pytest.raises(ScoringSceneError, match="scoring cache of e1: the map is empty"):
        check_scoring_scene(cache.scene("e1"))
