"""Deformation Transfer (Sumner & Popovic 2004, "Deformation Transfer for Triangle Meshes").

The per-triangle deformation gradients ``T_f`` of M_S -> M_T are applied to the new
face's own triangles, and the vertices that best realise them are found by a sparse
least-squares (Poisson) solve, factorized once per face.

Formulation (why N unknowns and not the paper's N + F): the paper solves for
the vertices and one free "fourth vertex" per triangle, minimising
``sum_f |T_f - [x2-x1, x3-x1, x4-x1] V_f^-1|_F^2`` with ``V_f`` the new face's
frame. Eliminating each free x4 in closed form leaves
``sum_f |[x2-x1, x3-x1] E_f^+ - T_f P_f|_F^2`` (``E_f^+`` the pseudo-inverse
of the new face's 3x2 edge matrix, ``P_f`` the projector onto its plane): the
same minimiser over the vertices, with a cotangent-Laplacian-like N x N
normal matrix instead of an (N+F) one. The fourth-vertex construction
``v4 = v1 + n / sqrt(|n|)`` (n the unnormalised normal) is kept where it
matters, in ``T_f``: it makes a rotation + uniform scale of the pair give
exactly ``T_f = s R``, so such a style transfers exactly (a unit normal would
scale the normal direction by 1, not s).

Translation is not determined by gradients. Convention: in every connected
component, the output's vertex centroid is the input's moved by the
exemplar's own mean displacement there, ``mean(M_T - M_S)``. So transferring
onto M_S gives M_T exactly, and the centroid moves as the copy's does.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from lego.transfers.base import ArrayT, Transfer, as_f64

__all__ = ["DEGENERATE_REL", "DeformationTransfer", "frames"]


#: A triangle whose doubled area is below this fraction of the mesh's squared bounding-box
#: diagonal counts as degenerate: its frame has no inverse in float64.
DEGENERATE_REL = 1e-14


def _edges(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge vectors ``v2 - v1``, ``v3 - v1`` and the unnormalised normal, each ``(F, 3)``."""
    v1 = verts[faces[:, 0]]
    e1, e2 = verts[faces[:, 1]] - v1, verts[faces[:, 2]] - v1
    return e1, e2, np.cross(e1, e2)


def _check_nondegenerate(verts: np.ndarray, normal: np.ndarray, name: str) -> None:
    diag2 = float(np.square(verts.max(0) - verts.min(0)).sum())
    bad = np.flatnonzero(np.linalg.norm(normal, axis=1) <= DEGENERATE_REL * max(diag2, np.finfo(float).tiny))
    if bad.size:
        raise ValueError(f"{name} has {bad.size} degenerate (zero-area) triangles, the first is face {bad[0]}: "
                         "their deformation gradient is undefined")


def frames(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Sumner & Popovic's triangle frames ``V_f = [v2-v1, v3-v1, v4-v1]`` (columns), ``(F, 3, 3)`` meters.

    ``v4 = v1 + n / sqrt(|n|)``: the third column has the length of an edge, so it scales
    like one. A zero-area triangle gets a zero third column (its frame is singular).
    """
    e1, e2, n = _edges(verts, faces)
    root = np.sqrt(np.linalg.norm(n, axis=1, keepdims=True))
    e3 = np.divide(n, root, out=np.zeros_like(n), where=root > 0)
    return np.stack([e1, e2, e3], axis=-1)


class DeformationTransfer(Transfer):
    """Transfer the deformation M_S -> M_T onto other faces of the same topology.

    Args:
        source: ``(N, 3)`` M_S, meters (numpy or torch).
        target: ``(N, 3)`` M_T, the stylized M_S.
        faces: ``(F, 3)`` integer triangles shared by the pair and every face transferred onto.
        weighting: ``"uniform"`` (the paper: every triangle's gradient counts the same)
            or ``"area"`` (each weighted by the new face's triangle area, a
            resolution-independent objective). Both reproduce the exactness cases.
        cache_size: factorizations kept (least recently used dropped), keyed by the new
            face's exact coordinates: transferring onto the same face again only back-solves.

    Attributes:
        gradients: ``(F, 3, 3)`` the deformation gradients ``T_f = V_T V_S^-1`` (unitless).

    Raises:
        ValueError: shapes, vertex counts, face indices, NaN/inf, or zero-area source triangles.
    """

    def __init__(self, source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                 faces: np.ndarray | torch.Tensor, *, weighting: Literal["uniform", "area"] = "uniform",
                 cache_size: int = 8) -> None:
        src, tgt = as_f64(source, "source"), as_f64(target, "target")
        for name, v in (("source", src), ("target", tgt)):
            if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
                raise ValueError(f"{name} must be (N, 3) vertices, got shape {v.shape}")
        if src.shape != tgt.shape:
            raise ValueError(f"source and target must share one topology: {len(src)} vs {len(tgt)} vertices")
        f = faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces must be a non-empty (F, 3) integer array, got shape {f.shape} dtype {f.dtype}")
        n = len(src)
        if f.min() < 0 or f.max() >= n:
            raise ValueError(f"faces index vertices outside [0, {n}): range [{int(f.min())}, {int(f.max())}]")
        if weighting not in ("uniform", "area"):
            raise ValueError(f"weighting must be 'uniform' or 'area', got {weighting!r}")
        self.faces = f.astype(np.int64)
        self.n_verts, self.weighting, self.cache_size = n, weighting, int(cache_size)
        _check_nondegenerate(src, _edges(src, self.faces)[2], "source")
        self.gradients = frames(tgt, self.faces) @ np.linalg.inv(frames(src, self.faces))

        # Gradients fix each connected component up to a translation: pin one vertex per
        # component (a vertex in no triangle is its own component, so it is pinned too).
        adjacency = sp.coo_matrix((np.ones(self.faces.size), (self.faces.ravel(), np.roll(self.faces, 1, 1).ravel())),
                                  shape=(n, n))
        self.n_components, self.component = connected_components(adjacency, directed=False)
        pinned = np.zeros(n, bool)
        pinned[np.unique(self.component, return_index=True)[1]] = True
        self._free = np.flatnonzero(~pinned)
        counts = np.bincount(self.component, minlength=self.n_components)[:, None]
        shift = np.stack([np.bincount(self.component, tgt[:, c] - src[:, c], self.n_components) for c in range(3)], 1)
        self._shift = shift / counts  # (C, 3) the exemplar's mean displacement per component
        self._counts = counts

        # The normal matrix's sparsity depends on the topology only: index its entries once,
        # so a new face's matrix is one bincount of its per-triangle 3x3 blocks.
        index = np.full(n, -1)
        index[self._free] = np.arange(len(self._free))
        rows = np.broadcast_to(index[self.faces][:, :, None], (len(f), 3, 3)).ravel()
        cols = np.broadcast_to(index[self.faces][:, None, :], (len(f), 3, 3)).ravel()
        self._keep = np.flatnonzero((rows >= 0) & (cols >= 0))  # pinned unknowns are 0: drop their entries
        m = len(self._free)
        keys, self._slot = np.unique(rows[self._keep] * m + cols[self._keep], return_inverse=True)
        self._indices = keys % m
        self._indptr = np.searchsorted(keys // m, np.arange(m + 1))
        self._local_index = index[self.faces].ravel()  # (3F,) reduced index of each corner, -1 if pinned
        self._cache: OrderedDict[bytes, tuple[object, np.ndarray]] = OrderedDict()

    def _operator(self, verts: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``M_f`` ``(F, 3, 3)`` with ``grad_f(X) = X_f^T M_f`` (rows: the triangle's corners), 1/m,
        and each triangle's weight in the objective ``(F,)``."""
        e1, e2, n = _edges(verts, self.faces)
        _check_nondegenerate(verts, n, name)
        a, b, c = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
        det = (a * c - b * b)[:, None]  # |n|^2
        w1, w2 = (c[:, None] * e1 - b[:, None] * e2) / det, (a[:, None] * e2 - b[:, None] * e1) / det  # rows of E^+
        weight = 0.5 * np.linalg.norm(n, axis=1) if self.weighting == "area" else np.ones(len(n))
        return np.stack([-(w1 + w2), w1, w2], axis=1), weight

    def _factor(self, verts: np.ndarray, name: str) -> tuple[object, np.ndarray]:
        key = hashlib.blake2b(verts.tobytes(), digest_size=16).digest()
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        op, weight = self._operator(verts, name)
        op_w = weight[:, None, None] * op  # normal equations: sum_f w_f M_f M_f^T X = sum_f w_f M_f T_f^T
        blocks = np.einsum("fak,fbk->fab", op_w, op).ravel()[self._keep]
        data = np.bincount(self._slot, blocks, minlength=len(self._indices))
        m = len(self._free)
        # Assembled row by row (CSR); the matrix is symmetric, so the same arrays are its CSC.
        lu = splu(sp.csc_matrix((data, self._indices, self._indptr), shape=(m, m)), permc_spec="MMD_AT_PLUS_A")
        if self.cache_size > 0:
            self._cache[key] = (lu, op_w)
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return lu, op_w

    def _transfer_one(self, verts: np.ndarray, name: str) -> np.ndarray:
        lu, op_w = self._factor(verts, name)
        rhs_blocks = np.einsum("fak,fjk->faj", op_w, self.gradients).reshape(-1, 3)  # w_f M_f T_f^T per corner
        keep = self._local_index >= 0
        m = len(self._free)
        rhs = np.stack([np.bincount(self._local_index[keep], rhs_blocks[keep, c], m) for c in range(3)], 1)
        out = np.zeros_like(verts)
        if m:
            out[self._free] = lu.solve(rhs)
        # Translate each component so its centroid moves by the exemplar's mean displacement.
        k = self.n_components
        delta = np.stack([np.bincount(self.component, verts[:, c] - out[:, c], k) for c in range(3)], 1)
        return out + (delta / self._counts + self._shift)[self.component]

    def transfer(self, face_verts: ArrayT) -> ArrayT:
        """The new face(s) deformed as M_S -> M_T deforms.

        Args:
            face_verts: ``(N, 3)`` or ``(B, N, 3)`` meters in the pair's topology, numpy or torch.
        Returns:
            the same type, shape, dtype (float64 for integer numpy input) and device, meters.
        Raises:
            ValueError: wrong shape, NaN/inf, or zero-area triangles in a face.
        """
        x = as_f64(face_verts, "face_verts")
        if x.ndim not in (2, 3) or x.shape[-2:] != (self.n_verts, 3):
            raise ValueError(f"face_verts must be ({self.n_verts}, 3) or (B, {self.n_verts}, 3) in the pair's "
                             f"topology, got shape {x.shape}")
        batch = x.reshape(-1, self.n_verts, 3)
        names = ["face_verts"] if x.ndim == 2 else [f"face_verts[{i}]" for i in range(len(batch))]
        out = np.stack([self._transfer_one(v, k) for v, k in zip(batch, names)]).reshape(x.shape)
        if isinstance(face_verts, torch.Tensor):
            dtype = face_verts.dtype if face_verts.is_floating_point() else torch.get_default_dtype()
            return torch.as_tensor(out, dtype=dtype, device=face_verts.device)
        in_dtype = np.asarray(face_verts).dtype
        dtype = in_dtype if np.issubdtype(in_dtype, np.floating) else np.float64
        return out.astype(dtype, copy=False)

    __call__ = transfer

    @classmethod
    def of(cls, pair: Any, faces: np.ndarray | torch.Tensor, **kwargs: Any) -> DeformationTransfer:
        """From an exemplar (anything with ``source`` and ``target``) and the shared triangles."""
        return cls(pair.source, pair.target, faces, **kwargs)

    def displacement(self, verts: ArrayT) -> ArrayT:
        """``transfer(verts) - verts``, meters, same type."""
        return self.transfer(verts) - verts
