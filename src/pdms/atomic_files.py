"""Atomic file writes: a reader, or a run resumed after SIGKILL, sees the old file or the new one, never half.

The one home of the temporary-file-and-rename pattern for the three packages (pdms, navsim_bridge,
diffadapter_agent). Each write:

* goes to a temporary file of its own beside the target (unique per call, so two processes writing the same
  target never share one, and ``os.replace`` stays a rename on one file system);
* is flushed to disk (fsync) before the rename;
* gives a new file the mode a plain ``open(path, "w")`` would (0o666 less the umask), not mkstemp's 0o600;
* leaves nothing behind when the writer fails.

Directories (checkpoints) are moved into place by their own writers; this module is for single files.
"""

from __future__ import annotations

import contextlib
import functools
import os
import tempfile
from pathlib import Path
from typing import Iterator


@functools.lru_cache(maxsize=1)
def new_file_mode() -> int:
    """0o666 less the process umask, read once per process."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` for a writer that wants a file name (savefig, to_csv, sqlite,
    safetensors); when the block ends without an error it is synced and renamed onto ``path``.

    The temporary name keeps the target's suffix (``.x.3f9a.tmp.png``), so writers that pick a format from the
    name still do.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix, dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, new_file_mode())
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)  # gone already after the rename


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))
