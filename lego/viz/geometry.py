"""Triangles ready to draw: the ``_Geom`` both backends consume, and how inputs become one.

Owns turning validated meshes and point clouds into ``_Geom``: vertex normals
(through :func:`lego.mesh.vertex_normals`, the package's one implementation),
checker UVs with the seam split, and point clouds as merged icospheres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lego.viz.inputs import _check_faces, _check_verts, _colors, _to_numpy
from lego.viz.texture import _split_seam, cylindrical_uv


@dataclass
class _Geom:
    """Triangles ready for either backend (seams already split)."""

    positions: np.ndarray  # (M, 3) float64, metres
    normals: np.ndarray  # (M, 3) unit
    faces: np.ndarray  # (K, 3) int64
    base: np.ndarray  # (3,) sRGB multiplier
    vcolors: np.ndarray | None  # (M, 3) sRGB or None
    uv: np.ndarray | None  # (M, 2) in checker-tile units (1 unit = 2x2 squares)
    two_sided: bool = True  # False for closed shapes whose insides are never seen


def _normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals as float64 numpy, (N, 3).

    Computed by :func:`lego.mesh.vertex_normals` (torch, float64 in and out).
    Vertices whose incident faces sum to a zero normal (isolated, or only in
    degenerate faces) get +z rather than that function's zero vector: GL
    normalises the interpolated normal, and 0/0 would shade NaN (black).
    """
    import torch

    # lego.mesh imports trimesh (about a second): paid on the first picture, not on `import lego.viz`.
    from lego.mesh import vertex_normals

    n = vertex_normals(torch.as_tensor(verts), torch.as_tensor(faces), validate=True).numpy()
    n[np.linalg.norm(n, axis=1) < 0.5] = (0.0, 0.0, 1.0)  # unit or exactly zero: 0.5 splits them
    return n


def _prepare_mesh(
    verts: Any,
    faces: Any,
    color: Any,
    checkerboard: bool,
    checker_squares: int,
    uv: Any,
) -> _Geom:
    """Validate a mesh and its look (as :func:`lego.viz.render_mesh` takes them) into a ``_Geom``.

    With ``checkerboard`` and no ``uv``, cylindrical UVs are made and faces across
    the back seam are unwelded, so the result may hold more vertices than ``verts``.
    """
    v = _check_verts(verts)
    f = _check_faces(faces, v.shape[0])
    base, vcol = _colors(color, v.shape[0], "color")
    n = _normals(v, f)
    tex_uv = None
    if checkerboard:
        if isinstance(checker_squares, bool) or int(checker_squares) != checker_squares or checker_squares < 1:
            raise ValueError(f"checker_squares must be a positive int, got {checker_squares!r}")
        if uv is None:
            tex_uv = cylindrical_uv(v)
            extra = [v, n] + ([vcol] if vcol is not None else [])
            f, tex_uv, extra = _split_seam(f, tex_uv, extra)
            v, n = extra[0], extra[1]
            vcol = extra[2] if vcol is not None else None
        else:
            tex_uv = _to_numpy(uv, "uv").astype(np.float64)
            if tex_uv.shape != (v.shape[0], 2):
                raise ValueError(f"uv must have shape ({v.shape[0]}, 2), got {tex_uv.shape}")
            if not np.isfinite(tex_uv).all():
                raise ValueError("uv contains NaN or infinite values")
        # One texture tile holds 2x2 squares; u in [0, 1] spans checker_squares.
        tex_uv = tex_uv * (checker_squares / 2.0)
    return _Geom(positions=v, normals=n, faces=f, base=base, vcolors=vcol, uv=tex_uv)


def _wire_geom(verts: Any, faces: Any) -> _Geom:
    """The unsplit mesh for wireframe lines: seam duplicates would only double edges."""
    v = _check_verts(verts)
    f = _check_faces(faces, v.shape[0])
    return _Geom(v, _normals(v, f), f, np.ones(3), None, None)


_SPHERE_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _unit_sphere(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere of radius 1: (V, 3) float64 vertices, (F, 3) int64 faces; cached per level."""
    if subdiv not in _SPHERE_CACHE:
        import trimesh

        s = trimesh.creation.icosphere(subdivisions=subdiv, radius=1.0)
        _SPHERE_CACHE[subdiv] = (np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64))
    return _SPHERE_CACHE[subdiv]


def _spheres(points: np.ndarray, radius: float, colors: np.ndarray) -> _Geom:
    """Merge one small icosphere per point into a single vertex-coloured mesh.

    One merged primitive (instead of pyrender instancing) lets every point carry
    its own colour and costs a single draw call.

    Args:
        points: (P, 3) centres, metres; radius: metres; colors: (P, 3) sRGB.
    """
    sv, sf = _unit_sphere(1 if len(points) <= 20000 else 0)
    p = len(points)
    pos = (points[:, None, :] + radius * sv[None]).reshape(-1, 3)
    nrm = np.broadcast_to(sv[None], (p, len(sv), 3)).reshape(-1, 3)
    fac = (sf[None] + (np.arange(p) * len(sv))[:, None, None]).reshape(-1, 3)
    col = np.repeat(colors, len(sv), axis=0)
    return _Geom(positions=pos, normals=nrm.copy(), faces=fac, base=np.ones(3), vcolors=col, uv=None, two_sided=False)
