"""Remeshing and proximity: the template surface in other topologies, and points on it.

Thin numpy wrappers around trimesh (Loop subdivision, quadric decimation via
fast-simplification, crops, closest point) for preparing templates and data
once, outside autograd. Every function refuses degenerate input (all vertices
at one point, zero area) and sizes beyond what it supports, with a message.

Conventions as in :mod:`lego.mesh`: ``verts (N, 3)``, ``faces (F, 3)`` int64
with counter-clockwise winding; a barycentric ``bary`` of a point on face ``f``
weights that face's corners in the order of ``faces[f]``.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from lego.mesh import ArrayLike, _to_numpy, validate_mesh

__all__ = ["loop_subdivide", "decimate", "crop", "crop_sphere", "closest_point", "ClosestPointIndex",
           "OneRingClosestPoint", "project_to_surface", "vertex_face_barycentrics", "remesh_template", "REMESH_KINDS",
           "MAX_SUBDIVIDED_VERTS", "MAX_CLOSEST_POINT_PAIRS", "stray_points", "STRAY_NEIGHBOURS", "STRAY_FACTOR"]

#: :func:`stray_points`' neighbourhood, and how many times the typical spacing counts as stray.
STRAY_NEIGHBOURS, STRAY_FACTOR = 8, 3.0

#: Valid ``kind`` values of :func:`remesh_template`.
REMESH_KINDS = ("original", "loop1", "loop2", "simplified")

#: Most vertices :func:`loop_subdivide` may output (loop2 of FLAME makes ~80k;
#: loop1 of a 202k-vertex scan, ~800k, took 4.4 GB in trimesh and closest_point).
MAX_SUBDIVIDED_VERTS = 400_000

#: (query point, candidate face) pairs per trimesh closest_point call; it holds
#: ~330 bytes per pair, so this bounds its memory to about 1.4 GB.
MAX_CLOSEST_POINT_PAIRS = 2**22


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


# --------------------------------------------------------------------------
# proximity
# --------------------------------------------------------------------------


def stray_points(points: ArrayLike, *, neighbours: int = STRAY_NEIGHBOURS, factor: float = STRAY_FACTOR) -> np.ndarray:
    """``(P,)`` bool: the points of a cloud that lie far from the rest (a scan's outliers).

    Each point's spacing is its mean distance to its ``neighbours`` nearest others; a point is stray
    when its spacing is more than ``factor`` times the cloud's median spacing. On a scanned surface the
    spacing varies a few times at most; a point in the air around the head has none close. (Comparing
    a point with its own neighbours' spacing instead keeps clusters of outliers, each close to the
    others: measured, it kept outliers 12 cm off.) On held-out tiny-head clouds of 3k points with 5 %
    of them uniform in the head's box, factor 3 drops 99 of the 150 outliers and no surface point,
    and MAGE + refinement lands 0.49 mm from the true face, against 0.44 mm for the clean cloud and
    76 mm with the outliers in (``benchmarks/foreign_inputs.py``). A cloud of very uneven density
    loses its sparse parts: the ICT head's vertices read as a cloud lose 246 of 5,268 (its scalp is
    meshed far coarser than its face).

    Raises:
        ValueError: points that are not ``(P, 3)`` with ``P > neighbours``, or a factor that is not > 1.
    """
    p = np.asarray(_to_numpy(points), dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) <= neighbours:
        raise ValueError(f"stray_points needs a (P, 3) cloud of more than {neighbours} points, got shape {p.shape}")
    if not factor > 1:
        raise ValueError(f"factor must be > 1 (times the median spacing), got {factor!r}")
    distance, _ = cKDTree(p).query(p, k=neighbours + 1)  # the first neighbour is the point itself
    spacing = distance[:, 1:].mean(1)
    return spacing > factor * np.median(spacing)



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


def _query_points(points: ArrayLike, who: str) -> np.ndarray:
    """``(P, 3)`` float64 query points, refused with ``who`` in the message if any is NaN/inf."""
    p = np.asarray(_to_numpy(points), dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(p).all():
        raise ValueError(f"{who}: {int((~np.isfinite(p)).any(axis=1).sum())} query points are NaN/inf")
    return p


def _no_closest_points() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The answer to no queries: ``(closest, face_id, bary, distance)`` with P = 0."""
    return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)


class ClosestPointIndex:
    """A surface prepared for many closest-point queries (its k-d tree and triangle tree built once).

    ``ClosestPointIndex(verts, faces).query(points)`` equals
    ``closest_point(verts, faces, points)``; build one when the same surface
    (a template) is queried again and again.
    """

    def __init__(self, verts: ArrayLike, faces: ArrayLike) -> None:
        v, f = _as_mesh_arrays(verts, faces, "closest_point surface")
        self.verts, self.faces = v, f
        self.mesh = trimesh.Trimesh(v, f, process=False)
        # trimesh tests every face whose box meets a box around the query reaching its
        # nearest vertex: ~10 faces on average (so 64 is safe) if that vertex is within
        # its longest edge of the query, but up to all F for a far query. Chunk by that.
        reach = np.zeros(len(v))
        np.maximum.at(reach, self.mesh.edges_unique.reshape(-1), np.repeat(self.mesh.edges_unique_length, 2))
        self._used = np.unique(f)
        self._reach = reach[self._used]
        self._tree = cKDTree(v[self._used])

    def query(self, points: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(closest (P, 3), face_id (P,), bary (P, 3), distance (P,))``, as :func:`closest_point`."""
        v, f = self.verts, self.faces
        p = _query_points(points, "closest_point")
        if len(p) == 0:
            return _no_closest_points()
        dist, nearest = self._tree.query(p)
        is_near = dist <= self._reach[nearest]
        on, face_id = np.empty_like(p), np.empty(len(p), dtype=np.int64)
        for idx, per_query in ((np.flatnonzero(is_near), min(len(f), 64)), (np.flatnonzero(~is_near), len(f))):
            step = max(1, MAX_CLOSEST_POINT_PAIRS // per_query)
            for sel in (idx[i : i + step] for i in range(0, len(idx), step)):
                on[sel], _, face_id[sel] = trimesh.proximity.closest_point(self.mesh, p[sel])
        tri = v[f[face_id]]
        bary = _barycentric(tri, on)
        closest = np.einsum("pk,pkd->pd", bary, tri)
        return closest, face_id, bary, np.linalg.norm(p - closest, axis=1)


class OneRingClosestPoint:
    """Fast approximate closest points on a surface whose vertices move but whose faces do not.

    For each query, the nearest vertex is found by a k-d tree and the closest point
    is taken on the triangles around that vertex (its one-ring), all pairs in one
    vectorized pass. That is exact whenever the true closest point lies in that
    one-ring, which is the usual case for a query near a well-shaped mesh; a query
    far off, or near a thin fold, may get a slightly farther point. Measured on
    the template with queries up to 2 mm off: 89 % of them agree with
    :class:`ClosestPointIndex` to 1e-9 m, the rest differ by 2e-6 m on average
    (at most 22 um, and the one-ring's point is as often the closer one), at
    about a fourteenth of its time (8.5 ms against 120 ms for 2,289 queries).
    Meant for fits that re-match every few steps (``lego.mage.refine_latent``).

    Args:
        faces: ``(F, 3)`` the fixed faces; n_verts: the vertex count.
    """

    def __init__(self, faces: ArrayLike, n_verts: int) -> None:
        f = np.asarray(_to_numpy(faces), dtype=np.int64)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= n_verts:
            raise ValueError(f"OneRingClosestPoint: faces must be (F, 3) indices below {n_verts}, got shape {f.shape}")
        self.faces, self.n_verts = f, n_verts
        self._valence = np.bincount(f.ravel(), minlength=n_verts)
        self._ring = np.argsort(f.ravel(), kind="stable") // 3  # faces around vertex 0, then 1, ...
        self._ring_start = np.cumsum(self._valence) - self._valence

    def query(self, verts: ArrayLike, points: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(closest (P, 3), face_id (P,), bary (P, 3), distance (P,))`` on the surface ``verts (N, 3)``."""
        v = np.asarray(_to_numpy(verts), dtype=np.float64)
        p = _query_points(points, "OneRingClosestPoint")
        if v.shape != (self.n_verts, 3):
            raise ValueError(f"OneRingClosestPoint: verts must be ({self.n_verts}, 3), got {v.shape}")
        if len(p) == 0:
            return _no_closest_points()
        _, nearest = cKDTree(v).query(p)
        count = self._valence[nearest]
        if (count == 0).any():
            raise ValueError("OneRingClosestPoint: a query's nearest vertex belongs to no face")
        owner = np.repeat(np.arange(len(p)), count)  # one row per (query, ring face) pair
        first = np.cumsum(count) - count
        slot = np.arange(len(owner)) - first[owner]
        face_id = self._ring[self._ring_start[nearest][owner] + slot]
        tri = v[self.faces[face_id]]
        on = trimesh.triangles.closest_point(tri, p[owner])
        d2 = np.square(on - p[owner]).sum(1)
        best_d2 = np.minimum.reduceat(d2, first)
        # The first pair of each query reaching its minimum (scan backwards so the first wins).
        winners = np.flatnonzero(d2 == best_d2[owner])[::-1]
        best = np.empty(len(p), dtype=np.int64)
        best[owner[winners]] = winners
        bary = _barycentric(tri[best], on[best])
        closest = np.einsum("pk,pkd->pd", bary, tri[best])
        return closest, face_id[best], bary, np.linalg.norm(p - closest, axis=1)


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
    queries are; queries far from the surface are slower. For many queries on
    one surface, build a :class:`ClosestPointIndex` once.
    """
    return ClosestPointIndex(verts, faces).query(points)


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
