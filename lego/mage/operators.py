"""Discrete surface operators for DiffusionNet: mass, Laplacian, spectrum, tangent gradients.

DiffusionNet (Sharp et al., ACM TOG 2022) needs, per surface, a handful of
precomputed operators that depend only on the geometry, never on the network:

* the lumped mass ``M`` (vertex areas, m^2) and the cotangent Laplacian ``L``
  (the positive semi-definite "weak" form, dimensionless), both from
  ``robust_laplacian`` (the intrinsic-Delaunay / tufted-cover Laplacian of
  Sharp & Crane 2020, which stays well behaved on non-manifold meshes and point
  clouds);
* the first ``k`` eigenpairs of ``L phi = lambda M phi`` (``lambda`` in 1/m^2,
  ``phi`` M-orthonormal, so ``phi.T @ (mass[:, None] * phi) == I``), the basis
  the spectral diffusion works in;
* a tangent frame per vertex and two sparse matrices ``grad_x, grad_y`` that map
  a scalar per vertex to its gradient in that frame (1/m times the field's unit).

:func:`surface_operators` computes them for a triangle mesh or a point cloud
(``faces=None``) and caches them in memory and on disk, keyed by the content of
the input, so an encoder seeing the same mesh twice pays once.

Units and normalization: everything is computed on the vertices **as given**
(the package works in meters), with no centring or rescaling. A learned
diffusion time is therefore in m^2 and ``exp(-lambda * t)`` is unitless;
rescaling a surface by ``s`` scales ``evals`` by ``1/s^2``, ``mass`` by ``s^2``.

Disconnected surfaces are fine: each connected component adds one zero
eigenvalue (its constant function), and the shift-invert solve below uses a
*negative* shift, so ``L - sigma M`` stays positive definite and the factorization
never meets the null space. Vertices that no face uses are refused (each would be
a component of its own and take one of the ``k`` eigenpairs).
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import hashlib
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import robust_laplacian
import scipy
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as sla
import torch
from scipy.spatial import cKDTree

from lego.mage.operator_store import (
    OPERATOR_VERSION,
    SurfaceOperators,
    TorchOperators,
    clear_operator_cache,
    default_cache_dir,
    disk_load,
    disk_save,
    frozen_operators,
    memory_get,
    memory_put,
)
from lego.mesh import ArrayLike, _to_numpy, validate_mesh, vertex_normals

__all__ = ["SurfaceOperators", "TorchOperators", "surface_operators", "operator_key", "tangent_frames",
           "default_cache_dir", "clear_operator_cache", "OPERATOR_VERSION", "CLOUD_NEIGHBORS"]

#: Neighbours per point of a cloud, for its Laplacian, normals and gradients
#: (robust_laplacian's default; DiffusionNet uses the same count for gradients).
CLOUD_NEIGHBORS = 30

#: Up to this many vertices a dense symmetric eigensolver is faster than ARPACK.
_DENSE_EIG_MAX = 600

#: Tikhonov term of the per-vertex 2x2 least-squares systems, relative to their
#: trace; keeps a vertex whose neighbours are collinear finite (its gradient
#: across the line is then 0) while biasing regular vertices by ~1e-6.
_GRAD_REG = 1e-6


# --------------------------------------------------------------------------
# input checks and keys
# --------------------------------------------------------------------------


def _check_input(verts: ArrayLike, faces: ArrayLike | None, k: int,
                 normals: ArrayLike | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"surface_operators: k (the number of eigenpairs) must be an integer >= 1, got {k!r}")
    name = "surface_operators input"
    if faces is None:
        validate_mesh(verts, None, name=name)
    else:
        validate_mesh(verts, faces, name=name, require_surface=True)
    v = np.ascontiguousarray(_to_numpy(verts), dtype=np.float64)
    f = None if faces is None else np.ascontiguousarray(_to_numpy(faces), dtype=np.int64)
    n = len(v)
    if n < k + 1:
        raise ValueError(f"surface_operators: {n} vertices cannot give k={k} eigenpairs; "
                         f"need at least k + 1 = {k + 1} (lower k)")
    if f is None:
        extent = float(np.ptp(v, axis=0).max())
        if extent <= 1e-9 * max(float(np.abs(v).max()), 1e-300):
            raise ValueError(f"{name}: degenerate point cloud: all {n} points are at one point")
    else:
        unused = np.setdiff1d(np.arange(n), f.ravel(), assume_unique=False)
        if unused.size:
            raise ValueError(f"{name}: {unused.size} vertices are used by no face (first at index "
                             f"{int(unused[0])}); remove them (trimesh remove_unreferenced_vertices) "
                             "or pass faces=None to treat the vertices as a point cloud")
    nrm = None
    if normals is not None:
        nrm = np.ascontiguousarray(_to_numpy(normals), dtype=np.float64)
        if nrm.shape != v.shape or not np.isfinite(nrm).all():
            raise ValueError(f"{name}: normals must be finite with the shape of verts {v.shape}, "
                             f"got {nrm.shape}")
    return v, f, nrm


def operator_key(verts: np.ndarray, faces: np.ndarray | None, k: int,
                 normals: np.ndarray | None = None) -> str:
    """The cache key: a SHA-256 of the version, ``k`` and the float64/int64 input bytes."""
    h = hashlib.sha256(f"{OPERATOR_VERSION}|k={int(k)}|cloud_neighbors={CLOUD_NEIGHBORS}".encode())
    for label, a, dtype in (("verts", verts, np.float64), ("faces", faces, np.int64),
                            ("normals", normals, np.float64)):
        if a is None:
            h.update(f"|{label}:none".encode())
            continue
        a = np.ascontiguousarray(a, dtype=dtype)
        h.update(f"|{label}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------
# Laplacian and spectrum
# --------------------------------------------------------------------------


def _laplacian(v: np.ndarray, f: np.ndarray | None) -> tuple[sp.csr_matrix, np.ndarray]:
    if f is None:
        L, M = robust_laplacian.point_cloud_laplacian(v, n_neighbors=min(CLOUD_NEIGHBORS, len(v) - 1))
    else:
        L, M = robust_laplacian.mesh_laplacian(v, f)
    L = sp.csr_matrix(L, dtype=np.float64)
    mass = np.asarray(M.diagonal(), dtype=np.float64)
    if not (np.isfinite(mass).all() and (mass > 0).all() and np.isfinite(L.data).all()):
        raise ValueError("surface_operators: the Laplacian has zero-area or non-finite entries; "
                         "the input is too degenerate (duplicate points, collapsed faces)")
    return L, mass


def _openblas_local_threads():
    """OpenBLAS's per-thread thread-count setter bundled with scipy's wheel, or None."""
    folder = os.path.join(os.path.dirname(scipy.__file__), os.pardir, "scipy.libs")
    for path in sorted(glob.glob(os.path.join(folder, "libscipy_openblas*.so*"))):
        try:
            fn = ctypes.CDLL(path).openblas_set_num_threads_local
        except (OSError, AttributeError):
            continue
        fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
        return fn
    return None


_SET_LOCAL_THREADS = _openblas_local_threads()


@contextlib.contextmanager
def _single_threaded_blas() -> Iterator[None]:
    # ARPACK's own work is BLAS-2 (memory bound): on a 2-core machine under load,
    # threaded OpenBLAS made eigsh 2.5-5x slower (k=64 on 9k vertices: 4.9 s vs
    # 1.9 s). The setting is per calling thread, so nothing else is affected.
    if _SET_LOCAL_THREADS is None:
        yield
        return
    previous = _SET_LOCAL_THREADS(1)
    try:
        yield
    finally:
        _SET_LOCAL_THREADS(previous)


def _eigenpairs(L: sp.csr_matrix, mass: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``k`` eigenpairs of ``L phi = lambda M phi``, ascending, sign-normalised."""
    n = len(mass)
    inv_sqrt = 1.0 / np.sqrt(mass)
    # M is diagonal, so the symmetric standard problem B = M^-1/2 L M^-1/2 has the
    # same eigenvalues; ARPACK's standard mode skips the M-inner products.
    B = sp.csc_matrix(sp.diags(inv_sqrt) @ L @ sp.diags(inv_sqrt))
    B = sp.csc_matrix((B + B.T) * 0.5)
    if n <= _DENSE_EIG_MAX:
        w, u = scipy.linalg.eigh(B.toarray(), subset_by_index=[0, k - 1])
    else:
        w, u = _shift_invert(B, k, area=float(mass.sum()))
    order = np.argsort(w)
    w, u = np.maximum(w[order], 0.0), u[:, order]
    # Signs are arbitrary: fix them so a recomputation gives the same arrays.
    u = u * np.where(u[np.abs(u).argmax(axis=0), np.arange(u.shape[1])] < 0, -1.0, 1.0)
    return w, inv_sqrt[:, None] * u


def _shift_invert(B: sp.csc_matrix, k: int, area: float) -> tuple[np.ndarray, np.ndarray]:
    n = B.shape[0]
    # Weyl: lambda_j ~ 4 pi j / area. A shift a hundredth of lambda_1 below zero keeps
    # B - sigma I positive definite (several zero eigenvalues included) yet close.
    sigma = -0.01 * 4.0 * np.pi / area
    v0 = np.random.default_rng(0).standard_normal(n)  # ARPACK's own start vector differs per call
    error: Exception | None = None
    for _ in range(3):
        try:
            # COLAMD: MMD_AT_PLUS_A fills in less below ~10k vertices but took 85 s
            # (against 1.1 s) to order a 36k-vertex Loop-subdivided head.
            lu = sla.splu(sp.csc_matrix(B - sigma * sp.identity(n, format="csc")), permc_spec="COLAMD")
            op = sla.LinearOperator(B.shape, matvec=lu.solve, dtype=np.float64)
            with _single_threaded_blas():
                return sla.eigsh(B, k=k, sigma=sigma, OPinv=op, v0=v0)
        except (RuntimeError, sla.ArpackError) as exc:  # singular factor or no convergence
            error, sigma = exc, sigma * 10.0
    raise RuntimeError(f"surface_operators: eigsh failed for {n} vertices, k={k}: {error}") from error


# --------------------------------------------------------------------------
# neighbourhoods, normals, frames, gradients
# --------------------------------------------------------------------------


def _mesh_edges(f: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Directed 1-ring edges ``(src, dst)``, each undirected edge both ways, once."""
    src = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    dst = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    code = np.unique(src * n + dst)
    src, dst = code // n, code % n
    keep = src != dst  # collapsed faces repeat an index
    return src[keep], dst[keep]


def _cloud_edges(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directed edges from each point to its nearest neighbours (self and duplicates dropped)."""
    count = min(CLOUD_NEIGHBORS, len(v) - 1)
    dist, idx = cKDTree(v).query(v, k=count + 1)
    src = np.repeat(np.arange(len(v)), count + 1)
    dst, dist = idx.ravel(), dist.ravel()
    keep = (dst != src) & (dist > 0)
    return src[keep], dst[keep]


def _pca_normals(v: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Unit normals: the least-variance direction of each vertex's neighbour offsets."""
    d = v[dst] - v[src]
    cov = np.stack([np.bincount(src, weights=d[:, i] * d[:, j], minlength=len(v))
                    for i in range(3) for j in range(3)], axis=1).reshape(-1, 3, 3)
    _, vec = np.linalg.eigh(cov)  # ascending eigenvalues; an empty neighbourhood gives the identity
    return vec[:, :, 0]


def _orient_cloud_normals(v: np.ndarray, n: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    # PCA leaves the sign open. Point away from the centroid (right for a head's
    # convex bulk), then let a few neighbour majority votes fix concave spots.
    n = n * np.where(np.einsum("ij,ij->i", n, v - v.mean(axis=0)) < 0, -1.0, 1.0)[:, None]
    for _ in range(3):
        vote = np.bincount(src, weights=np.sign(np.einsum("ij,ij->i", n[src], n[dst])), minlength=len(v))
        n = n * np.where(vote < 0, -1.0, 1.0)[:, None]
    return n


def tangent_frames(normals: np.ndarray) -> np.ndarray:
    """Orthonormal right-handed frames ``(N, 3, 3)``, rows ``(x, y, n)``, from non-zero normals ``(N, 3)``.

    ``x`` is the world x axis projected onto the tangent plane (the y axis where
    the normal is within ~25 degrees of x), ``y = n cross x``. Any other choice
    differs by an in-plane rotation per vertex, which the gradient features of
    :mod:`lego.mage.layers` are invariant to.
    """
    n = np.asarray(normals, dtype=np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    ref = np.where((np.abs(n[:, 0]) < 0.9)[:, None], np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    x = ref - np.einsum("ij,ij->i", ref, n)[:, None] * n
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, np.cross(n, x), n], axis=1)


def _normals(v: np.ndarray, f: np.ndarray | None, src: np.ndarray, dst: np.ndarray,
             given: np.ndarray | None) -> np.ndarray:
    if given is not None:
        n = given
    elif f is None:
        return _orient_cloud_normals(v, _pca_normals(v, src, dst), src, dst)
    else:
        n = vertex_normals(torch.from_numpy(v), torch.from_numpy(f)).numpy()
    norm = np.linalg.norm(n, axis=1)
    bad = ~(norm > 1e-8)  # only collapsed faces around the vertex, or a zero given normal
    if bad.any():
        pca = _pca_normals(v, src, dst)
        n = n.copy()
        n[bad] = pca[bad]
    return n


def _gradient_operators(v: np.ndarray, frames: np.ndarray, src: np.ndarray,
                        dst: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Least-squares tangent gradients: ``g_i = argmin sum_j w_ij (u_ij . g - (f_j - f_i))^2``.

    ``u_ij`` is the edge ``v_j - v_i`` in vertex ``i``'s tangent frame, and
    ``w_ij = 1 / |v_j - v_i|^2`` makes every neighbour direction count the same
    whatever its distance (and the 2x2 systems scale-free). Exact for fields
    linear in the tangent plane; vectorised over all edges at once.
    """
    n = len(v)
    e = v[dst] - v[src]
    length2 = np.einsum("ij,ij->i", e, e)
    src, dst, e, length2 = src[length2 > 0], dst[length2 > 0], e[length2 > 0], length2[length2 > 0]
    u = np.stack([np.einsum("ij,ij->i", e, frames[src, 0]), np.einsum("ij,ij->i", e, frames[src, 1])], axis=1)
    w = 1.0 / length2  # coincident vertices (zero-length edges) were dropped above
    a = np.bincount(src, weights=w * u[:, 0] ** 2, minlength=n)
    b = np.bincount(src, weights=w * u[:, 0] * u[:, 1], minlength=n)
    c = np.bincount(src, weights=w * u[:, 1] ** 2, minlength=n)
    reg = _GRAD_REG * (a + c) + 1e-300
    a, c = a + reg, c + reg
    det = a * c - b * b
    # Row i of the gradient: (A_i^-1 w_ij u_ij) on neighbour j, minus their sum on i.
    ia, ib, ic = (c / det)[src], (-b / det)[src], (a / det)[src]
    cx = w * (ia * u[:, 0] + ib * u[:, 1])
    cy = w * (ib * u[:, 0] + ic * u[:, 1])
    rows, cols = np.concatenate([src, src]), np.concatenate([dst, src])
    gx = sp.csr_matrix((np.concatenate([cx, -cx]), (rows, cols)), shape=(n, n))
    gy = sp.csr_matrix((np.concatenate([cy, -cy]), (rows, cols)), shape=(n, n))
    return gx, gy


def _compute(v: np.ndarray, f: np.ndarray | None, k: int, normals: np.ndarray | None,
             key: str) -> SurfaceOperators:
    L, mass = _laplacian(v, f)
    evals, evecs = _eigenpairs(L, mass, k)
    src, dst = _cloud_edges(v) if f is None else _mesh_edges(f, len(v))
    frames = tangent_frames(_normals(v, f, src, dst, normals))
    grad_x, grad_y = _gradient_operators(v, frames, src, dst)
    return frozen_operators(SurfaceOperators(mass, L, evals, evecs, grad_x, grad_y, frames, key))


def lumped_mass(verts: ArrayLike, faces: ArrayLike | None = None) -> np.ndarray:
    """``(N,)`` m^2: the lumped (Voronoi-like) area of each vertex, robust_laplacian's mass.

    The same mass :func:`surface_operators` stores, without the eigenpairs and
    gradients: what area-weighted means need.
    """
    v, f, _ = _check_input(verts, faces, 1, None)
    return _laplacian(v, f)[1]


def surface_operators(
    verts: ArrayLike,
    faces: ArrayLike | None = None,
    k: int = 128,
    cache_dir: str | os.PathLike | None = None,
    *,
    normals: ArrayLike | None = None,
    cache: bool = True,
) -> SurfaceOperators:
    """DiffusionNet's operators of a triangle mesh, or of a point cloud when ``faces`` is None.

    Args:
        verts: ``(N, 3)`` positions in meters, used as given (no centring or scaling).
        faces: ``(F, 3)`` vertex indices, or None for a point cloud (its Laplacian
            is robust_laplacian's tufted cover of :data:`CLOUD_NEIGHBORS`
            neighbours, its normals PCA normals oriented away from the centroid).
        k: number of eigenpairs, ``1 <= k <= N - 1``.
        cache_dir: folder of the disk cache; None: :func:`default_cache_dir`.
        normals: optional ``(N, 3)`` normals to build the frames from instead
            (a sampled cloud's face normals, say); they only change the frames
            and gradients, and are part of the cache key.
        cache: False computes afresh and stores nothing.

    Returns:
        The operators (see :class:`SurfaceOperators`), served from the in-memory
        LRU or the ``<key>.npz`` file under ``cache_dir`` when either has them.
        A cache file that cannot be read is ignored and rewritten.

    Raises:
        ValueError: ``k < 1``; empty, wrongly shaped or non-finite vertices;
            face indices out of range; a degenerate surface; vertices used by no
            face; fewer than ``k + 1`` vertices.
    """
    v, f, nrm = _check_input(verts, faces, k, normals)
    key = operator_key(v, f, int(k), nrm)
    if not cache:
        return _compute(v, f, int(k), nrm, key)
    ops = memory_get(key)
    if ops is not None:
        return ops
    path = Path(cache_dir if cache_dir is not None else default_cache_dir()) / f"{key}.npz"
    ops = disk_load(path, key, len(v), int(k))
    if ops is None:
        ops = _compute(v, f, int(k), nrm, key)
        disk_save(path, ops)
    memory_put(ops)
    return ops
