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
