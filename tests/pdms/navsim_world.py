"""Locate the golden set shared/golden/navsim-world (official NAVSIM v1.1 / v2.2 caches and scores).

Under CI the set must exist (``../shared`` beside the clone): a missing set raises instead of skipping.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest


def _golden_dir() -> Path | None:
    candidates = [os.environ.get("NAVSIM_WORLD_GOLDEN_DIR", "")]
    repo = Path(__file__).resolve().parents[2]
    candidates += [repo / "shared" / "golden" / "navsim-world", repo.parent / "shared" / "golden" / "navsim-world"]
    for c in candidates:
        if c and (Path(c) / "v1.1" / "scores.jsonl").exists():
            return Path(c)
    return None


GOLDEN = _golden_dir()
if GOLDEN is None and os.environ.get("CI"):
    raise RuntimeError("golden set shared/golden/navsim-world not found (set NAVSIM_WORLD_GOLDEN_DIR)")
needs_golden = pytest.mark.skipif(GOLDEN is None, reason="golden set (shared/golden/navsim-world) not available")
CANDIDATES = ("human", "constant_velocity")


def official_scores(version: str) -> dict[tuple[str, str], dict]:
    """(token, candidate) -> the official score line of ``<version>/scores.jsonl``."""
    with open(GOLDEN / version / "scores.jsonl") as fh:
        return {(d["token"], d["candidate"]): d for d in map(json.loads, fh)}
