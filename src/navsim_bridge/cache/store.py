"""The compact on-disk scoring cache: one gzip JSON Lines file per log, written atomically.

Layout of a cache directory::

    <cache_dir>/<log_name>.jsonl.gz     one interchange scenario (scenario-format.md) per line
    <cache_dir>/cache_format.yaml       what every scenario of the folder is: metric and format version
    <cache_dir>/failures.tsv            token, log, error of every scene that could not be cached (last run)
    <cache_dir>/cache_info.yaml         split, data split, counts, timings of the last run

The ``.jsonl.gz`` files are exactly the interchange form, so ``pdms.load_scenarios(<cache_dir>)`` and
``pdms-score`` read the directory as it is (the other files have extensions no scenario reader picks up).

One folder holds one kind of cache: NAVSIM v1.1 (``metric: pdms``, format version 1) or NAVSIM v2.2
(``metric: epdms``, format version 2). :func:`claim_format` writes ``cache_format.yaml`` when a build starts
and refuses a folder that holds the other kind, so that a v1 cache is never taken for a v2 one (or back);
folders written before the marker existed are judged by the ``format_version`` of their scenarios.
A log file is rewritten as a whole through a temporary file and ``os.replace``; an interrupted run leaves
either the previous or the new complete file, never a torn one. Floats are written with ``repr`` precision,
so a cache round-trips bit-exactly.
"""
from __future__ import annotations

import gzip
import json
import re
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Iterator

from pdms.atomic_files import atomic_write_bytes
from pdms.scenario import gc_paused, json_loads

SUFFIX = ".jsonl.gz"
FAILURES_FILE = "failures.tsv"
INFO_FILE = "cache_info.yaml"
FORMAT_FILE = "cache_format.yaml"
METRIC_OF_VERSION = {1: "pdms", 2: "epdms"}  # interchange format version -> the metric its caches serve
COMPRESS_LEVEL = 1


class CacheStoreError(ValueError):
    """A cache file is unreadable."""


def log_file(cache_dir: Path, log_name: str) -> Path:
    return Path(cache_dir) / f"{log_name}{SUFFIX}"


def encode(scenario: dict[str, Any]) -> str:
    """One JSON line (no newline) of an interchange scenario."""
    return json.dumps(scenario, separators=(",", ":"), allow_nan=False)


def write_log(cache_dir: Path, log_name: str, scenarios: Iterable[dict[str, Any] | str]) -> Path:
    """Atomically (re)write the cache file of one log from interchange dicts or already encoded lines."""
    lines = "".join((s if isinstance(s, str) else encode(s)) + "\n" for s in scenarios)
    # mtime=0: identical content gives identical bytes; level 1: ~3x faster than 6, ~15 % larger
    data = gzip.compress(lines.encode("utf-8"), compresslevel=COMPRESS_LEVEL, mtime=0)
    path = log_file(cache_dir, log_name)
    atomic_write_bytes(path, data)
    return path


@contextmanager
def _reading(path: Path, *bad_line: type[Exception]) -> Iterator[None]:
    """Any failure to read the cache file `path` as one CacheStoreError naming it; `bad_line`: further exception
    types that mean a line is not what it should be."""
    try:
        yield
    except FileNotFoundError:
        raise CacheStoreError(f"cache file {path} does not exist") from None
    except IsADirectoryError:
        raise CacheStoreError(f"cache file {path} is a directory, not a file") from None
    except (OSError, EOFError, zlib.error, json.JSONDecodeError, UnicodeDecodeError, *bad_line) as err:
        raise CacheStoreError(f"cache file {path} is corrupt ({type(err).__name__}: {err})") from None


def read_log_lines(path: Path) -> dict[str, str]:
    """Token -> encoded line of one cache file (raises CacheStoreError on corruption)."""
    path = Path(path)
    with _reading(path, KeyError, TypeError):
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            lines = [line.rstrip("\n") for line in handle if line.strip()]
        return {json.loads(line)["token"]: line for line in lines}


def read_log(path: Path) -> list[dict[str, Any]]:
    """All scenarios of one cache file (raises CacheStoreError naming the file on corruption)."""
    path = Path(path)
    with _reading(path):
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            lines = [line for line in handle if line.strip()]
        with gc_paused():  # each line is a tree of dicts and lists without cycles: nothing for the collector
            return [json_loads(line) for line in lines]


def cache_files(cache_dir: Path) -> list[Path]:
    cache_dir = Path(cache_dir)
    if not cache_dir.is_dir():
        return []
    return sorted(p for p in cache_dir.iterdir() if p.name.endswith(SUFFIX) and not p.name.startswith("."))


def iter_cache(cache_dir: Path) -> Iterator[dict[str, Any]]:
    """Every cached scenario of a directory, log by log."""
    for path in cache_files(cache_dir):
        yield from read_log(path)


def _check_folder(cache_dir: Path) -> None:
    """CacheStoreError when ``cache_dir`` exists and is not a directory."""
    if Path(cache_dir).exists() and not Path(cache_dir).is_dir():
        raise CacheStoreError(f"scoring-cache folder {cache_dir} is not a directory")


def cached_tokens(cache_dir: Path, log_name: str, strict: bool = False) -> dict[str, dict[str, Any]]:
    """Token -> interchange dict of one log's cache file; empty when absent, or unreadable unless ``strict``.

    ``strict``: a cache file that exists but cannot be read (corrupt, truncated, a directory, lines that are not
    scenarios) raises :class:`CacheStoreError` naming it, and so does a ``cache_dir`` that is not a directory.
    """
    if strict:
        _check_folder(cache_dir)
    path = log_file(cache_dir, log_name)
    if not path.exists():
        return {}
    try:
        scenarios = read_log(path)
        return {s["token"]: s for s in scenarios}
    except (KeyError, TypeError):
        if strict:
            raise CacheStoreError(f"cache file {path} is corrupt (a line is not a scenario with a token)") from None
        return {}
    except CacheStoreError:
        if strict:
            raise
        return {}


# how this package and pdms write a scenario's first keys; a line that starts otherwise is decoded in full
_LEADING_TOKEN = re.compile(r'\{"format":"navsim-pdm-scenario","format_version":\d+,"token":"([0-9A-Za-z_.:-]+)",')


def read_log_tokens(path: Path) -> frozenset[str]:
    """The tokens of one cache file without decoding its scenarios (raises CacheStoreError on corruption).

    Decoding a scenario takes ~20 ms (its map), so listing the tokens of NAVSIM's navtest would take minutes; the
    token is read from a line's first bytes when they are the writers' own, and decoded otherwise. What follows
    the token is checked when the scenario is read (`read_log`).
    """
    path = Path(path)
    with _reading(path, KeyError, TypeError):
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            tokens = []
            for line in handle:
                if not line.strip():
                    continue
                leading = _LEADING_TOKEN.match(line)
                tokens.append(leading.group(1) if leading else json.loads(line)["token"])
        return frozenset(tokens)


_TOKENS: dict[tuple[int, int], tuple[tuple[int, int], frozenset[str]]] = {}  # (dev, inode) -> (size, mtime), tokens


def log_tokens(cache_dir: Path, log_name: str, strict: bool = False) -> frozenset[str]:
    """The tokens of one log's cache file (as :func:`cached_tokens` reads them; empty when absent).

    Remembered per file until it changes (inode, size, mtime; a rewrite replaces the inode): an evaluation, a
    demo or an RFT run asks again for the same folder.
    """
    path = log_file(cache_dir, log_name)
    try:
        stat = path.stat()
    except (FileNotFoundError, NotADirectoryError):
        if strict:
            _check_folder(cache_dir)
        return frozenset()
    identity, version = (stat.st_dev, stat.st_ino), (stat.st_size, stat.st_mtime_ns)
    known = _TOKENS.get(identity)
    if known is not None and known[0] == version:
        return known[1]
    try:
        tokens = read_log_tokens(path)
    except CacheStoreError:
        if strict:
            raise
        return frozenset()  # unreadable: its tokens count as missing (not remembered: strict must still raise)
    _TOKENS[identity] = (version, tokens)
    return tokens


def cached_lines(cache_dir: Path, log_name: str) -> dict[str, str]:
    """Token -> encoded JSON line of one log's cache file; empty when absent or unreadable (it is then rebuilt)."""
    path = log_file(cache_dir, log_name)
    if not path.exists():
        return {}
    try:
        return read_log_lines(path)
    except CacheStoreError:
        return {}


def read_token(cache_dir: Path, token: str, log_name: str | None = None) -> dict[str, Any]:
    """One cached scenario; with ``log_name`` only that log's file is opened."""
    paths = [log_file(cache_dir, log_name)] if log_name else cache_files(cache_dir)
    for path in paths:
        if path.exists():
            for scenario in read_log(path):
                if scenario.get("token") == token:
                    return scenario
    raise KeyError(f"token {token!r} is not in the cache {cache_dir}")


def write_failures(cache_dir: Path, failures: list[tuple[str, str, str]]) -> Path:
    """``failures.tsv`` with a header; one ``token  log  error`` row per failed scene."""
    rows = ["token\tlog_name\terror"]
    for token, log_name, error in failures:
        rows.append("\t".join([token, log_name, " ".join(error.split())]))
    path = Path(cache_dir) / FAILURES_FILE
    atomic_write_bytes(path, ("\n".join(rows) + "\n").encode("utf-8"))
    return path


def write_info(cache_dir: Path, info: dict[str, Any]) -> Path:
    import yaml

    path = Path(cache_dir) / INFO_FILE
    atomic_write_bytes(path, yaml.safe_dump(info, sort_keys=False).encode("utf-8"))
    return path


def _first_scenario_version(path: Path) -> int | None:
    """``format_version`` of the first scenario of a cache file (1 when absent); None when unreadable or empty."""
    try:
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            line = handle.readline()
        return int(json.loads(line).get("format_version", 1)) if line.strip() else None
    except (OSError, EOFError, zlib.error, json.JSONDecodeError, UnicodeDecodeError, AttributeError, TypeError,
            ValueError):
        return None  # an unreadable file is rebuilt; it says nothing about the folder


def folder_metric(cache_dir: Path) -> str | None:
    """The metric (``"pdms"`` or ``"epdms"``) whose caches ``cache_dir`` holds; None for a folder without caches.

    ``cache_format.yaml`` when present, else the format version of the cache files' first scenarios (folders
    from before the marker); scenarios of two versions in one folder are a :class:`CacheStoreError`.
    """
    import yaml

    marker = Path(cache_dir) / FORMAT_FILE
    if marker.is_file():
        try:
            info = yaml.safe_load(marker.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
            raise CacheStoreError(f"{marker} is unreadable ({type(err).__name__}); delete it if the folder is "
                                  f"yours") from None
        metric = info.get("metric") if isinstance(info, dict) else None
        if metric not in METRIC_OF_VERSION.values():
            raise CacheStoreError(f"{marker} names no known metric (got {metric!r}; expected pdms or epdms)")
        return metric
    versions = {v for v in map(_first_scenario_version, cache_files(cache_dir)) if v is not None}
    unknown = versions - set(METRIC_OF_VERSION)
    if unknown:
        raise CacheStoreError(f"scoring-cache folder {cache_dir} holds scenarios of format version "
                              f"{sorted(unknown)[0]}, which this bridge does not write")
    if len(versions) > 1:
        raise CacheStoreError(f"scoring-cache folder {cache_dir} mixes format versions 1 and 2 (NAVSIM v1.1 and v2.2 "
                              f"caches); keep one kind per folder")
    return METRIC_OF_VERSION[versions.pop()] if versions else None


def check_format(cache_dir: Path, metric: str) -> None:
    """Raise :class:`CacheStoreError` when ``cache_dir`` holds caches of another metric than ``metric``."""
    found = folder_metric(cache_dir) if Path(cache_dir).is_dir() else None
    if found is not None and found != metric:
        version = {m: v for v, m in METRIC_OF_VERSION.items()}
        raise CacheStoreError(
            f"scoring-cache folder {cache_dir} holds {found} caches (format version {version[found]}), not {metric} "
            f"caches (format version {version[metric]}); use another cache folder for {metric}")


def claim_format(cache_dir: Path, metric: str, format_version: int) -> None:
    """:func:`check_format`, then record the folder's metric in ``cache_format.yaml`` (once)."""
    import yaml

    check_format(cache_dir, metric)
    marker = Path(cache_dir) / FORMAT_FILE
    if not marker.is_file():
        text = yaml.safe_dump({"format": "navsim-pdm-scenario", "format_version": format_version, "metric": metric},
                              sort_keys=False)
        atomic_write_bytes(marker, text.encode("utf-8"))
