"""Soft silhouettes (differentiable), and the mesh topology they need.

Pixels within ``soft_edges`` pixels of the object/background boundary get a
fractional coverage ``clamp(0.5 + d / (2 w), 0, 1)`` of their signed screen
distance ``d`` to the nearest silhouette edge (a mesh boundary edge, or an edge
between a front- and a back-facing face in that view), and blend the shaded
colour with the background. This is what gives silhouettes a gradient with
respect to the vertices; with ``soft_edges=0`` the coverage is the hard 0/1
mask, whose gradient is zero. The ramp is symmetric about the edge, so the soft
mask has the same area as the hard one on average (no dilation bias).
Occlusion boundaries inside the object (an ear over the cheek) stay hard.

Finding silhouette edges needs each face's neighbours across its edges. That
depends on the faces only, so it lives in a :class:`MeshTopology` that the
caller builds once and keeps (``HierarchicalRig`` keeps one per face list);
there is no module-level cache.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from .interpolate import _FaceTables
from .raster import Fragments, _face_tensor, _pixel_coords

__all__ = ["MeshTopology"]


class MeshTopology:
    """The connectivity of one triangle list, computed once (lazily) and reused.

    A training loop renders the same faces thousands of times; build one
    ``MeshTopology(faces)`` and pass it to every :func:`lego.render.render`
    (``topology=``). ``HierarchicalRig`` keeps its own. The topology holds a
    private copy of the faces, so later in-place edits of the caller's tensor
    are detected (:meth:`matches`) rather than silently used.

    Args:
        faces: ``(F, 3)`` non-negative integer vertex indices (tensor or array).
    """

    def __init__(self, faces: Tensor | Any) -> None:
        source = faces
        faces = _face_tensor(faces)
        if int(faces.min()) < 0:
            raise ValueError("faces must be non-negative vertex indices")
        self._faces = faces.detach().to(torch.long, copy=True)
        # The caller's tensor and its version counter: an unmodified tensor is
        # recognised by identity, without comparing F x 3 indices on every render.
        self._source = source if isinstance(source, Tensor) else None
        self._source_version = source._version if isinstance(source, Tensor) else -1
        self._adjacency: Tensor | None = None
        self._on_device: dict[torch.device, Tensor] = {}

    @property
    def faces(self) -> Tensor:
        """``(F, 3)`` long: the topology's own copy of the faces."""
        return self._faces

    @property
    def n_faces(self) -> int:
        """``F``."""
        return int(self._faces.shape[0])

    @property
    def adjacency(self) -> Tensor:
        """``(F, 3)`` long: the face across the edge opposite corner ``k``, -1 on a boundary.

        Computed on first access (on the faces' device) and kept. Non-manifold
        edges (more than two faces) count as boundary, so they always act as
        silhouettes.
        """
        if self._adjacency is None:
            self._adjacency = _face_adjacency(self._faces)
        return self._adjacency

    def _adjacency_on(self, device: torch.device) -> Tensor:
        """:attr:`adjacency` on ``device``, copied there once."""
        adj = self.adjacency
        if adj.device == device:
            return adj
        if device not in self._on_device:
            self._on_device[device] = adj.to(device)
        return self._on_device[device]

    def matches(self, faces: Tensor | Any) -> bool:
        """Whether ``faces`` are the faces this topology was built from (same indices, any device/dtype)."""
        if faces is self._source and faces._version == self._source_version:
            return True
        f = faces if isinstance(faces, Tensor) else torch.as_tensor(faces)
        return tuple(f.shape) == tuple(self._faces.shape) and bool(
            torch.equal(f.to(device=self._faces.device, dtype=torch.long), self._faces)
        )

    def __repr__(self) -> str:
        state = "computed" if self._adjacency is not None else "not computed yet"
        return f"MeshTopology({self.n_faces} faces, adjacency {state})"


def _face_adjacency(faces: Tensor) -> Tensor:
    """``(F, 3)`` long: the face across the edge opposite corner k, -1 on a boundary.

    No caching here: :class:`MeshTopology` calls this once and keeps the result.
    """
    n_faces = faces.shape[0]
    e = faces[:, [1, 2, 0, 2, 0, 1]].reshape(n_faces, 3, 2)  # edge k joins the two corners other than k
    lo, hi = e.min(-1).values, e.max(-1).values
    k = (lo * (int(faces.max()) + 1) + hi).reshape(-1)
    ks, order = torch.sort(k, stable=True)
    m = ks.numel()
    same_next = torch.zeros(m, dtype=torch.bool, device=faces.device)
    same_next[:-1] = ks[1:] == ks[:-1]
    same_prev = torch.zeros_like(same_next)
    same_prev[1:] = same_next[:-1]
    same_next2 = torch.zeros_like(same_next)
    same_next2[:-2] = ks[2:] == ks[:-2]
    pair = same_next & ~same_prev & ~same_next2  # exactly two faces share this edge
    i = pair.nonzero().squeeze(1)
    a, b = order[i], order[i + 1]
    adj = torch.full((3 * n_faces,), -1, dtype=torch.long, device=faces.device)
    adj[a] = b // 3
    adj[b] = a // 3
    return adj.reshape(n_faces, 3)


def _seg_dist(px: Tensor, py: Tensor, ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    """Distance from points ``p`` to segments ``a b`` (all coordinates broadcast), differentiable."""
    abx, aby = bx - ax, by - ay
    apx, apy = px - ax, py - ay
    t = ((apx * abx + apy * aby) / (abx * abx + aby * aby).clamp_min(1e-20)).clamp(0.0, 1.0)
    dx, dy = apx - t * abx, apy - t * aby
    # eps under the root: the gradient of |d| at d = 0 would be NaN.
    return torch.sqrt(dx * dx + dy * dy + 1e-12)


def _dilate(img: Tensor, r: int) -> Tensor:
    """Binary dilation of ``(M, H, W)`` bool images by a (2r+1)^2 square (outside counts as False)."""
    out = img.clone()
    for s in range(1, r + 1):
        out[:, :, s:] |= img[:, :, :-s]
        out[:, :, :-s] |= img[:, :, s:]
    rows = out.clone()
    for s in range(1, r + 1):
        out[:, s:] |= rows[:, :-s]
        out[:, :-s] |= rows[:, s:]
    return out


def _silhouette_edges(g: Tensor, fr: Fragments, adj: Tensor, n_faces: int) -> Tensor:
    """``(3, C)`` bool: is edge k (opposite corner k) of global face ``g`` a silhouette edge?

    Silhouette edges bound the union of the projected triangles: mesh boundary
    edges, and edges whose neighbour faces the other way (or was dropped).
    """
    m = torch.div(g, n_faces, rounding_mode="floor")
    a = adj.index_select(0, g - m * n_faces).t()  # (3, C) local neighbour ids
    ag = (a.clamp_min(0) + m * n_faces).reshape(-1)
    same = fr.front_facing.index_select(0, ag).reshape(3, -1) == fr.front_facing.index_select(0, g)
    return (a < 0) | ~same | ~fr.rasterizable.index_select(0, ag).reshape(3, -1)


def _edge_dist(px: Tensor, py: Tensor, cx: Tensor, cy: Tensor, rows: Tensor, sil: Tensor) -> Tensor:
    """Distance from ``p (S,)`` to the nearest silhouette edge of face rows ``rows (S,)`` (inf if none)."""
    x = cx.index_select(1, rows)  # (3, S) corners
    y = cy.index_select(1, rows)
    d = torch.stack([
        _seg_dist(px, py, x[(k + 1) % 3], y[(k + 1) % 3], x[(k + 2) % 3], y[(k + 2) % 3]) for k in range(3)
    ])  # edge k joins the two corners other than k
    return torch.where(sil, d, math.inf).amin(0)


def _soft_band(
    fr: Fragments, tabs: _FaceTables, color: Tensor, adj: Tensor, width: float
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Fractional coverage in a band of ``width`` pixels around the object/background boundary.

    Args:
        fr: the visibility result.
        tabs: its interpolation tables: ``cx, cy (3, U)`` screen corners of the
            faces that won a pixel (differentiable) and ``urow (M*F,)``, each
            global face's column in them (-1 if it won no pixel).
        color: ``(3, P)`` shaded colours of the covered pixels ``fr.pixels``.
        adj: ``(F, 3)`` face adjacency (:attr:`MeshTopology.adjacency`) on the fragments' device.
        width: ramp half-width ``w``, pixels (> 0).

    Returns:
        ``(p_band (S,), cov (S,))``: indices into ``fr.pixels`` of covered pixels
        in the band and their coverage in [0.5, 1]; ``(q_band (Q,), q_cov (Q,),
        q_col (3, Q))``: background pixels in the band, their coverage in
        (0, 0.5) and the colour they blend toward.
    """
    cx, cy, urow = tabs.cx, tabs.cy, tabs.urow
    dev, dt = cx.device, cx.dtype
    n_faces = fr.n_faces
    size = fr.image_size
    m_views = fr.batch_shape[0] * fr.batch_shape[1]
    ox, oy = fr.sample_offset
    r = max(1, math.ceil(width))
    with torch.no_grad():
        hard = fr.covered.reshape(m_views, size, size)
        near_cov = _dilate(hard, r).reshape(-1)
        near_bg = _dilate(~hard, r).reshape(-1)
        hard = hard.reshape(-1)

        # Covered pixels next to the background: their own face's silhouette edges.
        ps = (hard & near_bg).nonzero().squeeze(1)
        p_band = torch.searchsorted(fr.pixels, ps)  # fr.pixels is sorted: a pixel's column in color
        gs = fr.pixel_faces.index_select(0, p_band)
        sil_s = _silhouette_edges(gs, fr, adj, n_faces)
        si, sj = _pixel_coords(ps, size)

        # Background pixels near the object: silhouette edges of the faces seen
        # at neighbouring pixels.
        q = (near_cov & ~hard).nonzero().squeeze(1)
        qi, qj = _pixel_coords(q, size)
        offs = torch.arange(-r, r + 1, device=dev)
        oj, oi = torch.meshgrid(offs, offs, indexing="ij")
        ring = (oj != 0) | (oi != 0)
        oj, oi = oj[ring], oi[ring]
        nj = qj.unsqueeze(1) + oj
        ni = qi.unsqueeze(1) + oi
        inb = (nj >= 0) & (nj < size) & (ni >= 0) & (ni < size)
        npix = (q - qj * size - qi).unsqueeze(1) + nj.clamp(0, size - 1) * size + ni.clamp(0, size - 1)
        ncov = inb & hard[npix]  # (Q, K) covered neighbours
        cq, ck = ncov.nonzero().unbind(1)
        cp = torch.searchsorted(fr.pixels, npix[cq, ck])  # the neighbour's column in fr.pixels / color
        cf = fr.pixel_faces.index_select(0, cp)
        sil_c = _silhouette_edges(cf, fr, adj, n_faces)

    d_s = _edge_dist(si.to(dt) + ox, sj.to(dt) + oy, cx, cy, urow.index_select(0, gs), sil_s)
    has = torch.isfinite(d_s)
    cov_s = torch.where(has, (0.5 + torch.where(has, d_s, 0.0) / (2 * width)).clamp(max=1.0), 1.0)
    if cq.numel() == 0:
        return p_band, cov_s, q[:0], cov_s[:0], color[:, :0]
    qx = qi.index_select(0, cq).to(dt) + ox
    qy = qj.index_select(0, cq).to(dt) + oy
    d_c = _edge_dist(qx, qy, cx, cy, urow.index_select(0, cf), sil_c)  # (C,)
    dmin = torch.full((q.numel(),), math.inf, dtype=dt, device=dev).scatter_reduce(
        0, cq, d_c, reduce="amin", include_self=True
    )
    with torch.no_grad():
        # The nearest candidate's neighbour pixel lends its colour.
        cand = torch.arange(cq.numel(), device=dev)
        best = torch.full((q.numel(),), -1, dtype=torch.long, device=dev)
        best.scatter_reduce_(0, cq, torch.where(d_c == dmin.index_select(0, cq), cand, -1), reduce="amax")
        kq = ((best >= 0) & (dmin < width)).nonzero().squeeze(1)
        src = cp.index_select(0, best.index_select(0, kq))
    cov_q = (0.5 - dmin.index_select(0, kq) / (2 * width)).clamp(0.0, 0.5)
    return p_band, cov_s, q.index_select(0, kq), cov_q, color.index_select(1, src)
