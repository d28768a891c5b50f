"""Log pickles written here load in NAVSIM's environment (numpy 1.23.4, as NAVSIM pins) whatever numpy wrote them.

Two checks on a freshly written synthetic world:

* the opcode walk: no log names a ``numpy._core`` global, and every global it names is one numpy 1.23 has;
* the real thing: a venv with numpy 1.23.4 (cached under the temp dir, keyed by the numpy and Python
  versions) loads every log with plain ``pickle.load`` and digests the data to the same value as here.

Without the package index the venv test skips, except under ``CI=true``, where it fails.
"""
from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from navsim_bridge.logs import load_log
from navsim_bridge.synth import WorldConfig, write_world
from pdms.safe_pickle import dumps_portable, loads, numpy2_only_globals, pickle_globals

import pickle_digest

NAVSIM_NUMPY = "1.23.4"
DIGEST_SCRIPT = Path(pickle_digest.__file__)
# every global a portable log may name (numpy 1.23 .. 2.x import all of them, without a warning)
NUMPY1_GLOBALS = {("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
                  ("numpy", "ndarray"), ("numpy", "dtype"), ("builtins", "set"), ("builtins", "frozenset"),
                  ("builtins", "complex"), ("collections", "OrderedDict")}
# markers in pip's output that say the index could not be reached (as opposed to a real install failure)
_OFFLINE = ("NewConnectionError", "Max retries exceeded", "Temporary failure in name resolution",
            "Network is unreachable", "Name or service not known", "ConnectTimeout", "ProxyError",
            "Connection refused", "No address associated")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("portable_world")
    write_world(root, WorldConfig(n_scenes=8, seed=5, frames_per_log=16, render=False))
    logs = sorted((root / "navsim_logs").glob("*/*.pkl"))
    assert len(logs) >= 2
    return logs


def test_written_logs_name_no_numpy_core_global(world):
    for path in world:
        data = path.read_bytes()
        assert numpy2_only_globals(data) == [], path.name
        assert set(pickle_globals(data)) <= NUMPY1_GLOBALS, path.name
        assert pickle_digest.digest(load_log(path)) == pickle_digest.digest(pickle.loads(data))  # restricted = plain


def _zoo() -> dict:
    """Data beyond what logs hold: the dtypes and layouts a portable pickle must carry to numpy 1.23."""
    return {
        "float": np.arange(6.0).reshape(2, 3) / 3, "float32": np.linspace(0, 1, 4, dtype=np.float32),
        "int": np.array([-(2**40), 7]), "uint8": np.arange(5, dtype=np.uint8), "bool": np.array([True, False]),
        "complex": np.array([1 - 2j]), "unicode": np.array(["vehicle", "ego"]), "bytes": np.array([b"\x00\xff"]),
        "datetime": np.array(["2021-05-01T00:00:01"], dtype="datetime64[s]"), "0-d": np.array(2.5),
        "empty": np.zeros((0, 7)), "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "view": np.arange(20.0).reshape(4, 5)[::2, 1::2],
        "structured": np.array([(1.5, "ab", [1, 2])], dtype=[("x", "<f8"), ("s", "U3"), ("v", "<i2", (2,))]),
        "object": np.array(["x", None, np.arange(2.0)], dtype=object),
        "scalars": [np.float64(0.1), np.float32(2.5), np.int64(-3), np.bool_(True), np.str_("tok")],
        "dtype": np.dtype([("a", "<f4")]), "builtins": [(1, "a"), {2, 3}, frozenset({"b"}), 1 + 1j, None, b"x"],
    }


def _venv_python() -> Path:
    """``python`` of a venv holding numpy 1.23.4 (built once, then reused); skips or fails as the module says."""
    if sys.version_info[:2] > (3, 11):
        pytest.skip(f"numpy {NAVSIM_NUMPY} has no wheel for Python {sys.version_info.major}.{sys.version_info.minor}")
    tag = f"diffadapter-numpy-{NAVSIM_NUMPY}-py{sys.version_info.major}{sys.version_info.minor}"
    home = Path(os.environ.get("NUMPY123_VENV_DIR", tempfile.gettempdir())) / tag
    python = home / "bin" / "python"
    if _numpy_version(python) == NAVSIM_NUMPY:
        return python
    staging = Path(tempfile.mkdtemp(prefix=f"{tag}-", dir=home.parent))
    try:
        subprocess.run([sys.executable, "-m", "venv", "--clear", str(staging)], check=True, capture_output=True,
                       timeout=300)
        pip = subprocess.run(
            [str(staging / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check",
             "--retries", "1", "--timeout", "20", "--only-binary=:all:", f"numpy=={NAVSIM_NUMPY}"],
            capture_output=True, text=True, timeout=600)
        if pip.returncode != 0:
            output = pip.stdout + pip.stderr
            if any(marker in output for marker in _OFFLINE) and os.environ.get("CI", "").lower() != "true":
                pytest.skip(f"pip cannot reach the package index to install numpy=={NAVSIM_NUMPY}")
            pytest.fail(f"pip install numpy=={NAVSIM_NUMPY} failed:\n{output[-2000:]}")
        shutil.rmtree(home, ignore_errors=True)
        try:
            staging.rename(home)  # a venv's python runs from any path; a concurrent builder may win the race
        except OSError:
            pass
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    assert _numpy_version(python) == NAVSIM_NUMPY
    return python


def _numpy_version(python: Path) -> str | None:
    if not python.exists():
        return None
    done = subprocess.run([str(python), "-I", "-c", "import numpy; print(numpy.__version__)"], capture_output=True,
                          text=True)
    return done.stdout.strip() if done.returncode == 0 else None


@pytest.mark.slow
def test_numpy_1_23_loads_every_log_with_plain_pickle(world, tmp_path):
    zoo = tmp_path / "zoo.pkl"
    zoo.write_bytes(dumps_portable(_zoo()))
    files = [*world, zoo]
    expected = {str(p): pickle_digest.digest(loads(p.read_bytes())) for p in files}
    python = _venv_python()
    # -I: isolated, so neither this project nor the caller's PYTHONPATH is importable there
    done = subprocess.run([str(python), "-I", "-W", "error", str(DIGEST_SCRIPT), *map(str, files)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout)
    assert report["numpy"] == NAVSIM_NUMPY
    assert report["digests"] == expected
