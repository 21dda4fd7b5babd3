"""Argument checks shared by every viz entry point: arrays, sizes, colours.

Everything here turns user input (numpy, torch, nested lists, colour names) into
validated float64 / int64 numpy arrays, or raises ``ValueError`` naming the
argument, before any renderer is touched. Colour *parsing* lives here too
(``_rgb``, ``_colors``); what colours mean on a surface is :mod:`lego.viz.texture`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import torch

    ArrayLike = np.ndarray | torch.Tensor | Sequence[Sequence[float]]
else:
    ArrayLike = Any


def _to_numpy(x: Any, name: str) -> np.ndarray:
    """Torch tensor / sequence -> numpy array (no copy when already numpy)."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as exc:  # ragged lists etc.
        raise ValueError(f"{name}: cannot convert to an array ({exc})") from exc


def _check_verts(verts: Any, name: str = "verts") -> np.ndarray:
    """(N, 3) finite real positions -> float64 (N, 3); N >= 1."""
    v = _to_numpy(verts, name)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N >= 1, got {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise ValueError(f"{name} must be real numbers, got dtype {v.dtype}")
    v = v.astype(np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return v


def _check_faces(faces: Any, n_verts: int) -> np.ndarray:
    """(F, 3) vertex indices in ``[0, n_verts)`` -> int64 (F, 3); F >= 1."""
    f = _to_numpy(faces, "faces")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {f.shape}")
    if np.issubdtype(f.dtype, np.floating):
        # Some loaders hand back float faces; accept them only when they are whole.
        if not np.isfinite(f).all() or not np.all(f == np.round(f)):
            raise ValueError("faces must be integer vertex indices")
    elif not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= n_verts:
        raise ValueError(f"faces index vertices outside [0, {n_verts}): range {f.min()}..{f.max()}")
    return f


def _rgb(color: Any, name: str) -> np.ndarray:
    """A single colour: (3,)/(4,) floats in [0, 1], uint8 triple, or a matplotlib name -> (3,) float64."""
    if isinstance(color, str):
        from matplotlib.colors import to_rgb

        try:
            return np.array(to_rgb(color), dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{name}: unknown colour {color!r}") from exc
    c = _to_numpy(color, name)
    if c.shape not in ((3,), (4,)):
        raise ValueError(f"{name} must be an RGB triple, got shape {c.shape}")
    if np.issubdtype(c.dtype, np.integer) and c.dtype != np.bool_ and c.max() > 1:
        c = c / 255.0
    c = c[:3].astype(np.float64)
    if not np.isfinite(c).all() or c.min() < 0 or c.max() > 1:
        raise ValueError(f"{name} must lie in [0, 1], got {c}")
    return c


def _colors(color: Any, n: int, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """One colour or ``n`` of them -> (base (3,), per-item (n, 3) or None); sRGB in [0, 1].

    Per-item colours come back with a white base, so ``base * per_item`` is always
    the colour to show.
    """
    if isinstance(color, str):
        return _rgb(color, name), None
    c = _to_numpy(color, name)
    if c.ndim == 1:
        return _rgb(c, name), None
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise ValueError(f"{name} must be an RGB triple or shape ({n}, 3), got {c.shape}")
    if np.issubdtype(c.dtype, np.integer) and c.dtype != np.bool_:
        c = c / 255.0
    c = c[:, :3].astype(np.float64)
    if not np.isfinite(c).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return np.ones(3), np.clip(c, 0.0, 1.0)


def _check_size(size: Any) -> int:
    """Image side in pixels: an int in [8, 8192]."""
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 8 or size > 8192:
        raise ValueError(f"size must be an int in [8, 8192], got {size!r}")
    return int(size)


def _check_point_size(point_size: float) -> float:
    """Dot diameter in pixels: a positive finite number."""
    if not np.isfinite(point_size) or point_size <= 0:
        raise ValueError(f"point_size must be a positive number of pixels, got {point_size}")
    return float(point_size)


def _points_and_colors(points: Any, color: Any, name: str = "points") -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) positions and one or P colours -> float64 (P, 3) positions, (P, 3) sRGB colours."""
    p = _check_verts(points, name)
    base, per = _colors(color, len(p), "point_color" if name == "points" else "color")
    cols = per if per is not None else np.broadcast_to(base, (len(p), 3)).copy()
    return p, cols
