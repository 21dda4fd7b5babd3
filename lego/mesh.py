"""Triangle meshes: differentiable geometry, validation, the Mesh container and IO.

* torch functions (:func:`face_areas`, :func:`face_normals`,
  :func:`vertex_normals`) are differentiable and batched, for use inside
  losses, networks and the renderer;
* :func:`validate_mesh`, :class:`Mesh`, :func:`load_mesh` and :func:`save_mesh`
  check and move meshes in and out of files through trimesh.

Remeshing and proximity (Loop subdivision, decimation, crops, closest point,
template topologies) live in :mod:`lego.remesh`; surface point clouds in
:mod:`lego.sampling`. Their old names here still work.

Conventions: ``verts`` are ``(N, 3)`` (or ``(B, N, 3)`` for the torch
functions) positions in the mesh's own length unit (the synthetic head uses
metres-ish units of about 0.2 across; nothing here assumes a unit); ``faces``
are ``(F, 3)`` int64 vertex indices with counter-clockwise winding seen from
outside, so normals point outward. A barycentric coordinate ``bary`` of a point
on face ``f`` weights that face's three corners in the order of ``faces[f]``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from lego.utils import atomic_path

__all__ = ["Mesh", "face_areas", "face_normals", "vertex_normals", "validate_mesh", "load_mesh", "save_mesh",
           "MESH_SUFFIXES"]

#: Small enough not to bias real faces, large enough to keep 1/x finite in float32.
_EPS = 1e-12

#: File suffixes :func:`load_mesh` and :func:`save_mesh` understand.
MESH_SUFFIXES = (".obj", ".ply", ".glb")


ArrayLike = np.ndarray | torch.Tensor


# --------------------------------------------------------------------------
# differentiable geometry (torch)
# --------------------------------------------------------------------------


def _check_face_indices(verts: torch.Tensor, faces: torch.Tensor) -> None:
    """Shapes ``(..., N, 3)`` / ``(F, 3)`` and indices in ``[0, N)``: torch would wrap negative ones silently."""
    if verts.ndim < 2 or verts.shape[-1] != 3:
        raise ValueError(f"verts must have shape (N, 3) or (B, N, 3), got {tuple(verts.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    if faces.numel():  # costs one device sync
        lo, hi = (int(x) for x in torch.aminmax(faces))
        if lo < 0:
            raise ValueError(f"faces contain negative vertex index {lo}")
        if hi >= verts.shape[-2]:
            raise ValueError(f"face index {hi} out of range for {verts.shape[-2]} vertices")


def _face_cross(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unnormalised face normals ``(v1 - v0) x (v2 - v0)``, shape ``(..., F, 3)``.

    Their length is twice the face area, which is what makes area weighting free.
    """
    verts = torch.as_tensor(verts)
    if not verts.is_floating_point():
        verts = verts.to(torch.get_default_dtype())
    faces = torch.as_tensor(faces, device=verts.device).long()
    if verts.ndim < 2 or verts.shape[-1] != 3:
        raise ValueError(f"verts must have shape (N, 3) or (B, N, 3), got {tuple(verts.shape)}")
    _check_face_indices(verts, faces)
    v0 = verts[..., faces[:, 0], :]
    v1 = verts[..., faces[:, 1], :]
    v2 = verts[..., faces[:, 2], :]
    return torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)


def face_areas(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Triangle areas.

    Args:
        verts: ``(N, 3)`` or ``(B, N, 3)`` float positions.
        faces: ``(F, 3)`` long vertex indices.

    Returns:
        ``(F,)`` or ``(B, F)`` areas in squared length units. Degenerate faces
        give exactly 0 with a finite (zero) gradient.

    Raises:
        ValueError: bad shapes, or face indices negative or out of range (as
            in :func:`face_normals` and :func:`vertex_normals`).
    """
    # vector_norm's backward is defined as 0 at the origin, so no eps is needed.
    return 0.5 * torch.linalg.vector_norm(_face_cross(verts, faces), dim=-1)


def face_normals(verts: torch.Tensor, faces: torch.Tensor, eps: float = _EPS) -> torch.Tensor:
    """Unit outward face normals (right-hand rule on the face winding).

    Args:
        verts: ``(N, 3)`` or ``(B, N, 3)`` float positions.
        faces: ``(F, 3)`` long vertex indices.
        eps: lower bound on the norm before dividing; degenerate faces get a
            zero (not NaN) normal.

    Returns:
        ``(F, 3)`` or ``(B, F, 3)`` unit vectors.
    """
    cross = _face_cross(verts, faces)
    return cross / torch.linalg.vector_norm(cross, dim=-1, keepdim=True).clamp_min(eps)


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor, eps: float = _EPS, *,
                   validate: bool = True) -> torch.Tensor:
    """Unit vertex normals: the **area-weighted** sum of incident face normals.

    Each face contributes ``area * unit_normal`` (i.e. half its raw cross
    product) to each of its three corners; the sums are then normalised. Note
    that trimesh's ``Trimesh.vertex_normals`` weights by corner *angle*
    instead, so the two differ slightly on irregular meshes. This is the one
    implementation in the package (the renderer calls it on every render).

    Args:
        verts: ``(N, 3)`` or ``(B, N, 3)`` float positions.
        faces: ``(F, 3)`` long vertex indices.
        eps: lower bound on the norm; vertices referenced by no (non-degenerate)
            face get a zero normal instead of NaN.
        validate: check shapes and index range (one device sync); callers that
            have already checked ``faces`` (the renderer) pass False.

    Returns:
        ``(N, 3)`` or ``(B, N, 3)`` unit vectors.
    """
    verts = torch.as_tensor(verts)
    if not verts.is_floating_point():
        verts = verts.to(torch.get_default_dtype())
    faces = torch.as_tensor(faces, device=verts.device).long()
    if validate:
        _check_face_indices(verts, faces)
    single = verts.ndim == 2
    v = verts.unsqueeze(0) if single else verts.reshape(-1, *verts.shape[-2:])
    bsz, n_verts, _ = v.shape
    # Coordinate planes with 1-D scatters: several times faster on CPU than (..., 3) rows.
    p = list(v.unbind(-1))  # (B, N) planes
    c0, c1, c2 = (faces[:, k] for k in range(3))
    e1 = [t.index_select(1, c1) - t.index_select(1, c0) for t in p]
    e2 = [t.index_select(1, c2) - t.index_select(1, c0) for t in p]
    cross = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]]
    # Each face adds its doubled-area normal to its three corners.
    idx = (faces.t().unsqueeze(0) + (torch.arange(bsz, device=v.device) * n_verts).view(-1, 1, 1)).reshape(-1)
    acc = [torch.zeros(bsz * n_verts, dtype=v.dtype, device=v.device).index_add_(
        0, idx, c.unsqueeze(1).expand(bsz, 3, -1).reshape(-1)) for c in cross]
    n = torch.stack(acc, -1).reshape(bsz, n_verts, 3)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(eps)
    return n[0] if single else n.reshape(verts.shape)


# --------------------------------------------------------------------------
# container and validation
# --------------------------------------------------------------------------


def _to_numpy(x: ArrayLike | None) -> np.ndarray | None:
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def validate_mesh(
    verts: ArrayLike,
    faces: ArrayLike | None = None,
    *,
    name: str = "mesh",
    require_faces: bool = False,
    require_surface: bool = False,
) -> None:
    """Raise ``ValueError`` naming the first problem found with a mesh.

    Args:
        verts: ``(N, 3)`` positions, numpy or torch.
        faces: ``(F, 3)`` integer indices, or ``None`` for a point cloud.
        name: what to call the mesh in messages (a file name, "template", ...).
        require_faces: also reject point clouds and meshes with zero faces.
        require_surface: also reject degenerate surfaces (implies
            ``require_faces``): all vertices at one point, or zero total area.
            Proximity queries on them cost (queries x faces) memory.

    Raises:
        ValueError: empty, wrong shape, non-finite vertices, non-integer or
            out-of-range face indices, missing faces or a degenerate surface
            when required.
    """
    v = _to_numpy(verts)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name}: verts must have shape (N, 3), got {v.shape}")
    if v.shape[0] == 0:
        raise ValueError(f"{name}: empty mesh (no vertices)")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise ValueError(f"{name}: verts must be real numbers, got dtype {v.dtype}")
    finite = np.isfinite(v).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"{name}: {bad.size} vertices are non-finite (NaN/inf), first at index {int(bad[0])}"
        )
    f = _to_numpy(faces)
    if f is None or f.size == 0:
        if require_faces or require_surface:
            got = "a point cloud (faces=None)" if f is None else "0 faces"
            raise ValueError(f"{name}: no faces where faces are needed; got {got}")
        if f is None:
            return
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name}: faces must have shape (F, 3) (triangles), got {f.shape}")
    if f.size == 0:
        return
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name}: faces must be integer indices, got dtype {f.dtype}")
    lo, hi = int(f.min()), int(f.max())
    if lo < 0:
        raise ValueError(f"{name}: faces contain negative vertex index {lo}")
    if hi >= v.shape[0]:
        raise ValueError(
            f"{name}: face index {hi} out of range for {v.shape[0]} vertices"
        )
    if require_surface:
        v = v.astype(np.float64)
        # Relative to the coordinates' size: float32 cannot resolve less anyway.
        extent = float(np.ptp(v, axis=0).max())
        if extent <= 1e-9 * float(np.abs(v).max()):
            raise ValueError(f"{name}: degenerate mesh: all {len(v)} vertices are at one point "
                             f"(bounding box extent {extent:.3g}); it has no surface")
        area = float(trimesh.triangles.area(v[f]).sum())
        if area <= 1e-10 * extent**2:
            raise ValueError(f"{name}: degenerate mesh: total area {area:.3g}; all {len(f)} faces "
                             "are collinear or collapsed, so it has no surface")


@dataclass
class Mesh:
    """A triangle mesh or, with ``faces=None``, a point cloud.

    Attributes:
        verts: ``(N, 3)`` float32 positions.
        faces: ``(F, 3)`` int64 indices, or ``None`` for a point cloud.
    """

    verts: np.ndarray
    faces: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.verts = np.ascontiguousarray(_to_numpy(self.verts), dtype=np.float32)
        if self.faces is not None:
            self.faces = np.ascontiguousarray(_to_numpy(self.faces), dtype=np.int64)

    @property
    def n_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def n_faces(self) -> int:
        """Number of faces; 0 for a point cloud."""
        return 0 if self.faces is None else int(self.faces.shape[0])

    @property
    def is_point_cloud(self) -> bool:
        return self.faces is None

    def to_trimesh(self) -> trimesh.Trimesh | trimesh.PointCloud:
        """A trimesh object with the same vertex order (``process=False``)."""
        if self.faces is None:
            return trimesh.PointCloud(self.verts)
        return trimesh.Trimesh(self.verts, self.faces, process=False)


# --------------------------------------------------------------------------
# IO
# --------------------------------------------------------------------------


def _check_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unsupported mesh format {suffix!r}; use one of {MESH_SUFFIXES}")
    return suffix


def _is_utf8(path: Path) -> bool:
    try:
        path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _check_float32(verts: np.ndarray, name: str) -> None:
    """Reject coordinates that become inf in float32, the dtype :class:`Mesh` stores."""
    with np.errstate(over="ignore"):
        bad = ~np.isfinite(np.asarray(verts, dtype=np.float32)).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{name}: {int(bad.sum())} vertices have coordinates beyond the float32 range "
            f"(|x| > 3.4e38), first at index {int(np.flatnonzero(bad)[0])}; rescale the mesh"
        )


# A face corner whose vertex index is 0: OBJ counts from 1 (or from -1 backwards).
_OBJ_ZERO_INDEX = re.compile(rb"^[ \t]*f[ \t][^\n#]*?(?<=[ \t])[-+]?0+(?=[/ \t\r\n#]|$)", re.M)


def _check_file_counts(path: Path, suffix: str, n_verts: int, n_faces: int) -> None:
    """Catch what trimesh reads silently: OBJ index 0, PLY bodies shorter than their header."""
    if suffix == ".obj":
        data = path.read_bytes()
        if m := _OBJ_ZERO_INDEX.search(data):
            line = data.count(b"\n", 0, m.start()) + 1
            raise ValueError(f"{path}: line {line}: face index 0 is illegal in OBJ (indices start at 1)")
    elif suffix == ".ply":
        with path.open("rb") as fh:
            header = fh.read(1 << 16).split(b"end_header", 1)[0]
        declared = {k.decode(): int(n) for k, n in re.findall(rb"^element[ \t]+(\w+)[ \t]+(\d+)", header, re.M)}
        # trimesh reads only what is there; polygons only add triangles, so fewer means missing.
        for element, plural, got in (("vertex", "vertices", n_verts), ("face", "faces", n_faces)):
            if got < declared.get(element, 0):
                raise ValueError(f"{path}: header declares {declared[element]} {plural}, file holds {got} "
                                 "(truncated file?)")


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read an OBJ, PLY (mesh or point cloud) or GLB file, keeping vertex order.

    A GLB scene with several meshes is flattened (node transforms applied)
    into one mesh; a file with vertices but no faces becomes a point cloud
    (``faces=None``).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: unsupported suffix, unreadable / garbage / empty /
            truncated file, an OBJ face index 0, coordinates beyond float32,
            or a mesh that fails :func:`validate_mesh`; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    suffix = _check_suffix(path)
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file (0 bytes)")
    # No force="mesh": it silently turns a PLY point cloud into an empty mesh.
    # maintain_order: the OBJ reader otherwise drops unreferenced vertices.
    kwargs = {"maintain_order": True} if suffix == ".obj" else {}
    try:
        loaded = trimesh.load(path, process=False, **kwargs)
    except Exception as exc:  # trimesh raises anything from ValueError to ImportError on garbage
        reason = f"{type(exc).__name__}: {exc}"
        if suffix == ".obj" and not _is_utf8(path):
            # trimesh's fallback decoder needs charset_normalizer; say what is really wrong.
            reason = "the file is not UTF-8 text (binary data in an OBJ?)"
        raise ValueError(
            f"{path}: could not parse as {suffix[1:].upper()} (corrupt or not a mesh file): {reason}"
        ) from exc

    geoms = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.vertices)]
    clouds = [g for g in geoms if isinstance(g, trimesh.PointCloud) and len(g.vertices)]
    if meshes:
        mesh = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
        verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        if faces.size == 0:
            faces = None
    elif clouds:
        verts, faces = np.concatenate([np.asarray(c.vertices) for c in clouds]), None
    else:
        raise ValueError(f"{path}: no vertices found (empty or unrecognised mesh file)")
    _check_file_counts(path, suffix, len(verts), 0 if faces is None else len(faces))
    validate_mesh(verts, faces, name=str(path))
    _check_float32(verts, str(path))
    return Mesh(verts, faces)


def save_mesh(path: str | os.PathLike, verts: ArrayLike, faces: ArrayLike | None = None) -> Path:
    """Write a mesh (or, with ``faces=None``, a point cloud) atomically.

    The format follows the suffix (``.obj``, ``.ply``, ``.glb``). Input is
    validated first, so a bad mesh leaves nothing on disk.

    Args:
        path: destination file.
        verts: ``(N, 3)`` positions, numpy or torch.
        faces: ``(F, 3)`` indices, numpy or torch, or ``None``.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    _check_suffix(path)
    validate_mesh(verts, faces, name=str(path))
    _check_float32(_to_numpy(verts), str(path))
    mesh = Mesh(_to_numpy(verts), _to_numpy(faces))
    with atomic_path(path) as tmp:
        mesh.to_trimesh().export(tmp)
    return path
