"""The golden set shared/golden/navsim-world (official NAVSIM v1.1 / v2.2 caches and scores): where it is and
its official scores. Under CI the set must exist (see ``golden_sets``)."""

from __future__ import annotations

import json

import pytest

from golden_sets import golden_dir

GOLDEN = golden_dir("navsim-world", "NAVSIM_WORLD_GOLDEN_DIR", "v1.1/scores.jsonl")
needs_golden = pytest.mark.skipif(GOLDEN is None, reason="golden set (shared/golden/navsim-world) not available")
CANDIDATES = ("human", "constant_velocity")


def official_scores(version: str) -> dict[tuple[str, str], dict]:
    """(token, candidate) -> the official score line of ``<version>/scores.jsonl``."""
    with open(GOLDEN / version / "scores.jsonl") as fh:
        return {(d["token"], d["candidate"]): d for d in map(json.loads, fh)}


def metadata_rows(version: str) -> list[tuple[str, str, str]]:
    """(token, log, listed file name) of every cache in the golden ``<version>/metric_cache`` metadata."""
    import csv

    meta = GOLDEN / version / "metric_cache" / "metadata" / "metric_cache_metadata_node_0.csv"
    with open(meta, newline="") as fh:
        rows = [r["file_name"] for r in csv.DictReader(fh)]
    return [(name.split("/")[-2], name.split("/")[-4], name) for name in rows]


def log_tokens(version: str, log: str) -> list[str]:
    """The tokens of one log in the golden ``<version>`` folder, in metadata order."""
    return [token for token, log_name, _ in metadata_rows(version) if log_name == log]


def cache_subset(version: str, tokens, dest):
    """A NAVSIM metric-cache folder at ``dest`` listing only ``tokens`` of the golden ``<version>`` folder (its
    log folders are symbolic links to the golden ones)."""
    from pathlib import Path

    dest = Path(dest)
    (dest / "metadata").mkdir(parents=True)
    wanted = set(tokens)
    rows = [(t, log, name) for t, log, name in metadata_rows(version) if t in wanted]
    with open(dest / "metadata" / "metric_cache_metadata_node_0.csv", "w") as fh:
        fh.write("file_name\n" + "".join(f"{name}\n" for _, _, name in rows))
    for log in sorted({log for _, log, _ in rows}):
        (dest / log).symlink_to(GOLDEN / version / "metric_cache" / log, target_is_directory=True)
    return dest


def split_of_logs(dest, logs, name: str = "navtest"):
    """A split YAML at ``dest`` selecting the golden world's navtest tokens of ``logs`` only."""
    import yaml
    from pathlib import Path

    split = yaml.safe_load((GOLDEN / "world" / "splits" / "navtest.yaml").read_text())
    split["log_names"] = list(logs)
    keep = {token for token, log, _ in metadata_rows("v1.1") if log in set(logs)}
    split["tokens"] = [t for t in split["tokens"] if t in keep]
    path = Path(dest) / f"{name}.yaml"
    path.write_text(yaml.safe_dump(split))
    return path
