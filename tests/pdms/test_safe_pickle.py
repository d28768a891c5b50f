"""safe_pickle: hostile globals are refused unrun, numpy data round-trips, written pickles are numpy-1 loadable."""
from __future__ import annotations

import collections
import copyreg
import io
import os
import pickle
import struct
import warnings

import numpy as np
import pytest

from pdms import safe_pickle
from pdms.safe_pickle import (UnsafePickleError, dump_portable, dumps_portable, load, loads, numpy2_only_globals,
                              pickle_globals)

NUMPY2 = np.lib.NumpyVersion(np.__version__) >= "2.0.0"
# every global dump_portable may write: numpy 1.23 .. 2.x import each without a warning
PORTABLE = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"), ("numpy", "ndarray"),
    ("numpy", "dtype"), ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"),
    ("collections", "OrderedDict"),
}


def _str(text: str) -> bytes:
    """BINUNICODE opcode pushing ``text``."""
    raw = text.encode("utf-8")
    return b"X" + struct.pack("<I", len(raw)) + raw


def _payloads(marker) -> dict[str, bytes]:
    """Pickles that, loaded unrestricted, create ``marker`` (through several opcodes and nestings)."""
    command = f"touch {marker}"

    class Evil:
        def __reduce__(self):
            return os.system, (command,)

    class Exec:
        def __reduce__(self):
            return exec, (f"open({str(marker)!r}, 'w').close()",)

    return {
        "GLOBAL os.system": b"cos\nsystem\n(" + _str(command) + b"tR.",
        "INST os.system": b"(" + _str(command) + b"ios\nsystem\n.",
        "STACK_GLOBAL os.system": b"\x80\x04" + _str("os") + _str("system") + b"\x93" + _str(command) + b"\x85R.",
        "reduce, protocol 5": pickle.dumps(Evil(), protocol=5),
        "reduce, protocol 2": pickle.dumps(Evil(), protocol=2),
        "builtins.exec": pickle.dumps(Exec(), protocol=4),
        "nested after numpy data": pickle.dumps([{"a": np.arange(3.0), "anns": {"x": [Evil()]}}], protocol=5),
    }


@pytest.mark.parametrize("case", list(_payloads("x")))
def test_hostile_global_is_refused_and_not_run(case, tmp_path):
    marker = tmp_path / "pwned"
    data = _payloads(marker)[case]
    with pytest.raises(UnsafePickleError, match=r"^refuses global (os|posix|builtins)\.(system|exec) ") as info:
        loads(data)
    assert not marker.exists()
    with pytest.raises(UnsafePickleError):
        load(io.BytesIO(data))
    assert not marker.exists()
    assert isinstance(info.value, ValueError) and isinstance(info.value, pickle.UnpicklingError)
    # the payload is real: an unrestricted load runs it
    pickle.loads(data)
    assert marker.exists()


def test_refusal_names_the_global_on_one_line():
    with pytest.raises(UnsafePickleError, match=r"refuses global os\.system \(") as info:
        loads(b"cos\nsystem\n(" + _str("true") + b"tR.")
    assert (info.value.module, info.value.name) == ("os", "system")
    copied = pickle.loads(pickle.dumps(info.value))  # as a worker process hands it back
    assert type(copied) is UnsafePickleError and str(copied) == str(info.value)
    with pytest.raises(UnsafePickleError) as info:
        loads(b"\x80\x04" + _str("os\nfake") + _str("sys\rtem") + b"\x93.")
    assert "\n" not in str(info.value) and "\r" not in str(info.value) and "os\\nfake" in str(info.value)


def test_extension_codes_are_resolved_through_the_allowlist(tmp_path):
    marker = tmp_path / "pwned"
    copyreg.add_extension("os", "system", 0x7A51)
    try:
        data = b"\x80\x02" + pickle.EXT2 + struct.pack("<H", 0x7A51) + b"(" + _str(f"touch {marker}") + b"tR."
        assert pickle_globals(data) == [("os", "system")]
        with pytest.raises(UnsafePickleError, match="os.system"):
            loads(data)
    finally:
        copyreg.remove_extension("os", "system", 0x7A51)
    assert not marker.exists()


def test_persistent_ids_are_refused():
    with pytest.raises(pickle.UnpicklingError):
        loads(b"\x80\x04" + _str("id") + b"Q.")  # BINPERSID


# --------------------------------------------------------------------------------------------------------------
# Round trips

ARRAYS = {
    "float64 2-d": np.arange(12.0).reshape(3, 4) / 7,
    "float32": np.linspace(-1, 1, 5, dtype=np.float32),
    "float16": np.array([0.5, -2.0, np.inf, np.nan], dtype=np.float16),
    "big-endian float": np.arange(3, dtype=">f8"),
    "int8..uint64": np.array([-128, 0, 127], dtype=np.int8),
    "int64": np.array([[-(2**62), 2**62]], dtype=np.int64),
    "uint64": np.array([2**64 - 1], dtype=np.uint64),
    "bool": np.array([True, False, True]),
    "complex": np.array([1 + 2j, -3j], dtype=np.complex128),
    "unicode": np.array(["vehicle", "pedestrian", ""]),
    "bytes": np.array([b"ab", b"\x00\xff"]),
    "datetime": np.array(["2021-05-01T12:00:00.123456"], dtype="datetime64[us]"),
    "timedelta": np.array([1, -5], dtype="timedelta64[ms]"),
    "0-d": np.array(3.25),
    "0-d int": np.array(7, dtype=np.int32),
    "empty (0, 7)": np.zeros((0, 7)),
    "empty 1-d": np.array([], dtype=np.float64),
    "fortran order": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
    "non-contiguous view": np.arange(20.0).reshape(4, 5)[::2, 1::2],
    "3-d": np.random.default_rng(0).normal(size=(2, 3, 4)),
    "structured": np.array([(1.5, 2, "ab", [1, 2])], dtype=[("x", "<f8"), ("n", "<i4"), ("s", "U4"), ("v", "<i2", (2,))]),
    "aligned structured": np.zeros(2, dtype=np.dtype([("a", "u1"), ("b", "<f8")], align=True)),
    "object": np.array(["x", None, 3, [1, 2], {"k": 1.5}], dtype=object),
    "object 2-d with arrays": np.array([[np.arange(2.0), "s"], [None, np.float64(1.0)]], dtype=object),
}
SCALARS = [np.float64(2.5), np.float32(-1.25), np.float16(0.5), np.int8(-3), np.int64(2**40), np.uint64(2**64 - 1),
           np.bool_(True), np.complex64(1 - 1j), np.str_("vehicle"), np.bytes_(b"ab"),
           np.datetime64("2021-05-01", "D"), np.timedelta64(3, "s")]
BUILTINS = [None, True, 3, 2**100, -1.5, float("inf"), 1 + 2j, "t\u00f6ken", b"\x00\xff", (1, (2,)), [1, [2]],
            {"a": {"b": []}}, {1, 2}, frozenset({"x"}), collections.OrderedDict(b=1, a=2)]


def _assert_same(a, b, where: str) -> None:
    assert type(a) is type(b), where
    if isinstance(a, np.ndarray):
        assert a.shape == b.shape and a.flags.f_contiguous == b.flags.f_contiguous, where
        if a.dtype.byteorder == ">":  # numpy's ndarray.__setstate__ may store a non-native byte order natively
            assert b.dtype in (a.dtype, a.dtype.newbyteorder("<")) and np.array_equal(a, b), where
            return
        assert a.dtype == b.dtype, where
        if a.dtype == object:
            for x, y in zip(a.ravel(order="K"), b.ravel(order="K")):
                _assert_same(x, y, where)
        else:
            assert a.tobytes() == b.tobytes(), where
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for x, y in zip(a, b):
            _assert_same(x, y, where)
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for key in a:
            _assert_same(a[key], b[key], where)
    elif isinstance(a, np.generic):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), where
    else:
        assert a == b, where


def _zoo():
    return {"arrays": ARRAYS, "scalars": SCALARS, "builtins": BUILTINS, "dtypes": [a.dtype for a in ARRAYS.values()]}


@pytest.mark.parametrize("protocol", [3, 4, 5])
def test_portable_round_trip_through_both_loaders(protocol):
    data = dumps_portable(_zoo(), protocol=protocol)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy 2 imports no deprecated numpy.core name for these
        plain = pickle.loads(data)
        restricted = loads(data)
    for name, original in ARRAYS.items():
        _assert_same(original, plain["arrays"][name], name)
        _assert_same(original, restricted["arrays"][name], name)
    for original, a, b in zip(SCALARS + BUILTINS, plain["scalars"] + plain["builtins"],
                              restricted["scalars"] + restricted["builtins"]):
        _assert_same(original, a, repr(original))
        _assert_same(original, b, repr(original))
    assert plain["dtypes"] == restricted["dtypes"] == [a.dtype for a in ARRAYS.values()]


@pytest.mark.parametrize("protocol", [3, 4, 5])
def test_portable_pickles_name_only_numpy1_globals(protocol):
    data = dumps_portable(_zoo(), protocol=protocol)
    assert set(pickle_globals(data)) <= PORTABLE
    assert numpy2_only_globals(data) == []


@pytest.mark.skipif(not NUMPY2, reason="numpy 1.x writes no numpy._core global")
def test_plain_numpy2_pickles_are_what_the_check_catches():
    """The failure the portable writer exists for: numpy 2 names numpy._core, which numpy 1.23 cannot import."""
    assert ("numpy._core.multiarray", "_reconstruct") in numpy2_only_globals(pickle.dumps(np.zeros(3), protocol=3))
    assert ("numpy._core.numeric", "_frombuffer") in numpy2_only_globals(pickle.dumps(np.zeros(3), protocol=5))


@pytest.mark.parametrize("protocol", [3, 4, 5])
def test_restricted_loader_reads_pickles_this_numpy_writes(protocol):
    data = pickle.dumps(_zoo(), protocol=protocol)
    back = loads(data)
    for name, original in ARRAYS.items():
        _assert_same(original, back["arrays"][name], name)
    for original, got in zip(SCALARS + BUILTINS, back["scalars"] + back["builtins"]):
        _assert_same(original, got, repr(original))


def test_restricted_loader_reads_numpy1_spellings_without_warning():
    """numpy 1.x writes ``numpy.core.numeric._frombuffer`` (protocol 5); here assembled by hand, framing left out."""
    array = np.arange(6.0).reshape(2, 3)
    data = array.tobytes()
    body = (b"cnumpy.core.numeric\n_frombuffer\n(" + b"B" + struct.pack("<I", len(data)) + data
            + pickle.dumps(array.dtype, protocol=3)[2:-1] + b"K\x02K\x03\x86" + _str("C") + b"tR")
    scalar = b"cnumpy.core.multiarray\nscalar\n(" + pickle.dumps(np.dtype("f8"), protocol=3)[2:-1] + \
        b"C\x08" + np.float64(0.25).tobytes() + b"tR"
    pickled = b"\x80\x03(" + body + scalar + b"l."
    assert pickle_globals(pickled) == [("numpy.core.numeric", "_frombuffer"), ("numpy", "dtype"),
                                       ("numpy.core.multiarray", "scalar")]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got_array, got_scalar = loads(pickled)
    _assert_same(array, got_array, "array")
    _assert_same(np.float64(0.25), got_scalar, "scalar")


def test_extra_globals_map_foreign_classes_to_stand_ins():
    class StateSE2:  # stand-in for a nuplan class
        pass

    data = b"\x80\x03cnuplan.common.actor_state.state_representation\nStateSE2\n)\x81}" + _str("x") + b"K\x05sb."
    with pytest.raises(UnsafePickleError, match="nuplan.common.actor_state.state_representation.StateSE2"):
        loads(data)
    key = ("nuplan.common.actor_state.state_representation", "StateSE2")
    got = loads(data, extra_globals={key: StateSE2})
    assert type(got) is StateSE2 and got.x == 5
    with pytest.raises(UnsafePickleError, match="os.system"):
        loads(b"cos\nsystem\n(" + _str("true") + b"tR.", extra_globals={key: StateSE2})


# --------------------------------------------------------------------------------------------------------------
# What the portable writer refuses


def _top_level_function():
    return 1


@pytest.mark.parametrize("obj, named", [
    (_top_level_function, "_top_level_function"),
    (print, "builtins.print"),
    (np.float64, "numpy.float64"),
    (collections.defaultdict(list, a=[1]), "collections.defaultdict"),
    (np.ma.array([1.0, 2.0], mask=[0, 1]), "numpy.ma.MaskedArray"),
    ({"nested": [pytest.approx(1)]}, "ApproxScalar"),
])
def test_portable_writer_refuses_what_would_not_load_everywhere(obj, named, tmp_path):
    with pytest.raises(pickle.PicklingError, match=named):
        dumps_portable(obj)
    with open(tmp_path / "x.pkl", "wb") as handle:
        with pytest.raises(pickle.PicklingError):
            dump_portable({"ok": np.zeros(2), "bad": obj}, handle)
    assert (tmp_path / "x.pkl").read_bytes() == b""  # nothing half-written


@pytest.mark.skipif(not NUMPY2, reason="StringDType is numpy 2 only")
def test_portable_writer_refuses_numpy2_only_dtypes():
    with pytest.raises(pickle.PicklingError, match="numpy._core"):
        dumps_portable(np.array(["a"], dtype=np.dtypes.StringDType()))


def test_bytearray_needs_protocol_5():
    """Protocol 5 has an opcode for bytearray; 3 and 4 go through the global builtins.bytearray, not allowed."""
    assert loads(dumps_portable(bytearray(b"ab"), protocol=5)) == bytearray(b"ab")
    with pytest.raises(pickle.PicklingError, match="builtins.bytearray"):
        dumps_portable(bytearray(b"ab"), protocol=4)
    with pytest.raises(UnsafePickleError, match="builtins.bytearray"):
        loads(pickle.dumps(bytearray(b"ab"), protocol=4))


def test_portable_writer_protocols():
    assert pickle.loads(dumps_portable([1], protocol=3)) == [1]
    for protocol in (0, 2, 6):
        with pytest.raises(ValueError, match="protocols"):
            dumps_portable([1], protocol=protocol)
    assert safe_pickle.PORTABLE_PROTOCOL == 5 and dumps_portable([1])[:2] == b"\x80\x05"


# --------------------------------------------------------------------------------------------------------------
# The opcode walk


class _Recorder(pickle.Unpickler):
    def __init__(self, data):
        super().__init__(io.BytesIO(data))
        self.asked: list[tuple[str, str]] = []

    def find_class(self, module, name):
        self.asked.append((module, name))
        return super().find_class(module, name)


@pytest.mark.parametrize("protocol", [0, 2, 3, 4, 5])
def test_pickle_globals_lists_what_the_unpickler_asks_for(protocol):
    data = pickle.dumps([_zoo(), np.float32(1), np.int8(2), collections.Counter(a=1)], protocol=protocol)
    recorder = _Recorder(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        recorder.load()
    assert pickle_globals(data) == list(dict.fromkeys(recorder.asked))


def test_pickle_globals_follows_memoised_module_names():
    # "os" is memoised once and fetched back for the second STACK_GLOBAL, as picklers do for repeated modules
    data = (b"\x80\x04" + _str("os") + pickle.MEMOIZE + _str("system") + pickle.STACK_GLOBAL + pickle.BINGET + b"\x00"
            + _str("popen") + pickle.STACK_GLOBAL + pickle.TUPLE2 + pickle.STOP)
    assert pickle_globals(data) == [("os", "system"), ("os", "popen")]
    with pytest.raises(UnsafePickleError, match="os.system"):
        loads(data)


def test_pickle_globals_executes_nothing_and_rejects_garbage(tmp_path):
    marker = tmp_path / "pwned"
    for data in _payloads(marker).values():
        assert any(name in ("system", "exec") for _, name in pickle_globals(data))
    assert not marker.exists()
    with pytest.raises(ValueError):
        pickle_globals(b"\x80\x04garbage")
    with pytest.raises(ValueError):
        pickle_globals(b"t.")  # TUPLE without a mark
