"""Locate a golden set ``shared/golden/<name>`` (an environment variable, or ``shared/`` inside or beside the clone).

Under CI the sets must exist (``../shared`` beside the clone): a missing set raises instead of skipping.
"""

from __future__ import annotations

import os
from pathlib import Path


def golden_dir(name: str, env: str, marker: str) -> Path | None:
    """The folder of golden set ``name`` holding the file ``marker``; None (skip) when absent outside CI."""
    candidates = [os.environ.get(env, "")]
    repo = Path(__file__).resolve().parents[2]
    candidates += [repo / "shared" / "golden" / name, repo.parent / "shared" / "golden" / name]
    for c in candidates:
        if c and (Path(c) / marker).exists():
            return Path(c)
    if os.environ.get("CI"):  # CI always has ../shared beside the clone: a missing set is a broken setup
        raise RuntimeError(f"golden set shared/golden/{name} not found (set {env})")
    return None
