"""The run log of SFT and RFT: an append-only JSON-lines file that survives SIGKILL and resumption.

One JSON object per line, each with a ``step`` (the optimizer step it describes; 0 or absent: before the first
step). Only the process that owns the run's files appends (rank 0 under torchrun; ``enabled=False`` elsewhere,
where the log reads as empty and writes nothing). A line is appended and flushed as soon as it exists, so a run
killed at any moment keeps every line up to that point.

A resumed run continues from its last checkpoint, which may be older than the last lines: :meth:`truncate_after`
drops the lines of later steps (written after that checkpoint) with an atomic rewrite (temporary file, then
``os.replace``), so a crash during the rewrite leaves either the old or the new log, and no step is ever shown
twice. The other lines keep their order.

SFT writes ``metrics.jsonl`` (train/val loss, lr, val PDMS); RFT writes ``rft_log.jsonl`` through
:class:`diffadapter_agent.training.rft.history.RFTLog`, which types its lines as step and evaluation records.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, List, Mapping

from pdms.atomic_files import atomic_write_text


class RunLog:
    """Append-only JSON-lines log at ``path``; writes only when ``enabled`` (the rank that owns the run's files)."""

    def __init__(self, path: str | os.PathLike, enabled: bool = True) -> None:
        self.path = Path(path)
        self.enabled = enabled

    def append(self, record: Mapping[str, Any]) -> None:
        """Add one line (a JSON object)."""
        if self.enabled:
            with self.path.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps(dict(record)) + "\n")

    def records(self) -> List[Dict[str, Any]]:
        """Every line, in order (empty when the file does not exist or the log is not enabled here).

        A line that is not a JSON object is a ValueError naming the file and line.
        """
        if not self.enabled or not self.path.exists():
            return []
        out: List[Dict[str, Any]] = []
        for lineno, line in enumerate(self.path.read_text(encoding="utf-8").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{self.path}:{lineno}: not valid JSON ({exc.msg})") from None
            if not isinstance(record, dict):
                raise ValueError(f"{self.path}:{lineno}: not a JSON object")
            out.append(record)
        return out

    def truncate_after(self, step: int) -> None:
        """Drop the lines of steps after ``step`` (those a resumed run is about to write again); atomic."""
        if not self.enabled or not self.path.exists():
            return
        kept = [r for r in self.records() if (r.get("step") or 0) <= step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))
