"""The project's one home for pickles: a restricted loader for untrusted files, a portable writer for ours.

Reading. A pickle is a program: each global it names is imported and may be called, so ``pickle.load`` on a
file from someone else runs whatever they chose (``os.system`` included). :func:`load` / :func:`loads` use
:class:`RestrictedUnpickler`, which resolves only the globals of :data:`DEFAULT_GLOBALS` (numpy arrays,
numpy scalars, dtypes and a few builtin containers) plus the ``extra_globals`` a caller maps to stand-ins;
any other global raises :class:`UnsafePickleError` naming it, before anything is imported or called. The
numpy reconstruction functions are accepted under both spellings, ``numpy.core.*`` (numpy 1.x writers) and
``numpy._core.*`` (numpy 2 writers), and resolve to this numpy's functions. This guards against code
execution, not against resource exhaustion: a hostile pickle can still ask for a large allocation.

Writing. numpy 2 pickles its arrays as ``numpy._core...`` globals, which numpy 1.x (NAVSIM pins 1.23.4) cannot
import. :func:`dump_portable` / :func:`dumps_portable` write every numpy global under its numpy-1 name
(``numpy.core.multiarray._reconstruct``, ``numpy.core.multiarray.scalar``, ``numpy.ndarray``, ``numpy.dtype``),
which numpy 1.23 through 2.x all import without a warning, and refuse any object that would need another
global (a class, a function, an ndarray subclass, a numpy-2-only dtype). Whatever they write, the restricted
loader reads back.

:func:`pickle_globals` lists the globals a pickle references by walking its opcodes (nothing is executed);
:func:`numpy2_only_globals` keeps those that exist only under numpy 2.
"""
from __future__ import annotations

import collections
import copyreg
import importlib
import io
import pickle
import pickletools
from types import MappingProxyType
from typing import Any, BinaryIO, Mapping

import numpy as np

__all__ = [
    "DEFAULT_GLOBALS",
    "PORTABLE_PROTOCOL",
    "UNREADABLE_PICKLE_ERRORS",
    "RestrictedUnpickler",
    "UnsafePickleError",
    "dump_portable",
    "dumps_portable",
    "load",
    "loads",
    "numpy2_only_globals",
    "pickle_globals",
]

Global = tuple[str, str]  # (module, qualname)

#: protocol :func:`dump_portable` writes by default: 5 is the highest every Python >= 3.8 reads
PORTABLE_PROTOCOL = 5
_PORTABLE_PROTOCOLS = (3, 4, 5)  # protocol 2 stores bytes through ``_codecs.encode``, a global we do not write

# numpy's private package: ``numpy._core`` since 2.0, ``numpy.core`` before (both spellings appear in files)
_NUMPY_PRIVATE = "numpy._core" if np.lib.NumpyVersion(np.__version__) >= "2.0.0" else "numpy.core"
_LEGACY, _NUMPY2 = "numpy.core", "numpy._core"
# (submodule, name) of the functions numpy's pickles call to rebuild arrays and scalars
_NUMPY_REBUILDERS: tuple[Global, ...] = (("multiarray", "_reconstruct"), ("multiarray", "scalar"),
                                         ("numeric", "_frombuffer"))


def _numpy_private(submodule: str, name: str) -> Any:
    return getattr(importlib.import_module(f"{_NUMPY_PRIVATE}.{submodule}"), name)


def _default_globals() -> dict[Global, Any]:
    table: dict[Global, Any] = {}
    for submodule, name in _NUMPY_REBUILDERS:
        target = _numpy_private(submodule, name)
        for spelling in (_LEGACY, _NUMPY2):
            table[(f"{spelling}.{submodule}", name)] = target
    table[("numpy", "ndarray")] = np.ndarray
    table[("numpy", "dtype")] = np.dtype
    # builtin data types that protocols 3-5 reach through a global (plain constructors of inert values)
    for kind in (set, frozenset, complex):
        table[("builtins", kind.__name__)] = kind
    table[("collections", "OrderedDict")] = collections.OrderedDict
    return table


#: every global the restricted loader resolves by default: (module, qualname) -> object of this interpreter
DEFAULT_GLOBALS: Mapping[Global, Any] = MappingProxyType(_default_globals())

#: what loading a damaged (not hostile) pickle can raise, besides :class:`UnsafePickleError`
UNREADABLE_PICKLE_ERRORS: tuple[type[BaseException], ...] = (
    pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, OverflowError,
    MemoryError, ImportError,
)


def _printable(text: str, limit: int = 120) -> str:
    """A global's name as it may appear in a one-line message (names come from the file, so from anyone)."""
    text = text if text.isprintable() else ascii(text)[1:-1]
    return text if len(text) <= limit else text[:limit] + "..."


class UnsafePickleError(ValueError, pickle.UnpicklingError):
    """A pickle references a global the restricted loader does not resolve; the message names it."""

    def __init__(self, module: str, name: str):
        self.module, self.name = module, name
        super().__init__(f"refuses global {_printable(module)}.{_printable(name)} (the restricted unpickler "
                         "loads only numpy arrays, numpy scalars and builtin containers)")

    def __reduce__(self):  # crosses process boundaries intact (the message is rebuilt from the names)
        return type(self), (self.module, self.name)


# --------------------------------------------------------------------------------------------------------------
# Reading


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`DEFAULT_GLOBALS` and ``extra_globals``.

    ``extra_globals`` maps ``(module, qualname)`` as spelt in the file to the object to use instead (for
    example a project stand-in for a NAVSIM or nuplan class); it is consulted before the defaults. Persistent
    ids are refused as well (``pickle.Unpickler`` raises for them when no ``persistent_load`` is set).
    """

    def __init__(self, file: BinaryIO, *, extra_globals: Mapping[Global, Any] | None = None):
        super().__init__(file)
        self._extra = dict(extra_globals or {})

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key in self._extra:
            return self._extra[key]
        if key in DEFAULT_GLOBALS:
            return DEFAULT_GLOBALS[key]
        raise UnsafePickleError(module, name)


def load(file: BinaryIO, *, extra_globals: Mapping[Global, Any] | None = None) -> Any:
    """Unpickle one object from a binary file with :class:`RestrictedUnpickler`."""
    return RestrictedUnpickler(file, extra_globals=extra_globals).load()


def loads(data: bytes, *, extra_globals: Mapping[Global, Any] | None = None) -> Any:
    """Unpickle one object from bytes with :class:`RestrictedUnpickler`."""
    return load(io.BytesIO(data), extra_globals=extra_globals)


# --------------------------------------------------------------------------------------------------------------
# Writing

# Every global dump_portable writes, as it writes it: numpy's numpy-1 spellings (numpy 1.23 .. 2.x import each
# without a warning; protocol 5's ``numeric._frombuffer`` would warn under numpy 2) and the builtin data types.
_WRITTEN: tuple[Global, ...] = (
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"), ("numpy", "ndarray"),
    ("numpy", "dtype"), ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"),
    ("collections", "OrderedDict"),
)


def _declarations(protocol: int) -> bytes:
    """Opcodes that leave global ``_WRITTEN[i]`` in memo slot ``i`` and the stack empty.

    The pickler is then started with these objects already in its memo, so each use of one is a memo get:
    the names above are the only numpy names a portable pickle spells out, whatever numpy runs here.
    """
    out = [pickle.PROTO + bytes([protocol])]
    for slot, (module, name) in enumerate(_WRITTEN):
        if protocol >= 4:
            out += [pickle.SHORT_BINUNICODE + bytes([len(module)]) + module.encode("ascii"),
                    pickle.SHORT_BINUNICODE + bytes([len(name)]) + name.encode("ascii"), pickle.STACK_GLOBAL,
                    pickle.MEMOIZE]
        else:
            out += [pickle.GLOBAL + f"{module}\n{name}\n".encode("ascii"), pickle.BINPUT + bytes([slot])]
        out.append(pickle.POP)
    return b"".join(out)


class _PortablePickler(pickle.Pickler):
    """Writes arrays through ``ndarray.__reduce__``; numpy's and the builtin globals come from the memo."""

    def __init__(self, file: BinaryIO, protocol: int):
        super().__init__(file, protocol)
        self.memo = {id(target): (slot, target) for slot, target in
                     enumerate(DEFAULT_GLOBALS[key] for key in _WRITTEN)}

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            if type(obj) is not np.ndarray:
                kind = type(obj)
                raise pickle.PicklingError(f"dump_portable writes plain numpy arrays only, not "
                                           f"{kind.__module__}.{kind.__qualname__} (convert with np.asarray, "
                                           "minding what the subclass carries)")
            return obj.__reduce__()  # (_reconstruct, (ndarray, (0,), b'b'), (1, shape, dtype, fortran, data))
        return NotImplemented


class _WrittenCheck(RestrictedUnpickler):
    """Loads back what was just written, allowing only the globals of ``_WRITTEN``."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _WRITTEN:
            return DEFAULT_GLOBALS[(module, name)]
        raise UnsafePickleError(module, name)


def dump_portable(obj: Any, file: BinaryIO, protocol: int = PORTABLE_PROTOCOL) -> None:
    """Pickle ``obj`` so that numpy 1.23 .. 2.x load it (plain ``pickle.load`` or :func:`load`).

    ``obj`` may hold numpy arrays (any dtype numpy 1.23 knows, any shape and memory order), numpy scalars,
    dtypes and Python's builtin data (None, bool, int, float, complex, str, bytes, tuple, list, dict, set,
    frozenset, OrderedDict; bytearray with protocol 5). Anything else raises ``pickle.PicklingError`` naming
    it, and nothing is written.
    """
    file.write(dumps_portable(obj, protocol))


def dumps_portable(obj: Any, protocol: int = PORTABLE_PROTOCOL) -> bytes:
    """:func:`dump_portable` to bytes."""
    if protocol not in _PORTABLE_PROTOCOLS:
        raise ValueError(f"dump_portable writes protocols {_PORTABLE_PROTOCOLS}, not {protocol!r}")
    buffer = io.BytesIO()
    buffer.write(_declarations(protocol))
    _PortablePickler(buffer, protocol).dump(obj)  # starts with its own PROTO opcode, which a loader accepts
    data = buffer.getvalue()
    try:  # any other global (a class, a function, a numpy-2-only dtype's helper) is caught here, by name
        _WrittenCheck(io.BytesIO(data)).load()
    except UnsafePickleError as err:
        raise pickle.PicklingError(f"dump_portable refuses global {_printable(err.module)}.{_printable(err.name)}: "
                                   "only numpy arrays, numpy scalars and builtin containers load under every "
                                   "numpy and through the restricted loader") from None
    return data

# --------------------------------------------------------------------------------------------------------------
# Inspecting

_UNKNOWN = object()  # a stack value the walker does not track
_GET_OPS = {"GET", "BINGET", "LONG_BINGET"}
_PUT_OPS = {"PUT", "BINPUT", "LONG_BINPUT"}
_EXT_OPS = {"EXT1", "EXT2", "EXT4"}


def pickle_globals(data: bytes) -> list[Global]:
    """Every global ``data`` references, unique, in order of first use; found by walking the opcodes.

    Nothing is imported or executed. ``STACK_GLOBAL`` takes its names from the stack, so the walker follows
    the stack and the memo; a name that is not a literal string is reported as ``("?", "?")``. Raises
    ``ValueError`` for a malformed opcode stream.
    """
    found: dict[Global, None] = {}
    stack: list[Any] = []
    marks: list[int] = []
    memo: dict[int, Any] = {}
    for op, arg, _ in pickletools.genops(data):
        before, after = op.stack_before, op.stack_after
        if op.name in _PUT_OPS or op.name == "MEMOIZE":  # stack unchanged
            if not stack:
                raise ValueError(f"malformed pickle: {op.name} on an empty stack")
            memo[arg if op.name in _PUT_OPS else len(memo)] = stack[-1]
            continue
        if op.name == "POP" and marks and marks[-1] == len(stack):
            marks.pop()  # POP of a bare mark
            continue
        popped: list[Any] = []
        if pickletools.markobject in before:
            if not marks:
                raise ValueError(f"malformed pickle: {op.name} without a mark")
            popped = stack[marks.pop():]
            del stack[len(stack) - len(popped):]
            count = before.index(pickletools.markobject)
        else:
            count = len(before)
        if count > len(stack):
            raise ValueError(f"malformed pickle: {op.name} on a stack of {len(stack)}")
        popped = stack[len(stack) - count:] + popped
        del stack[len(stack) - count:]

        pushed: Any = _UNKNOWN
        if op.name in ("GLOBAL", "INST"):
            module, _, name = arg.partition(" ")
            found[(module, name)] = None
        elif op.name == "STACK_GLOBAL":
            module, name = popped
            found[(module, name) if isinstance(module, str) and isinstance(name, str) else ("?", "?")] = None
        elif op.name in _EXT_OPS:
            found[copyreg._inverted_registry.get(arg, ("copyreg extension", str(arg)))] = None
        elif op.name in _GET_OPS:
            pushed = memo.get(arg, _UNKNOWN)
        elif isinstance(arg, str) and after in ([pickletools.pyunicode], [pickletools.pybytes_or_str]):
            pushed = arg
        for item in after:
            if item is pickletools.markobject:
                marks.append(len(stack))
            else:
                stack.append(pushed)
    return list(found)


def numpy2_only_globals(data: bytes) -> list[Global]:
    """The globals of ``data`` under ``numpy._core``, which numpy 1.x (as NAVSIM pins it) cannot import."""
    return [g for g in pickle_globals(data) if g[0] == _NUMPY2 or g[0].startswith(_NUMPY2 + ".")]
