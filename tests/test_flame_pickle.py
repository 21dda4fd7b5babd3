"""Tests for lego.flame_pickle: a safe, chumpy-free FLAME generic_model.pkl reader.

No real FLAME file is used (it is licensed). Instead a fixture writes a
pickle at FLAME's real sizes the way Python 2 + chumpy + old scipy wrote it:
protocol 2, ``chumpy.ch Ch`` via NEWOBJ/BUILD with chumpy's state dict,
``scipy.sparse.csc csc_matrix`` with old scipy's instance dict,
``numpy.core.multiarray _reconstruct`` arrays whose raw buffers are Python 2
``str`` (BINSTRING), and ``__builtin__ set`` for chumpy's ``_dirty_vars``.
"""

from __future__ import annotations

import contextlib
import copyreg
import io
import os
import pickle
import pickletools
import struct
import sys
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp

from lego.flame_layout import REQUIRED_KEYS, check_flame_layout, flame_arrays
from lego.flame_pickle import ChumpyStandIn, RefusedClassError, RestrictedUnpickler, read_flame_pickle

N_VERTS, N_FACES, N_JOINTS, N_DIRS = 5023, 9976, 5, 400
ROOT_U32 = 4294967295

# (current module, name) -> how a Python 2 / numpy 1.x / scipy 0.x pickle spelled it.
_PY2_GLOBALS = {
    ("numpy._core.multiarray", "_reconstruct"): ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"): ("numpy.core.multiarray", "scalar"),
    ("scipy.sparse._csc", "csc_matrix"): ("scipy.sparse.csc", "csc_matrix"),
    ("scipy.sparse._csr", "csr_matrix"): ("scipy.sparse.csr", "csr_matrix"),
    ("scipy.sparse._coo", "coo_matrix"): ("scipy.sparse.coo", "coo_matrix"),
}


class Py2Pickler(pickle._Pickler):  # type: ignore[name-defined]
    """Pure-Python pickler that emits what Python 2's cPickle emitted.

    Differences from Python 3's protocol 0-2 output that matter here: Python 2
    ``str`` (ASCII text and raw buffers) is SHORT_BINSTRING/BINSTRING, not
    BINUNICODE or ``_codecs.encode``; numpy and scipy classes carry their old
    module paths; sparse matrices carry old scipy's instance dict.
    """

    dispatch = pickle._Pickler.dispatch.copy()  # type: ignore[attr-defined]

    def _write_py2_str(self, raw: bytes) -> None:
        if self.proto >= 1:
            n = len(raw)
            if n < 256:
                self.write(pickle.SHORT_BINSTRING + bytes([n]))
            else:
                self.write(pickle.BINSTRING + struct.pack("<i", n))
            self.write(raw)
        else:
            self.write(pickle.STRING + repr(raw)[1:].encode("ascii") + b"\n")

    def save_bytes(self, obj: bytes) -> None:
        self._write_py2_str(obj)
        self.memoize(obj)

    def save_str(self, obj: str) -> None:
        if obj.isascii():
            self._write_py2_str(obj.encode("ascii"))
            self.memoize(obj)
        else:
            pickle._Pickler.dispatch[str](self, obj)  # type: ignore[attr-defined]

    dispatch[bytes] = save_bytes
    dispatch[str] = save_str

    def save_global(self, obj: Any, name: str | None = None) -> None:
        key = (getattr(obj, "__module__", None), name or getattr(obj, "__qualname__", None))
        if key in _PY2_GLOBALS:
            module, qualname = _PY2_GLOBALS[key]
            self.write(pickle.GLOBAL + f"{module}\n{qualname}\n".encode("ascii"))
            self.memoize(obj)
        else:
            super().save_global(obj, name)

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, sp.csc_matrix | sp.csr_matrix):
            # scipy 0.x kept `format` and `_shape` in the instance dict.
            state = {
                "format": obj.format,
                "_shape": obj.shape,
                "maxprint": 50,
                "indices": obj.indices,
                "indptr": obj.indptr,
                "data": obj.data,
                "_has_sorted_indices": True,
            }
            if self.proto >= 2:
                return copyreg.__newobj__, (type(obj),), state  # type: ignore[attr-defined]
            return copyreg._reconstructor, (type(obj), object, None), state  # type: ignore[attr-defined]
        return NotImplemented


def py2_dumps(obj: Any, protocol: int = 2) -> bytes:
    buf = io.BytesIO()
    Py2Pickler(buf, protocol=protocol).dump(obj)
    return buf.getvalue()


@contextlib.contextmanager
def chumpy_modules() -> Iterator[type]:
    """A ``chumpy``/``chumpy.ch`` stand-in hierarchy, in ``sys.modules`` only inside the block.

    Its ``Ch`` pickles as real chumpy's does: no ``__reduce__`` (so NEWOBJ
    under protocol 2, ``copy_reg._reconstructor`` under 0/1) and a
    ``__getstate__`` returning ``__dict__`` minus the weak-ref caches
    ``_parents`` and ``_cache``.
    """
    chumpy = types.ModuleType("chumpy")
    chumpy_ch = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x: Any) -> None:
            # The attributes chumpy's Ch.__new__ and set(x=...) leave behind.
            self._dirty_vars = {"x"}
            self._itr = None
            self._parents = {}
            self._cache = {"r": None, "drs": {}}
            self._make_dense = False
            self._make_sparse = False
            self._depends_on_deps = {}
            self.x = np.asarray(x, dtype=np.float64)

        def __getstate__(self) -> dict[str, Any]:
            state = dict(self.__dict__)
            del state["_parents"], state["_cache"]
            return state

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    chumpy_ch.Ch = Ch  # type: ignore[attr-defined]
    chumpy.ch = chumpy_ch  # type: ignore[attr-defined]
    chumpy.Ch = Ch  # type: ignore[attr-defined]
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, chumpy_ch
    try:
        yield Ch
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def chumpy_dumps(build: Any, protocol: int = 2) -> bytes:
    """``py2_dumps(build(Ch))`` with the fake chumpy importable only meanwhile."""
    with chumpy_modules() as ch_cls:
        return py2_dumps(build(ch_cls), protocol=protocol)


def _model(n: int, n_faces: int, n_dirs: int, seed: int = 0) -> dict[str, Any]:
    """Plain-array FLAME layout (no chumpy yet) with random contents."""
    rng = np.random.default_rng(seed)
    weights = rng.random((n, N_JOINTS))
    regressor = sp.random(N_JOINTS, n, density=0.05, format="csc", random_state=seed)
    return {
        "v_template": rng.standard_normal((n, 3)),
        "f": rng.integers(0, n, size=(n_faces, 3)).astype(np.uint32),
        "shapedirs": rng.standard_normal((n, 3, n_dirs)),
        "posedirs": rng.standard_normal((n, 3, 9 * (N_JOINTS - 1))),
        "J_regressor": regressor,
        "weights": weights / weights.sum(1, keepdims=True),
        "kintree_table": np.array([[ROOT_U32, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.int64),
        "J": rng.standard_normal((N_JOINTS, 3)),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def _with_chumpy(model: dict[str, Any], ch_cls: type) -> dict[str, Any]:
    out = dict(model)
    out["shapedirs"] = ch_cls(model["shapedirs"])
    out["weights"] = ch_cls(model["weights"])
    return out


@pytest.fixture(scope="module")
def real_size(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], float]:
    """Real-size FLAME pickle (5023 verts, 9976 faces, 400 float64 shapedirs)."""
    model = _model(N_VERTS, N_FACES, N_DIRS)
    path = tmp_path_factory.mktemp("flame") / "generic_model.pkl"
    t0 = time.perf_counter()
    path.write_bytes(chumpy_dumps(lambda ch: _with_chumpy(model, ch)))
    write_s = time.perf_counter() - t0
    return path, model, write_s


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------- real layout


def test_fixture_stream_looks_like_python2_chumpy(real_size: tuple[Path, dict[str, Any], float]) -> None:
    path, _, write_s = real_size
    assert write_s < 5.0, f"writing the real-size fixture took {write_s:.1f}s"
    ops = list(pickletools.genops(path.read_bytes()))
    names = [op.name for op, _, _ in ops]
    globals_ = {arg for op, arg, _ in ops if op.name == "GLOBAL"}
    assert ops[0][0].name == "PROTO" and ops[0][1] == 2
    assert {
        "chumpy.ch Ch",
        "numpy.core.multiarray _reconstruct",
        "numpy ndarray",
        "numpy dtype",
        "scipy.sparse.csc csc_matrix",
        "__builtin__ set",
    } <= globals_
    assert not any(g.startswith(("_codecs", "numpy._core", "scipy.sparse._")) for g in globals_)
    assert "NEWOBJ" in names and "BINSTRING" in names and "BINUNICODE" not in names
    assert "chumpy" not in sys.modules


def test_reads_real_size_model_equal_to_what_was_written(
    real_size: tuple[Path, dict[str, Any], float], monkeypatch: pytest.MonkeyPatch
) -> None:
    path, model, _ = real_size
    # Make chumpy unimportable whatever is installed, so success proves it is unused.
    monkeypatch.setitem(sys.modules, "chumpy", None)
    with pytest.raises(ImportError):
        import chumpy  # noqa: F401

    raw = read_flame_pickle(path)

    assert sys.modules["chumpy"] is None and "chumpy.ch" not in sys.modules
    assert set(raw) == set(model)
    for key in ("v_template", "f", "shapedirs", "posedirs", "weights", "kintree_table", "J"):
        assert isinstance(raw[key], np.ndarray), key
        assert raw[key].dtype == model[key].dtype, key
        np.testing.assert_array_equal(raw[key], model[key], err_msg=key)
    assert raw["shapedirs"].shape == (N_VERTS, 3, N_DIRS)
    assert raw["f"].shape == (N_FACES, 3)
    assert type(raw["J_regressor"]) is sp.csc_matrix
    np.testing.assert_array_equal(raw["J_regressor"].toarray(), model["J_regressor"].toarray())
    assert raw["bs_style"] == "lbs" and raw["bs_type"] == "lrotmin"
    assert raw["kintree_table"][0, 0] == ROOT_U32


def test_flame_arrays_real_size_split_and_dtypes(real_size: tuple[Path, dict[str, Any], float]) -> None:
    path, model, _ = real_size
    raw = read_flame_pickle(path)
    arr = flame_arrays(raw)
    assert arr["v_template"].dtype == np.float32 and arr["v_template"].shape == (N_VERTS, 3)
    assert arr["faces"].dtype == np.int64 and arr["faces"].shape == (N_FACES, 3)
    assert arr["shapedirs"].dtype == np.float32 and arr["shapedirs"].shape == (N_VERTS, 3, 400)
    assert arr["posedirs"].shape == (N_VERTS, 3, 36) and arr["posedirs"].dtype == np.float32
    assert arr["J_regressor"].shape == (N_JOINTS, N_VERTS) and arr["J_regressor"].dtype == np.float32
    assert arr["weights"].shape == (N_VERTS, N_JOINTS) and arr["weights"].dtype == np.float32
    assert arr["kintree_table"].dtype == np.int64
    np.testing.assert_array_equal(arr["kintree_table"], [[-1, 0, 1, 1, 1], [0, 1, 2, 3, 4]])
    sd = model["shapedirs"].astype(np.float32)
    np.testing.assert_array_equal(arr["shapedirs"][..., 300], sd[..., 300])
    np.testing.assert_array_equal(arr["faces"], model["f"].astype(np.int64))

    small = flame_arrays(raw, n_shape=10, n_expr=5)
    assert small["shapedirs"].shape == (N_VERTS, 3, 15)
    np.testing.assert_array_equal(small["shapedirs"][..., :10], sd[..., :10])
    np.testing.assert_array_equal(small["shapedirs"][..., 10], sd[..., 300])
    np.testing.assert_array_equal(small["shapedirs"][..., 10:], sd[..., 300:305])
    assert flame_arrays(raw, n_shape=0, n_expr=0)["shapedirs"].shape == (N_VERTS, 3, 0)


# ---------------------------------------------------------------- small models


N_SMALL = 40


@pytest.fixture
def small_model() -> dict[str, Any]:
    return _model(N_SMALL, 60, N_DIRS, seed=1)


@pytest.mark.parametrize("protocol", [0, 1, 2])
def test_python2_protocols_including_copy_reg_reconstructor(
    tmp_path: Path, small_model: dict[str, Any], protocol: int
) -> None:
    data = chumpy_dumps(lambda ch: _with_chumpy(small_model, ch), protocol=protocol)
    # GLOBAL is the text opcode b"c<module>\n<name>\n" in every protocol
    # (pickletools cannot decode Python 2 protocol-0 STRING data, so no genops).
    assert b"cchumpy.ch\nCh\n" in data
    if protocol < 2:
        assert b"ccopy_reg\n_reconstructor\n" in data and b"c__builtin__\nobject\n" in data
    path = _write(tmp_path / "m.pkl", data)
    assert "chumpy" not in sys.modules
    raw = read_flame_pickle(path)
    np.testing.assert_array_equal(raw["shapedirs"], small_model["shapedirs"])
    np.testing.assert_array_equal(raw["weights"], small_model["weights"])
    np.testing.assert_array_equal(raw["J_regressor"].toarray(), small_model["J_regressor"].toarray())


@pytest.mark.parametrize("protocol", [2, 4, 5])
@pytest.mark.parametrize("fmt", ["csc", "csr", "coo"])
def test_python3_resaved_model_with_current_scipy_paths(
    tmp_path: Path, small_model: dict[str, Any], protocol: int, fmt: str
) -> None:
    # A model re-saved under Python 3 without chumpy: _codecs.encode (protocol 2),
    # numpy._core paths, scipy.sparse._csc etc., numpy scalars, _frombuffer (5).
    small_model["J_regressor"] = small_model["J_regressor"].asformat(fmt)
    small_model["scale"] = np.float64(1.5)
    data = pickle.dumps(small_model, protocol=protocol)
    raw = read_flame_pickle(_write(tmp_path / "m.pkl", data))
    assert type(raw["J_regressor"]) is type(small_model["J_regressor"])
    np.testing.assert_array_equal(raw["J_regressor"].toarray(), small_model["J_regressor"].toarray())
    np.testing.assert_array_equal(raw["shapedirs"], small_model["shapedirs"])
    assert float(raw["scale"]) == 1.5


def test_restricted_unpickler_returns_standins_and_current_scipy() -> None:
    data = chumpy_dumps(lambda ch: {"a": ch(np.ones((2, 2))), "m": sp.csc_matrix(np.eye(3))})
    out = RestrictedUnpickler(io.BytesIO(data)).load()
    assert isinstance(out["a"], ChumpyStandIn) and out["a"].source == "chumpy.ch.Ch"
    assert set(out["a"].state) == {"_dirty_vars", "_itr", "_make_dense", "_make_sparse", "_depends_on_deps", "x"}
    assert out["a"].state["_dirty_vars"] == {"x"}
    np.testing.assert_array_equal(out["a"].array(), np.ones((2, 2)))
    assert type(out["m"]) is sp.csc_matrix
    np.testing.assert_array_equal(out["m"].toarray(), np.eye(3))


def test_chumpy_object_without_array_names_key_and_class(
    tmp_path: Path, small_model: dict[str, Any]
) -> None:
    reordering = types.ModuleType("chumpy.reordering")

    class Select:
        def __init__(self, a: Any) -> None:
            self.a, self.idxs = a, np.arange(3)

    Select.__module__, Select.__qualname__ = "chumpy.reordering", "Select"
    reordering.Select = Select  # type: ignore[attr-defined]
    sys.modules["chumpy.reordering"] = reordering
    try:
        data = chumpy_dumps(lambda ch: {**small_model, "shapedirs": Select(ch(small_model["shapedirs"]))})
    finally:
        del sys.modules["chumpy.reordering"]
    path = _write(tmp_path / "m.pkl", data)
    with pytest.raises(ValueError, match=r"'shapedirs'.*chumpy\.reordering\.Select"):
        read_flame_pickle(path)


# ---------------------------------------------------------------- hostile pickles


class _Reduce:
    """Pickles as a call of ``func(*args)``, the classic pickle exploit."""

    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return self.func, self.args


def _exploits(marker: Path) -> dict[str, tuple[bytes, str]]:
    """Exploit streams -> (bytes, the class the refusal must name)."""
    import subprocess

    touch = f"touch {marker}"
    return {
        # Hand-written so the stream names `os system` literally, as a Python 2 exploit would.
        "os.system": (b"cos\nsystem\n(S'" + touch.encode() + b"'\ntR.", "os.system"),
        "posix.system": (pickle.dumps(_Reduce(os.system, touch), protocol=4), "posix.system"),
        "builtins.eval": (
            pickle.dumps(_Reduce(eval, f"open({str(marker)!r}, 'w').close()"), protocol=4),
            "builtins.eval",
        ),
        "__builtin__.eval": (
            b"c__builtin__\neval\n(S\"open('" + str(marker).encode() + b"', 'w')\"\ntR.",
            "__builtin__.eval",
        ),
        "subprocess.Popen": (
            pickle.dumps(_Reduce(subprocess.Popen, ["touch", str(marker)]), protocol=4),
            "subprocess.Popen",
        ),
        # Python 3's protocol-2 fix_imports respells subprocess.Popen for Python 2.
        "commands.Popen": (
            pickle.dumps(_Reduce(subprocess.Popen, ["touch", str(marker)]), protocol=2),
            "commands.Popen",
        ),
        # A known numpy gadget that exec()s a string.
        "numpy runstring": (
            b"cnumpy.testing._private.utils\nrunstring\n(S'open(\""
            + str(marker).encode()
            + b"\", \"w\")'\n(dtR.",
            "numpy.testing._private.utils.runstring",
        ),
        # Hidden inside an otherwise FLAME-looking dict, after allowed arrays.
        "nested in model dict": (
            pickle.dumps({"v_template": np.zeros((3, 3)), "f": _Reduce(os.system, touch)}, protocol=4),
            "posix.system",
        ),
        # Behind a chumpy stand-in's state: refused while the state is read.
        "inside chumpy state": (
            b"\x80\x02cchumpy.ch\nCh\n)\x81}U\x01xcos\nsystem\nU\x05touch\x85Rsb.",
            "os.system",
        ),
    }


@pytest.mark.parametrize(
    "name",
    [
        "os.system",
        "posix.system",
        "builtins.eval",
        "__builtin__.eval",
        "subprocess.Popen",
        "commands.Popen",
        "numpy runstring",
        "nested in model dict",
        "inside chumpy state",
    ],
)
def test_malicious_pickles_are_refused_without_side_effects(tmp_path: Path, name: str) -> None:
    marker = tmp_path / "pwned"
    data, refused = _exploits(marker)[name]
    path = _write(tmp_path / "evil.pkl", data)
    with pytest.raises(ValueError, match="refused") as info:
        read_flame_pickle(path)
    assert f"refused class {refused} in pickle" in str(info.value)
    assert str(path) in str(info.value)
    assert not marker.exists()


def test_refusal_happens_in_find_class(tmp_path: Path) -> None:
    unpickler = RestrictedUnpickler(io.BytesIO(b""))
    with pytest.raises(RefusedClassError, match=r"refused class os\.system"):
        unpickler.find_class("os", "system")
    for module, name in [("builtins", "getattr"), ("copyreg", "__newobj__"), ("numpy", "load"), ("scipy.sparse", "load_npz")]:
        with pytest.raises(pickle.UnpicklingError, match="refused"):
            unpickler.find_class(module, name)


def test_reconstructor_cannot_be_turned_into_a_gadget(tmp_path: Path) -> None:
    # copy_reg._reconstructor(set, frozenset, 'x') would call frozenset.__new__ etc.
    data = b"ccopy_reg\n_reconstructor\n(c__builtin__\nset\nc__builtin__\nfrozenset\nS'x'\ntR."
    with pytest.raises(ValueError, match="refused"):
        read_flame_pickle(_write(tmp_path / "r.pkl", data))


# ---------------------------------------------------------------- not FLAME


def test_plain_dict_missing_keys(tmp_path: Path, small_model: dict[str, Any]) -> None:
    del small_model["shapedirs"]
    path = _write(tmp_path / "m.pkl", pickle.dumps(small_model, protocol=2))
    with pytest.raises(ValueError, match=r"not a FLAME model: missing keys \['shapedirs'\]"):
        read_flame_pickle(path)
    path = _write(tmp_path / "d.pkl", pickle.dumps({"a": 1}))
    with pytest.raises(ValueError, match="missing keys") as info:
        read_flame_pickle(path)
    assert all(k in str(info.value) for k in REQUIRED_KEYS)


def test_pickled_list(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="holds a list, expected a dict"):
        read_flame_pickle(_write(tmp_path / "l.pkl", pickle.dumps([1, 2, 3], protocol=2)))


def test_empty_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"not a pickle file \(the file is empty\)"):
        read_flame_pickle(_write(tmp_path / "e.pkl", b""))


@pytest.mark.parametrize("seed", range(5))
def test_random_bytes(tmp_path: Path, seed: int) -> None:
    data = np.random.default_rng(seed).bytes(4096)
    with pytest.raises(ValueError, match="not a pickle file|refused class") as info:
        read_flame_pickle(_write(tmp_path / "r.pkl", data))
    assert str(tmp_path / "r.pkl") in str(info.value)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\x00\x01\x02garbage", r"not a pickle file \(starts with"),
        (b"PK\x03\x04rest", "zip/npz archive"),
        (b"\x80\x09junk", "unknown pickle protocol"),
        (pickle.dumps({"a": np.zeros(1000)}, protocol=2)[:500], "truncated/corrupt"),
    ],
)
def test_not_pickle_messages(tmp_path: Path, data: bytes, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        read_flame_pickle(_write(tmp_path / "x.pkl", data))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        read_flame_pickle(tmp_path / "nope.pkl")


def _break(model: dict[str, Any], key: str) -> str:
    n, j = N_SMALL, N_JOINTS
    if key == "J_regressor":
        model[key] = sp.csc_matrix((j - 1, n))
        return rf"J_regressor has shape \(4, {n}\), expected \(5, {n}\)"
    if key == "posedirs":
        model[key] = np.zeros((n, 3, 35))
        return r"posedirs has shape"
    if key == "weights":
        model[key] = np.zeros((n, j + 1))
        return rf"weights has shape \({n}, 6\), expected \({n}, 5\)"
    if key == "shapedirs":
        model[key] = np.zeros((n + 1, 3, 400))
        return r"shapedirs has shape"
    if key == "f":
        model[key][0, 0] = n
        return rf"f indexes vertices .*only {n} vertices"
    if key == "kintree_table":
        model[key] = np.zeros((3, j), dtype=np.int64)
        return r"kintree_table has shape"
    if key == "parents":
        model["kintree_table"] = np.array([[ROOT_U32, 0, 9, 1, 1], [0, 1, 2, 3, 4]])
        return r"parents out of range"
    if key == "v_template":
        model[key] = model[key].copy()
        model[key][0, 0] = np.nan
        return r"v_template contains NaN"
    if key == "dtype":
        model["f"] = model["f"].astype(np.float64)
        return r"f has dtype float64"
    raise AssertionError(key)


@pytest.mark.parametrize(
    "key",
    ["J_regressor", "posedirs", "weights", "shapedirs", "f", "kintree_table", "parents", "v_template", "dtype"],
)
def test_inconsistent_shapes(tmp_path: Path, small_model: dict[str, Any], key: str) -> None:
    message = _break(small_model, key)
    path = _write(tmp_path / "m.pkl", pickle.dumps(small_model, protocol=2))
    with pytest.raises(ValueError, match=message):
        read_flame_pickle(path)
    with pytest.raises(ValueError, match=message):
        check_flame_layout(small_model)


def test_flame_arrays_rejects_too_many_components(small_model: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="n_shape=301"):
        flame_arrays(small_model, n_shape=301)
    with pytest.raises(ValueError, match="n_expr=101"):
        flame_arrays(small_model, n_expr=101)
    with pytest.raises(ValueError, match=">= 0"):
        flame_arrays(small_model, n_shape=-1)
    small_model["shapedirs"] = small_model["shapedirs"][..., :350]
    with pytest.raises(ValueError, match="only 50 expression"):
        flame_arrays(small_model)
    assert flame_arrays(small_model, n_expr=50)["shapedirs"].shape == (N_SMALL, 3, 350)
    with pytest.raises(ValueError, match="missing keys"):
        flame_arrays({"v_template": np.zeros((3, 3))})


def test_morphable_model_from_flame_real_size(real_size: tuple[Path, dict[str, Any], float]) -> None:
    """The public entry point: a FLAME-layout pickle becomes a working MorphableModel."""
    import torch

    from lego.morphable import MorphableModel

    path, model, _ = real_size
    flame = MorphableModel.from_flame(path, n_shape=300, n_expr=100)
    assert (flame.n_verts, flame.faces.shape[0], flame.n_shape, flame.n_expr) == (N_VERTS, N_FACES, 300, 100)
    assert np.allclose(flame.expression_dirs[:, :, 0].numpy(), model["shapedirs"][:, :, 300], atol=1e-5)
    assert flame.parents == [-1, 0, 1, 1, 1]
    beta = torch.zeros(2, 300)
    beta[0, 0] = 1.0
    out = flame(beta, torch.zeros(2, 100), torch.zeros(2, 15))
    assert out.shape == (2, N_VERTS, 3)
    expected = model["v_template"] + model["shapedirs"][:, :, 0]
    assert np.allclose(out[0].numpy(), expected, atol=1e-4)
    small = MorphableModel.from_flame(path, n_shape=50, n_expr=20)
    assert small.shapedirs.shape == (N_VERTS, 3, 70)
