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
so nothing named by the file ever runs.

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
from typing import Any, ClassVar, TypeAlias

import numpy as np
import scipy.sparse as sp

try:  # numpy >= 2; importing numpy.core there would raise a DeprecationWarning
    from numpy._core import multiarray as _np_multiarray
    from numpy._core import numeric as _np_numeric
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _np_multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _np_numeric  # type: ignore[no-redef]

__all__ = [
    "REQUIRED_KEYS",
    "FLAME_IDENTITY_COLUMNS",
    "FLAME_EXPRESSION_COLUMNS",
    "RefusedClassError",
    "ChumpyStandIn",
    "SparseStandIn",
    "RestrictedUnpickler",
    "check_flame_layout",
    "read_flame_pickle",
    "flame_arrays",
]

#: Keys every FLAME model dict must carry for LBS to be possible.
REQUIRED_KEYS: tuple[str, ...] = (
    "v_template",
    "f",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
)

#: FLAME's shapedirs hold identity columns [0, 300) then expression [300, 400).
FLAME_IDENTITY_COLUMNS = 300
FLAME_EXPRESSION_COLUMNS = 100

# Parent values that mean "no parent" in a kintree_table: the SMPL tooling
# stored -1 into an unsigned 32-bit array, which reads back as 2**32 - 1.
_ROOT_SENTINELS = (-1, 2**32 - 1, 2**64 - 1)

# Strings, because scipy.sparse.sparray only exists from scipy 1.11 on.
SparseMatrix: TypeAlias = "sp.spmatrix | sp.csc_array | sp.csr_array | sp.coo_array"
FlameValue: TypeAlias = "np.ndarray | SparseMatrix | str"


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


def _shape_error(key: str, shape: tuple[int, ...], expected: str) -> ValueError:
    return ValueError(f"not a FLAME model: {key} has shape {shape}, expected {expected}")


def check_flame_layout(raw: dict[str, Any]) -> None:
    """Check that ``raw`` is a consistent FLAME/SMPL-style LBS model dict.

    Args:
        raw: Model dict with plain ndarrays / scipy sparse matrices (as
            returned by :func:`read_flame_pickle`).

    Raises:
        ValueError: naming the first problem found (missing keys, a wrong
            dtype, an inconsistent shape, out-of-range faces or parents,
            non-finite values).
    """
    if not isinstance(raw, dict):
        raise ValueError(f"not a FLAME model: expected a dict, got {type(raw).__name__}")
    missing = sorted(k for k in REQUIRED_KEYS if k not in raw)
    if missing:
        raise ValueError(f"not a FLAME model: missing keys {missing}")

    def numeric(key: str, kinds: str = "biuf") -> np.ndarray | SparseMatrix:
        value = raw[key]
        if sp.issparse(value):
            value_kind = value.dtype.kind
        elif isinstance(value, np.ndarray):
            value_kind = value.dtype.kind
        else:
            raise ValueError(f"not a FLAME model: {key} is a {type(value).__name__}, expected an array")
        if value_kind not in kinds:
            raise ValueError(f"not a FLAME model: {key} has dtype {value.dtype}, expected a numeric array")
        return value

    def finite(key: str, value: np.ndarray | SparseMatrix) -> None:
        data = value.data if sp.issparse(value) else value
        if data.dtype.kind == "f" and not np.isfinite(data).all():
            raise ValueError(f"not a FLAME model: {key} contains NaN or infinite values")

    v_template = numeric("v_template")
    if v_template.ndim != 2 or v_template.shape[1] != 3 or v_template.shape[0] == 0:
        raise _shape_error("v_template", v_template.shape, "(N, 3)")
    n = v_template.shape[0]

    kintree = numeric("kintree_table", "iu")
    if kintree.ndim != 2 or kintree.shape[0] != 2 or kintree.shape[1] == 0:
        raise _shape_error("kintree_table", kintree.shape, "(2, J)")
    j = kintree.shape[1]

    faces = numeric("f", "iu")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise _shape_error("f", faces.shape, "(F, 3)")
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ValueError(
            f"not a FLAME model: f indexes vertices {int(faces.min())}..{int(faces.max())}, "
            f"but v_template has only {n} vertices"
        )

    shapedirs = numeric("shapedirs")
    if shapedirs.ndim != 3 or shapedirs.shape[:2] != (n, 3):
        raise _shape_error("shapedirs", shapedirs.shape, f"({n}, 3, K)")
    posedirs = numeric("posedirs")
    if posedirs.shape != (n, 3, 9 * (j - 1)):
        raise _shape_error("posedirs", posedirs.shape, f"{(n, 3, 9 * (j - 1))} for {j} joints")
    regressor = numeric("J_regressor")
    if regressor.ndim != 2 or regressor.shape != (j, n):
        raise _shape_error("J_regressor", tuple(regressor.shape), str((j, n)))
    weights = numeric("weights")
    if weights.shape != (n, j):
        raise _shape_error("weights", weights.shape, str((n, j)))
    if "J" in raw:
        joints = numeric("J")
        if joints.shape != (j, 3):
            raise _shape_error("J", joints.shape, str((j, 3)))

    parents = kintree[0].astype(np.int64)
    if int(parents[0]) not in _ROOT_SENTINELS:
        raise ValueError(f"not a FLAME model: kintree_table root parent is {int(parents[0])}, expected -1 or 2**32-1")
    bad = [(i, int(p)) for i, p in enumerate(parents[1:], start=1) if not 0 <= p < j]
    if bad:
        raise ValueError(f"not a FLAME model: kintree_table parents out of range (joint, parent): {bad}")

    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights"):
        finite(key, raw[key])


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


def _column_count(name: str, value: int, limit: int, block: str) -> int:
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an int, got bool")
    value = operator.index(value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    if value > limit:
        raise ValueError(f"{name}={value} requested, but this model's shapedirs has only {limit} {block} columns")
    return value


def flame_arrays(raw: dict[str, Any], n_shape: int = 300, n_expr: int = 100) -> dict[str, np.ndarray]:
    """Model-ready arrays from a FLAME dict (see :func:`read_flame_pickle`).

    FLAME's shapedirs put identity in columns ``[0, 300)`` and expression in
    ``[300, 400)``. The output keeps the first ``n_shape`` identity columns
    followed by the first ``n_expr`` expression columns, so output column
    ``n_shape`` is FLAME column 300.

    Args:
        raw: FLAME model dict.
        n_shape: Identity components to keep (at most 300).
        n_expr: Expression components to keep (at most 100, and at most what
            the file has beyond column 300).

    Returns:
        ``v_template`` (N,3) float32, ``faces`` (F,3) int64, ``shapedirs``
        (N,3,n_shape+n_expr) float32, ``posedirs`` (N,3,9(J-1)) float32,
        ``J_regressor`` dense (J,N) float32, ``weights`` (N,J) float32 and
        ``kintree_table`` (2,J) int64 with the root's parent set to -1.

    Raises:
        ValueError: ``raw`` is not a consistent FLAME dict, or more
            components are requested than the model holds.
    """
    check_flame_layout(raw)
    shapedirs = raw["shapedirs"]
    k = shapedirs.shape[2]
    n_id_cols = min(k, FLAME_IDENTITY_COLUMNS)
    n_expr_cols = min(max(k - FLAME_IDENTITY_COLUMNS, 0), FLAME_EXPRESSION_COLUMNS)
    n_shape = _column_count("n_shape", n_shape, n_id_cols, "identity")
    n_expr = _column_count("n_expr", n_expr, n_expr_cols, "expression")
    start = FLAME_IDENTITY_COLUMNS
    dirs = np.concatenate(
        [shapedirs[:, :, :n_shape], shapedirs[:, :, start : start + n_expr]], axis=2
    ).astype(np.float32)

    kintree = np.asarray(raw["kintree_table"]).astype(np.int64)
    # The uint32 sentinel would index far out of range in any LBS loop.
    kintree[0, np.isin(kintree[0], _ROOT_SENTINELS[:2])] = -1

    def dense(key: str, dtype: type) -> np.ndarray:
        value = raw[key]
        value = value.toarray() if sp.issparse(value) else value
        return np.ascontiguousarray(value, dtype=dtype)

    return {
        "v_template": dense("v_template", np.float32),
        "faces": dense("f", np.int64),
        "shapedirs": np.ascontiguousarray(dirs),
        "posedirs": dense("posedirs", np.float32),
        "J_regressor": dense("J_regressor", np.float32),
        "weights": dense("weights", np.float32),
        "kintree_table": kintree,
    }

