"""Read a FLAME ``generic_model.pkl`` safely, without chumpy.

The FLAME model files (FLAME 2017/2020/2023 from the MPI FLAME site) are
Python 2 pickles written by the SMPL tooling: a ``dict`` of numpy arrays, one
``scipy.sparse.csc_matrix`` and one or two ``chumpy.ch.Ch`` objects. Loading
them the usual way (``pickle.load(f, encoding="latin1")``) has two problems:

* it needs chumpy, which is unmaintained and no longer imports on current
  Python/numpy;
* plain ``pickle.load`` runs whatever callable the stream names, so a
  doctored ``generic_model.pkl`` passed around a course is remote code
  execution.

:class:`RestrictedUnpickler` solves both: it resolves only the handful of
globals a FLAME stream genuinely needs (numpy array/dtype reconstruction,
the scipy sparse classes, ``copy_reg._reconstructor``, ``object`` and
``set``) and maps every ``chumpy.*`` class to an inert stand-in that merely
records its pickled state. Anything else is refused before it is resolved,
so nothing named by the file ever runs. What a model dict must hold, and the
arrays :class:`~lego.morphable.MorphableModel` takes from it, are
:mod:`lego.flame_layout`'s.

What the stream looks like (checked against chumpy's and old scipy's source):

* ``chumpy.ch.Ch`` is a plain new-style class without ``__reduce__``. Its
  ``__getstate__`` returns a copy of ``__dict__`` minus the weak-reference
  caches ``_parents`` and ``_cache``, so the state dict holds ``x`` (the
  ndarray), ``_dirty_vars`` (a ``set``, pickled by Python 2 as
  ``__builtin__.set``), ``_itr``, ``_make_dense``, ``_make_sparse`` and
  ``_depends_on_deps``. The SMPL/FLAME ``save_model`` dumps with protocol
  ``-1`` (= 2 under Python 2), which writes ``GLOBAL 'chumpy.ch Ch'``,
  ``EMPTY_TUPLE``, ``NEWOBJ`` and ``BUILD``; protocol 0/1 dumps go through
  ``copy_reg._reconstructor(cls, __builtin__.object, None)`` instead.
* Python 2 era scipy pickled sparse matrices as ``scipy.sparse.csc
  csc_matrix`` (today ``scipy.sparse._csc``) via ``NEWOBJ`` + ``BUILD`` with
  the instance dict: ``data``, ``indices``, ``indptr``, ``_shape``,
  ``maxprint`` and the then-instance attribute ``format``. Rather than
  trusting today's scipy to accept another version's private attribute
  layout, the sparse classes are also captured as stand-ins and rebuilt
  through the public ``(data, indices, indptr)`` constructor, which
  validates them; :meth:`RestrictedUnpickler.load` returns current scipy
  matrices.
* ndarrays are ``numpy.core.multiarray._reconstruct`` + ``BUILD`` with the
  raw buffer as a Python 2 ``str``; ``encoding="latin1"`` turns that into a
  ``str`` numpy re-encodes byte for byte.
"""

from __future__ import annotations

import io
import operator
import os
import pickle
import pickletools
import warnings
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

try:  # numpy >= 2; importing numpy.core there would raise a DeprecationWarning
    from numpy._core import multiarray as _np_multiarray
    from numpy._core import numeric as _np_numeric
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _np_multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _np_numeric  # type: ignore[no-redef]

from lego.flame_layout import REQUIRED_KEYS, FlameValue, SparseMatrix, check_flame_layout

__all__ = [
    "RefusedClassError",
    "ChumpyStandIn",
    "SparseStandIn",
    "RestrictedUnpickler",
    "read_flame_pickle",
]

class RefusedClassError(pickle.UnpicklingError):
    """The pickle named a global outside the allow-list; nothing was resolved."""

    def __init__(self, module: str, name: str) -> None:
        self.module = module
        self.name = name
        super().__init__(
            f"refused class {module}.{name} in pickle (only numpy arrays, scipy "
            "sparse matrices and chumpy objects may appear in a FLAME model)"
        )


class _StandIn:
    """Inert object that records what the pickle tried to build.

    Accepts any constructor arguments and any state so that no pickle can make
    it fail in an interesting way, and defines no behaviour beyond storage.
    Class-level defaults matter: ``copyreg._reconstructor`` and ``NEWOBJ``
    create instances through ``object.__new__`` without calling ``__init__``.
    """

    source: ClassVar[str] = "?"
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = {}
    state: Any = None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args
        self.kwargs = kwargs

    def __setstate__(self, state: Any) -> None:
        # Kept whole rather than merged into __dict__ so a pickle cannot
        # overwrite the stand-in's own attributes.
        self.state = state

    def state_dict(self) -> dict[str, Any]:
        """The pickled attribute dict (the first half of a (dict, slots) pair)."""
        state = self.state
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[0], dict | None):
            state = state[0]
        return state if isinstance(state, dict) else {}

    def __repr__(self) -> str:
        keys = sorted(map(str, self.state_dict()))
        return f"<stand-in for {self.source} state keys={keys}>"


class ChumpyStandIn(_StandIn):
    """Stand-in for any ``chumpy.*`` class; one subclass per pickled class name."""

    def array(self, _depth: int = 0) -> np.ndarray | None:
        """The array a plain ``Ch`` wraps (its ``x``), or ``None`` if there is none.

        Only values chumpy stores verbatim are recovered. Derived chumpy
        expressions (``chumpy.reordering.Select``, ``chumpy.ch_ops.add``, ...)
        would need chumpy's evaluation rules, which we do not reimplement.
        """
        if _depth > 32:  # a self-referencing state must not recurse forever
            return None
        state = self.state_dict()
        if "x" in state:
            x = state["x"]
        elif self.source.endswith(".Ch") and self.args:
            x = self.args[0]  # Ch(array) built positionally (INST/REDUCE streams)
        else:
            return None
        if isinstance(x, ChumpyStandIn):
            return x.array(_depth + 1)
        if sp.issparse(x):
            return x.toarray()
        if isinstance(x, np.ndarray | np.generic | int | float | list | tuple):
            arr = np.asarray(x)
            return arr if arr.dtype.kind in "biuf" else None
        return None


class SparseStandIn(_StandIn):
    """Stand-in for a scipy sparse class; rebuilt by :meth:`to_scipy`."""

    target: ClassVar[type] = sp.csc_matrix

    def to_scipy(self) -> SparseMatrix:
        """Rebuild the matrix through scipy's public, validating constructor."""
        state = self.state_dict()
        shape = state.get("_shape", state.get("shape"))
        shape = None if shape is None else tuple(operator.index(n) for n in shape)
        data = _plain_array(state.get("data"), "data", self.source)
        fmt = self.target.__name__[:3]
        try:
            if fmt == "coo":
                if "coords" in state:
                    coords = tuple(_plain_array(c, "coords", self.source) for c in state["coords"])
                else:
                    coords = (
                        _plain_array(state.get("row"), "row", self.source),
                        _plain_array(state.get("col"), "col", self.source),
                    )
                return self.target((data, coords), shape=shape)
            indices = _plain_array(state.get("indices"), "indices", self.source)
            indptr = _plain_array(state.get("indptr"), "indptr", self.source)
            return self.target((data, indices, indptr), shape=shape)
        except (TypeError, ValueError, IndexError) as exc:
            raise pickle.UnpicklingError(f"malformed {self.source} in pickle: {exc}") from exc


def _plain_array(value: Any, field: str, source: str) -> np.ndarray:
    """A numeric ndarray field of a pickled sparse matrix, or an error."""
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
        raise pickle.UnpicklingError(f"malformed {source} in pickle: field {field!r} is not a numeric array")
    return value


def _safe_reconstructor(cls: Any, base: Any, state: Any) -> Any:
    """``copy_reg._reconstructor`` limited to building our own stand-ins.

    The real one calls ``base.__new__``/``base.__init__`` with pickle data;
    FLAME streams only ever need ``base is object`` on a stand-in class.
    """
    if base is not object or state is not None:
        raise pickle.UnpicklingError("refused copy_reg._reconstructor call with a non-object base in pickle")
    if not (isinstance(cls, type) and issubclass(cls, _StandIn)):
        raise pickle.UnpicklingError(f"refused copy_reg._reconstructor of {cls!r} in pickle")
    return object.__new__(cls)


def _safe_codecs_encode(text: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    """``_codecs.encode`` as Python 3 protocol-2 pickles use it for ``bytes``.

    Only the latin-1 round trip the pickler emits is allowed, so no codec
    (and no codec module import) is reachable by name from the file.
    """
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1") or errors != "strict":
        raise pickle.UnpicklingError("refused _codecs.encode call other than latin1 bytes in pickle")
    return text.encode("latin1")


def _safe_bytes(*args: Any) -> bytes:
    """``bytes()`` as Python 3 protocol-2 pickles use it for ``b''`` only."""
    if args:
        raise pickle.UnpicklingError("refused bytes(...) call with arguments in pickle")
    return b""


_NUMPY_GLOBALS: dict[str, Any] = {
    "multiarray._reconstruct": _np_multiarray._reconstruct,
    "multiarray.scalar": _np_multiarray.scalar,
    "numeric._frombuffer": _np_numeric._frombuffer,
}

# (module, name) -> object handed to the unpickler. Both the numpy < 2
# (numpy.core) and numpy >= 2 (numpy._core) spellings resolve to today's
# objects directly, never importing the deprecated numpy.core shim.
_ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("copy_reg", "_reconstructor"): _safe_reconstructor,
    ("copyreg", "_reconstructor"): _safe_reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    # chumpy's Ch state carries `_dirty_vars`, a set.
    ("__builtin__", "set"): set,
    ("builtins", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
    ("builtins", "frozenset"): frozenset,
    # Python 3 re-saves of the model at protocol 2 spell bytes this way.
    ("_codecs", "encode"): _safe_codecs_encode,
    ("__builtin__", "bytes"): _safe_bytes,
    ("builtins", "bytes"): _safe_bytes,
}
for _pkg in ("numpy.core", "numpy._core"):
    for _dotted, _obj in _NUMPY_GLOBALS.items():
        _mod, _name = _dotted.split(".")
        _ALLOWED[(f"{_pkg}.{_mod}", _name)] = _obj


def _sparse_standin(source: str, target: type) -> type[SparseStandIn]:
    return type(target.__name__, (SparseStandIn,), {"source": source, "target": target})


# Old scipy (<= 1.7) lived in scipy.sparse.csc etc.; 1.8+ in the private
# _csc modules (and briefly _arrays for the *_array classes).
for _fmt in ("csc", "csr", "coo"):
    _matrix = getattr(sp, f"{_fmt}_matrix")
    _array = getattr(sp, f"{_fmt}_array")
    for _mod in (f"scipy.sparse.{_fmt}", f"scipy.sparse._{_fmt}"):
        _ALLOWED[(_mod, _matrix.__name__)] = _sparse_standin(f"{_mod}.{_matrix.__name__}", _matrix)
    for _mod in (f"scipy.sparse._{_fmt}", "scipy.sparse._arrays"):
        _ALLOWED[(_mod, _array.__name__)] = _sparse_standin(f"{_mod}.{_array.__name__}", _array)
del _pkg, _dotted, _obj, _mod, _name, _fmt, _matrix, _array


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only what a FLAME model stream needs.

    ``find_class`` is the single place a pickle can reach Python objects by
    name (GLOBAL, STACK_GLOBAL, INST, OBJ and EXT all go through it), so
    refusing there means no callable outside the allow-list can be invoked.
    ``chumpy.*`` classes become :class:`ChumpyStandIn` subclasses (chumpy is
    never imported); scipy sparse matrices are captured and rebuilt by
    :meth:`load`.

    Args:
        file: Binary file object positioned at the start of the pickle.
        encoding: How Python 2 ``str`` objects are decoded. ``"latin1"`` is
            the only choice that keeps numpy's raw buffers byte-exact.
        errors: Decoding error policy, as for :class:`pickle.Unpickler`.
    """

    def __init__(self, file: Any, *, encoding: str = "latin1", errors: str = "strict") -> None:
        # fix_imports is moot: this find_class handles the Python 2 names.
        super().__init__(file, fix_imports=False, encoding=encoding, errors=errors)
        self._chumpy_classes: dict[tuple[str, str], type[ChumpyStandIn]] = {}

    def find_class(self, module: str, name: str) -> Any:
        """Resolve an allow-listed global, or raise :class:`RefusedClassError`."""
        allowed = _ALLOWED.get((module, name))
        if allowed is not None:
            return allowed
        if module == "chumpy" or module.startswith("chumpy."):
            key = (module, name)
            if key not in self._chumpy_classes:
                # Per-name subclasses keep the original class visible for
                # error messages without ever importing chumpy.
                self._chumpy_classes[key] = type(
                    name.rpartition(".")[2] or "Ch", (ChumpyStandIn,), {"source": f"{module}.{name}"}
                )
            return self._chumpy_classes[key]
        raise RefusedClassError(module, name)

    def persistent_load(self, pid: Any) -> Any:
        """Refuse persistent ids: FLAME pickles have none, and they are a hook."""
        raise pickle.UnpicklingError("refused persistent id in pickle")

    def load(self) -> Any:
        """Unpickle, then replace sparse stand-ins by current scipy matrices."""
        return _materialize_sparse(super().load(), {}, 0)


def _materialize_sparse(obj: Any, seen: dict[int, Any], depth: int) -> Any:
    """Swap :class:`SparseStandIn` objects for scipy matrices, in place where possible."""
    if isinstance(obj, SparseStandIn):
        return obj.to_scipy()
    if depth > 64 or id(obj) in seen:
        return seen.get(id(obj), obj)
    if isinstance(obj, dict):
        seen[id(obj)] = obj
        for k, v in obj.items():
            obj[k] = _materialize_sparse(v, seen, depth + 1)
    elif isinstance(obj, list):
        seen[id(obj)] = obj
        obj[:] = [_materialize_sparse(v, seen, depth + 1) for v in obj]
    elif isinstance(obj, tuple):
        seen[id(obj)] = obj
        new = tuple(_materialize_sparse(v, seen, depth + 1) for v in obj)
        if any(a is not b for a, b in zip(new, obj)):
            obj = new
            seen[id(obj)] = obj
    elif isinstance(obj, _StandIn):
        seen[id(obj)] = obj
        obj.state = _materialize_sparse(obj.state, seen, depth + 1)
    return obj


# Every byte a pickle may start with: PROTO, or any protocol 0/1 opcode.
_OPCODE_BYTES = frozenset(op.code.encode("latin1") for op in pickletools.opcodes)


def _sniff(data: bytes, path: str) -> None:
    """Reject obvious non-pickles with a telling message before unpickling."""
    if not data:
        raise ValueError(f"{path}: not a pickle file (the file is empty)")
    head = data[:1]
    if head == b"\x80":
        if len(data) < 2 or not 2 <= data[1] <= pickle.HIGHEST_PROTOCOL:
            raise ValueError(f"{path}: not a pickle file (unknown pickle protocol byte {data[1:2]!r})")
        return
    if data[:4] == b"PK\x03\x04":
        raise ValueError(f"{path}: not a pickle file (it is a zip/npz archive)")
    if head not in _OPCODE_BYTES:
        raise ValueError(f"{path}: not a pickle file (starts with {data[:8]!r})")


def _as_array(key: str, value: Any, where: str) -> FlameValue:
    """One model dict value as an ndarray, sparse matrix or str."""
    if isinstance(value, ChumpyStandIn):
        arr = value.array()
        if arr is None:
            raise ValueError(
                f"{where}: key {key!r} holds a {value.source} object with no stored array "
                "(only plain chumpy Ch values can be read without chumpy)"
            )
        return arr
    if isinstance(value, np.ndarray | str) or sp.issparse(value):
        return value
    if isinstance(value, bytes):
        return value.decode("latin1")
    if isinstance(value, np.generic | bool | int | float | list | tuple):
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.dtype.kind in "biuf":
            return arr
    raise ValueError(f"{where}: key {key!r} holds an unsupported {type(value).__name__}")


def read_flame_pickle(path: str | os.PathLike[str]) -> dict[str, FlameValue]:
    """Read a FLAME ``generic_model.pkl`` without chumpy and without running code.

    Args:
        path: The model file (e.g. ``FLAME2020/generic_model.pkl``).

    Returns:
        The model dict with chumpy values replaced by plain ndarrays, the
        joint regressor as a current scipy sparse matrix, strings such as
        ``bs_style`` as ``str`` and dtypes left as stored (float64 / uint32 /
        int64 in the official files). Extra keys the loader cannot represent
        are dropped with a warning; required keys never are.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not a pickle, names a refused class, or does
            not hold a consistent FLAME layout. The message carries the path.
    """
    where = os.fspath(path)
    with open(where, "rb") as fh:
        data = fh.read()
    _sniff(data, where)
    try:
        obj = RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except RefusedClassError as exc:
        raise ValueError(f"{where}: {exc}") from None
    except (pickle.UnpicklingError, EOFError) as exc:
        raise ValueError(f"{where}: not a pickle file, or a truncated/corrupt one ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - any failure inside a hostile stream is "not a model"
        raise ValueError(
            f"{where}: not a pickle file, or a corrupt one ({type(exc).__name__}: {exc})"
        ) from None

    if not isinstance(obj, dict):
        raise ValueError(f"{where}: not a FLAME model: the pickle holds a {type(obj).__name__}, expected a dict")
    if not all(isinstance(k, str) for k in obj):
        raise ValueError(f"{where}: not a FLAME model: dict keys are not all strings")

    raw: dict[str, FlameValue] = {}
    for key, value in obj.items():
        try:
            raw[key] = _as_array(key, value, where)
        except ValueError:
            if key in REQUIRED_KEYS or isinstance(value, ChumpyStandIn):
                raise
            warnings.warn(f"{where}: dropping key {key!r} ({type(value).__name__})", stacklevel=2)
    try:
        check_flame_layout(raw)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    return raw
