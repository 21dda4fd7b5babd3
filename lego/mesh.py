"""Triangle meshes: differentiable geometry, validation, IO, remeshing, proximity.

Two worlds meet here on purpose:

* torch functions (:func:`face_areas`, :func:`face_normals`,
  :func:`vertex_normals`) are differentiable and batched, for use inside
  losses and networks;
* numpy functions (IO, remeshing, :func:`closest_point`) are thin wrappers
  around trimesh, for preparing templates and data once, outside autograd.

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
from scipy.spatial import cKDTree

from lego.utils import atomic_path

__all__ = [
    "Mesh",
    "face_areas",
    "face_normals",
    "vertex_normals",
    "validate_mesh",
    "load_mesh",
    "save_mesh",
    "loop_subdivide",
    "decimate",
    "crop",
    "crop_sphere",
    "sample_point_cloud",
    "closest_point",
    "project_to_surface",
    "vertex_face_barycentrics",
    "remesh_template",
    "REMESH_KINDS",
    "MESH_SUFFIXES",
    "MAX_SUBDIVIDED_VERTS",
    "MAX_CLOSEST_POINT_PAIRS",
]

#: Small enough not to bias real faces, large enough to keep 1/x finite in float32.
_EPS = 1e-12

#: File suffixes :func:`load_mesh` and :func:`save_mesh` understand.
MESH_SUFFIXES = (".obj", ".ply", ".glb")

#: Valid ``kind`` values of :func:`remesh_template`.
REMESH_KINDS = ("original", "loop1", "loop2", "simplified")

#: Most vertices :func:`loop_subdivide` may output (loop2 of FLAME makes ~80k;
#: loop1 of a 202k-vertex scan, ~800k, took 4.4 GB in trimesh and closest_point).
MAX_SUBDIVIDED_VERTS = 400_000

#: (query point, candidate face) pairs per trimesh closest_point call; it holds
#: ~330 bytes per pair, so this bounds its memory to about 1.4 GB.
MAX_CLOSEST_POINT_PAIRS = 2**22

ArrayLike = np.ndarray | torch.Tensor


# --------------------------------------------------------------------------
# differentiable geometry (torch)
# --------------------------------------------------------------------------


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
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    if faces.numel():  # torch would wrap negative indices silently (costs one device sync)
        lo, hi = (int(x) for x in torch.aminmax(faces))
        if lo < 0:
            raise ValueError(f"faces contain negative vertex index {lo}")
        if hi >= verts.shape[-2]:
            raise ValueError(f"face index {hi} out of range for {verts.shape[-2]} vertices")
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


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor, eps: float = _EPS) -> torch.Tensor:
    """Unit vertex normals: the **area-weighted** sum of incident face normals.

    Each face contributes ``area * unit_normal`` (i.e. half its raw cross
    product) to each of its three corners; the sums are then normalised. Note
    that trimesh's ``Trimesh.vertex_normals`` weights by corner *angle*
    instead, so the two differ slightly on irregular meshes.

    Args:
        verts: ``(N, 3)`` or ``(B, N, 3)`` float positions.
        faces: ``(F, 3)`` long vertex indices.
        eps: lower bound on the norm; vertices referenced by no (non-degenerate)
            face get a zero normal instead of NaN.

    Returns:
        ``(N, 3)`` or ``(B, N, 3)`` unit vectors.
    """
    verts = torch.as_tensor(verts)
    faces = torch.as_tensor(faces, device=verts.device).long()
    cross = _face_cross(verts, faces)  # length = 2 * area: the weighting comes for free
    # One copy of each face's vector per corner, laid out like faces.reshape(-1).
    per_corner = cross.unsqueeze(-2).expand(*cross.shape[:-1], 3, 3).reshape(*cross.shape[:-2], -1, 3)
    summed = torch.zeros_like(verts, dtype=cross.dtype).index_add(-2, faces.reshape(-1), per_corner)
    return summed / torch.linalg.vector_norm(summed, dim=-1, keepdim=True).clamp_min(eps)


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


# --------------------------------------------------------------------------
# remeshing (numpy)
# --------------------------------------------------------------------------


def _as_mesh_arrays(verts: ArrayLike, faces: ArrayLike, name: str) -> tuple[np.ndarray, np.ndarray]:
    validate_mesh(verts, faces, name=name, require_surface=True)
    return np.asarray(_to_numpy(verts), dtype=np.float64), np.asarray(_to_numpy(faces), dtype=np.int64)


def loop_subdivide(verts: ArrayLike, faces: ArrayLike, levels: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Loop subdivision: each level splits every face in 4 and smooths.

    Each level adds one vertex per unique edge (``V' = V + E``, ``F' = 4F``),
    boundaries included. The original vertices come first, in their order;
    vertices used by no face stay where they are. Smoothing moves vertices
    slightly off the input surface; see :func:`remesh_template` to put them back.

    Returns:
        ``(verts (V', 3) float64, faces (F', 3) int64)``.

    Raises:
        ValueError: a degenerate mesh, or an output of more than
            :data:`MAX_SUBDIVIDED_VERTS` vertices.
    """
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    v, f = _as_mesh_arrays(verts, faces, "loop_subdivide input")
    if levels == 0:
        return v.copy(), f.copy()
    n_v, n_e, n_f = len(v), len(trimesh.Trimesh(v, f, process=False).edges_unique), len(f)
    for _ in range(levels):  # exact: each edge splits in 2, each face adds 3 inner edges
        n_v, n_e, n_f = n_v + n_e, 2 * n_e + 3 * n_f, 4 * n_f
    if n_v > MAX_SUBDIVIDED_VERTS:
        raise ValueError(
            f"loop{levels} of {len(v):,} vertices would make {n_v:,} vertices; lego supports at "
            f"most {MAX_SUBDIVIDED_VERTS:,} (MAX_SUBDIVIDED_VERTS): decimate first or subdivide less"
        )
    # trimesh asserts on unreferenced vertices: subdivide the used ones, put the rest back.
    used = np.unique(f)
    remap = np.zeros(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    sub_v, sub_f = trimesh.remesh.subdivide_loop(v[used], remap[f], iterations=levels)
    out = np.concatenate([v, sub_v[len(used):]])
    out[used] = sub_v[: len(used)]
    index = np.concatenate([used, np.arange(len(v), len(out))])
    return out.astype(np.float64), index[np.asarray(sub_f, dtype=np.int64)]


def _simplify(v: np.ndarray, f: np.ndarray, face_count: int) -> tuple[np.ndarray, np.ndarray]:
    # Not `percent`: in trimesh 5 it is the fraction to *remove*, an easy trap.
    out = trimesh.Trimesh(v, f, process=False).simplify_quadric_decimation(face_count=int(face_count))
    out.remove_unreferenced_vertices()
    return np.asarray(out.vertices, dtype=np.float64), np.asarray(out.faces, dtype=np.int64)


def _check_decimated(out: tuple[np.ndarray, np.ndarray], target: str) -> tuple[np.ndarray, np.ndarray]:
    """Refuse a decimation that kept no surface (fast_simplification can keep only slivers)."""
    v, f = out
    if len(f) == 0 or not (trimesh.triangles.area(v[f]) > 0).any():
        what = "no faces" if len(f) == 0 else f"{len(f)} faces, all of zero area"
        raise ValueError(f"decimate: {target} gave {what}; remove degenerate faces from the input "
                         "or ask for more")
    return out


def decimate(
    verts: ArrayLike,
    faces: ArrayLike,
    *,
    face_count: int | None = None,
    vertex_count: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric-error decimation (fast_simplification via trimesh).

    Give exactly one target. ``face_count`` is passed straight through;
    ``vertex_count`` is converted with the input's own face/vertex ratio
    (about 2 on closed meshes, less on open ones) and corrected up to three
    times so the result lands within about 5% of the target.

    Returns:
        ``(verts (V', 3) float64, faces (F', 3) int64)``; vertex order is new.

    Raises:
        ValueError: a bad target, a degenerate input, or a result with no
            faces or only zero-area faces.
    """
    v, f = _as_mesh_arrays(verts, faces, "decimate input")
    if (face_count is None) == (vertex_count is None):
        raise ValueError("decimate: give exactly one of face_count or vertex_count")
    if face_count is not None:
        if not 3 < face_count < len(f):
            raise ValueError(f"decimate: face_count must be in (3, {len(f)}), got {face_count}")
        return _check_decimated(_simplify(v, f, face_count), f"face_count={face_count}")
    n_used = len(np.unique(f))
    if not 3 < vertex_count < n_used:
        raise ValueError(f"decimate: vertex_count must be in (3, {n_used}), got {vertex_count}")
    target_faces = vertex_count * len(f) / n_used
    best = None
    for _ in range(4):
        target_faces = int(np.clip(round(target_faces), 4, len(f) - 1))
        out = _simplify(v, f, target_faces)
        err = abs(len(out[0]) - vertex_count) / vertex_count
        if best is None or err < best[0]:
            best = (err, out)
        if err <= 0.05:
            break
        # The V/F ratio of the result is the best predictor for the next try.
        target_faces = target_faces * vertex_count / max(len(out[0]), 1)
    return _check_decimated(best[1], f"vertex_count={vertex_count}")


def crop(
    verts: ArrayLike, faces: ArrayLike, vertex_mask: ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the faces whose three vertices are all in ``vertex_mask``.

    Vertices left unused by the kept faces are dropped (even if in the mask)
    and faces are reindexed; kept vertices keep their relative order.

    Args:
        verts: ``(N, 3)`` positions.
        faces: ``(F, 3)`` indices.
        vertex_mask: ``(N,)`` bool mask (or an integer index array of vertices to keep).

    Returns:
        ``(verts (M, 3), faces (F', 3) int64, kept_vertex_index (M,) int64)``
        where ``new_verts == verts[kept_vertex_index]``.
    """
    v = np.asarray(_to_numpy(verts))
    validate_mesh(v, faces, name="crop input", require_faces=True)
    f = np.asarray(_to_numpy(faces), dtype=np.int64)
    mask = np.asarray(_to_numpy(vertex_mask))
    if mask.dtype != bool:
        idx = mask.astype(np.int64)
        mask = np.zeros(len(v), dtype=bool)
        mask[idx] = True
    if mask.shape != (len(v),):
        raise ValueError(f"crop: vertex_mask must have shape ({len(v)},), got {mask.shape}")
    kept_faces = f[mask[f].all(axis=1)]
    kept = np.unique(kept_faces)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    return v[kept], remap[kept_faces], kept


def crop_sphere(
    verts: ArrayLike, faces: ArrayLike, center: ArrayLike, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`crop` to the vertices within ``radius`` (inclusive) of ``center`` ``(3,)``."""
    v = np.asarray(_to_numpy(verts))
    c = np.asarray(_to_numpy(center), dtype=v.dtype).reshape(3)
    return crop(v, faces, np.linalg.norm(v - c, axis=1) <= radius)


def sample_point_cloud(
    verts: ArrayLike, faces: ArrayLike, n: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` area-uniform random points on the surface, deterministic in ``seed``.

    Returns:
        ``(points (n, 3), face_id (n,) int64, bary (n, 3))``; ``points`` and
        ``bary`` in the float dtype of ``verts`` (float32 for integer input).
    """
    from lego.sampling import sims  # lazy: sampling imports this module

    v = np.asarray(_to_numpy(verts))
    validate_mesh(v, faces, name="sample_point_cloud input", require_surface=True)
    dtype = v.dtype if np.issubdtype(v.dtype, np.floating) else np.float32
    v = v.astype(np.float64)
    f = np.asarray(_to_numpy(faces), dtype=np.int64)
    samples = sims(v, f, n, generator=seed)
    face_id = samples.face_id.cpu().numpy()
    # SurfaceSamples keeps float32 weights; renormalise in float64 so the points
    # lie on their triangles' planes to float64 precision, not float32's.
    bary = samples.bary.cpu().numpy().astype(np.float64)
    bary /= bary.sum(axis=1, keepdims=True)
    points = np.einsum("pk,pkd->pd", bary, v[f[face_id]])
    return points.astype(dtype), face_id, bary.astype(dtype)


# --------------------------------------------------------------------------
# proximity
# --------------------------------------------------------------------------


def _barycentric(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Clipped, renormalised barycentrics of ``points (P,3)`` in ``triangles (P,3,3)``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        bary = trimesh.triangles.points_to_barycentric(triangles, points)
    # Degenerate triangles give NaN/inf; any corner is as good as another there.
    bary = np.where(np.isfinite(bary), bary, 0.0)
    bary = np.clip(bary, 0.0, None)
    total = bary.sum(axis=1, keepdims=True)
    bary = np.where(total > 0, bary / np.where(total > 0, total, 1.0), 1.0 / 3.0)
    return bary


def closest_point(
    verts: ArrayLike, faces: ArrayLike, points: ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface point to each query point.

    Args:
        verts: ``(N, 3)`` surface positions.
        faces: ``(F, 3)`` indices.
        points: ``(P, 3)`` query positions.

    Returns:
        ``(closest (P, 3), face_id (P,) int64, bary (P, 3), distance (P,))``,
        all float64. ``bary`` is clipped to ``>= 0`` and sums to 1, and
        ``closest`` is recomputed from it, so ``closest`` is exactly the
        barycentric combination of ``verts[faces[face_id]]``.

    Memory stays bounded (see :data:`MAX_CLOSEST_POINT_PAIRS`) however far the
    queries are; queries far from the surface are slower.
    """
    v, f = _as_mesh_arrays(verts, faces, "closest_point surface")
    p = np.asarray(_to_numpy(points), dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(p).all():
        raise ValueError(f"closest_point: {int((~np.isfinite(p)).any(axis=1).sum())} query points are NaN/inf")
    if len(p) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    mesh = trimesh.Trimesh(v, f, process=False)
    # trimesh tests every face whose box meets a box around the query reaching its
    # nearest vertex: ~10 faces on average (so 64 is safe) if that vertex is within
    # its longest edge of the query, but up to all F for a far query. Chunk by that.
    reach = np.zeros(len(v))
    np.maximum.at(reach, mesh.edges_unique.reshape(-1), np.repeat(mesh.edges_unique_length, 2))
    used = np.unique(f)
    dist, nearest = cKDTree(v[used]).query(p)
    is_near = dist <= reach[used[nearest]]
    on, face_id = np.empty_like(p), np.empty(len(p), dtype=np.int64)
    for idx, per_query in ((np.flatnonzero(is_near), min(len(f), 64)), (np.flatnonzero(~is_near), len(f))):
        step = max(1, MAX_CLOSEST_POINT_PAIRS // per_query)
        for sel in (idx[i : i + step] for i in range(0, len(idx), step)):
            on[sel], _, face_id[sel] = trimesh.proximity.closest_point(mesh, p[sel])
    tri = v[f[face_id]]
    bary = _barycentric(tri, on)
    closest = np.einsum("pk,pkd->pd", bary, tri)
    return closest, face_id, bary, np.linalg.norm(p - closest, axis=1)


def project_to_surface(
    verts: ArrayLike, faces: ArrayLike, points: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Express ``points (P, 3)`` as barycentric samples on the surface.

    Returns:
        ``(face_id (P,) int64, bary (P, 3) float64)`` of each point's closest
        surface point; evaluating them on ``(verts, faces)`` (or on any
        deformation of it) gives the projected points.
    """
    _, face_id, bary, _ = closest_point(verts, faces, points)
    return face_id, bary


def vertex_face_barycentrics(faces: ArrayLike, n_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """One incident face per vertex and a one-hot barycentric selecting it.

    Args:
        faces: ``(F, 3)`` indices.
        n_verts: ``N``, the number of vertices.

    Returns:
        ``(face_id (N,) int64, bary (N, 3) float64)``, so that evaluating them
        reproduces every vertex exactly.

    Raises:
        ValueError: some vertex is used by no face.
    """
    if faces is None:
        raise ValueError("vertex_face_barycentrics needs faces; got a point cloud (faces=None)")
    f = np.asarray(_to_numpy(faces), dtype=np.int64).reshape(-1, 3)
    flat = f.reshape(-1)
    if flat.size and (flat.min() < 0 or flat.max() >= n_verts):
        raise ValueError(f"face index out of range for {n_verts} vertices")
    used, first = np.unique(flat, return_index=True)  # first corner that uses each vertex
    if len(used) != n_verts:
        missing = np.setdiff1d(np.arange(n_verts), used)
        raise ValueError(
            f"{missing.size} vertices are referenced by no face (first: "
            f"{missing[:5].tolist()}); crop or remove unreferenced vertices first"
        )
    bary = np.zeros((n_verts, 3))
    bary[np.arange(n_verts), first % 3] = 1.0
    return first // 3, bary


def remesh_template(
    verts: ArrayLike, faces: ArrayLike, kind: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A new mesh on the template surface plus where its vertices sit on it.

    Kinds: ``"original"`` (the template itself), ``"loop1"``/``"loop2"`` (one /
    two levels of Loop subdivision), ``"simplified"`` (quadric decimation to
    about 1/4 of the vertices). New vertices are replaced by their closest
    points on the template, so deforming the template and evaluating
    ``(face_id, bary)`` on it deforms the new mesh consistently.

    Returns:
        ``(new_verts (M, 3) float64, new_faces (F', 3) int64,
        face_id (M,) int64, bary (M, 3) float64)`` with
        ``new_verts == sum_k bary[:, k] * verts[faces[face_id, k]]``.
    """
    if kind not in REMESH_KINDS:
        raise ValueError(f"unknown remesh kind {kind!r}; valid kinds: {', '.join(REMESH_KINDS)}")
    v, f = _as_mesh_arrays(verts, faces, "remesh_template input")
    if kind == "original":
        face_id, bary = vertex_face_barycentrics(f, len(v))
        return v.copy(), f.copy(), face_id, bary
    if kind == "simplified":
        new_v, new_f = decimate(v, f, vertex_count=max(4, len(np.unique(f)) // 4))
    else:
        new_v, new_f = loop_subdivide(v, f, levels=int(kind[-1]))
    closest, face_id, bary, _ = closest_point(v, f, new_v)
    return closest, new_f, face_id, bary
