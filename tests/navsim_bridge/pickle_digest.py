"""A digest of unpickled data that is the same under numpy 1.23 and numpy 2 (stdlib + numpy only, no project code).

Run as a script by another interpreter: ``python pickle_digest.py FILE...`` loads each file with plain
``pickle.load`` and prints ``{file: sha256}`` as JSON. Imported, :func:`digest` hashes an object already loaded.
"""
from __future__ import annotations

import hashlib
import json
import pickle
import sys

import numpy as np


def _feed(h, obj) -> None:
    if isinstance(obj, np.ndarray):
        h.update(f"nd|{obj.dtype.str}|{obj.dtype.descr}|{obj.shape}|{obj.flags.f_contiguous}|".encode())
        if obj.dtype.hasobject:
            for item in obj.ravel(order="K"):
                _feed(h, item)
        else:
            h.update(obj.tobytes(order="A"))
    elif isinstance(obj, np.generic):
        h.update(f"np|{obj.dtype.str}|".encode() + obj.tobytes())
    elif isinstance(obj, dict):
        h.update(f"dict|{type(obj).__name__}|{len(obj)}|".encode())
        for key, value in obj.items():
            _feed(h, key)
            _feed(h, value)
    elif isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj, key=repr) if isinstance(obj, (set, frozenset)) else obj
        h.update(f"{type(obj).__name__}|{len(obj)}|".encode())
        for item in items:
            _feed(h, item)
    elif isinstance(obj, np.dtype):
        h.update(f"dtype|{obj.str}|{obj.descr}|".encode())
    elif obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        h.update(f"{type(obj).__name__}|{obj!r}|".encode())
    else:
        raise TypeError(f"unexpected {type(obj).__name__} in a log")


def digest(obj) -> str:
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


if __name__ == "__main__":
    out = {}
    for path in sys.argv[1:]:
        with open(path, "rb") as handle:
            out[path] = digest(pickle.load(handle))
    print(json.dumps({"numpy": np.__version__, "digests": out}))
