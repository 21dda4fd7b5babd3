"""The FLAME model dict's layout: what ``generic_model.pkl`` must hold, and the arrays lego takes from it.

:func:`check_flame_layout` checks a dict read by :func:`lego.flame_pickle.read_flame_pickle`
(keys, shapes, dtypes, finiteness, the kinematic tree) with messages that name the key;
:func:`flame_arrays` turns it into the model-ready arrays of
:meth:`lego.morphable.MorphableModel.from_flame`.
"""

from __future__ import annotations

import operator
from typing import Any, TypeAlias

import numpy as np
import scipy.sparse as sp

__all__ = ["REQUIRED_KEYS", "FLAME_IDENTITY_COLUMNS", "FLAME_EXPRESSION_COLUMNS", "check_flame_layout",
           "flame_arrays"]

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
