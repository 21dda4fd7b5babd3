"""Interpolation (differentiable): per-face affine tables evaluated at the covered pixels.

For each face that won a pixel, the screen-space barycentrics, the
perspective-correct ``u_k = lambda_k / depth_k`` and any per-vertex attribute's
numerator ``sum_k u_k a_k`` are all affine functions of the pixel position;
their coefficients are computed once per face from the differentiable projected
vertices (:attr:`Fragments.screen`), and each covered pixel evaluates them at
its sample. An attribute is then ``sum_k u_k a_k / sum_k u_k`` and the depth
``1 / sum_k u_k``.

The per-pixel steps are autograd functions with hand-written backward passes
that scatter straight into the per-face tables, so the backward costs about
what the forward does. This module owns those tables (:func:`_face_tables`),
the autograd functions :class:`_AffineEval` and :class:`_Interp`, and the public
:func:`interpolate`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .raster import Fragments, _pixel_coords

__all__ = ["interpolate"]


class _AffineEval(torch.autograd.Function):
    """Per-pixel affine rows from a per-face table.

    ``out[r, p] = T[3r, i_p] * dx_p + T[3r + 1, i_p] * dy_p + T[3r + 2, i_p]``
    for a table ``T (3R, U)``, face rows ``i (P,)`` and pixel offsets ``dx, dy (P,)``.
    The hand-written backward sums the per-pixel gradients straight into the
    table with 1-D scatters and saves nothing but the indices and offsets.
    """

    @staticmethod
    def forward(ctx: Any, tab: Tensor, index: Tensor, dx: Tensor, dy: Tensor) -> Tensor:
        out = _affine_rows(tab, index, dx, dy)
        ctx.save_for_backward(index, dx, dy)
        ctx.n_faces = tab.shape[1]
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None, None, None]:
        index, dx, dy = ctx.saved_tensors
        n_rows = grad.shape[0]
        gt = torch.zeros(3 * n_rows, ctx.n_faces, dtype=grad.dtype, device=grad.device)
        for r in range(n_rows):
            g = grad[r]
            gt[3 * r].scatter_add_(0, index, g * dx)
            gt[3 * r + 1].scatter_add_(0, index, g * dy)
            gt[3 * r + 2].scatter_add_(0, index, g)
        return gt, None, None, None


def _affine_rows(tab: Tensor, index: Tensor, dx: Tensor, dy: Tensor) -> Tensor:
    """``(R, P)`` rows ``T[3r] dx + T[3r+1] dy + T[3r+2]`` gathered at ``index`` (no autograd)."""
    n_rows = tab.shape[0] // 3
    out = torch.empty(n_rows, index.numel(), dtype=tab.dtype, device=tab.device)
    for r in range(n_rows):
        c0, c1, c2 = (tab[3 * r + k].index_select(0, index) for k in range(3))
        torch.addcmul(c2, c0, dx, out=out[r])
        out[r].addcmul_(c1, dy)
    return out


def _scatter_row(gt: Tensor, r: int, g: Tensor, index: Tensor, dx: Tensor, dy: Tensor) -> None:
    """Accumulate the gradient ``g (P,)`` of affine row ``r`` into its 3 table rows."""
    gt[3 * r].scatter_add_(0, index, g * dx)
    gt[3 * r + 1].scatter_add_(0, index, g * dy)
    gt[3 * r + 2].scatter_add_(0, index, g)



class _Interp(torch.autograd.Function):
    """Perspective-correct barycentrics and depth of the covered pixels.

    Input ``tab (9, U)``: affine rows of ``u_k = lambda_k / depth_k``; outputs
    ``bary (3, P) = u / sum(u)`` and ``depth (P,) = 1 / sum(u)``.
    """

    @staticmethod
    def forward(ctx: Any, tab: Tensor, index: Tensor, dx: Tensor, dy: Tensor):
        ctx.set_materialize_grads(False)
        u = _affine_rows(tab, index, dx, dy)
        inv_s = 1.0 / (u[0] + u[1] + u[2])
        bary = u * inv_s
        ctx.save_for_backward(index, dx, dy, bary, inv_s)
        ctx.n_faces = tab.shape[1]
        return bary, inv_s

    @staticmethod
    def backward(ctx: Any, g_bary: Tensor | None, g_depth: Tensor | None):
        index, dx, dy, bary, inv_s = ctx.saved_tensors
        g_u = 0.0
        if g_bary is not None:
            g_u = (g_bary - (g_bary * bary).sum(0)) * inv_s
        if g_depth is not None:
            g_u = g_u - (g_depth * inv_s * inv_s)
        gt = torch.zeros(9, ctx.n_faces, dtype=bary.dtype, device=bary.device)
        if isinstance(g_u, Tensor):
            g_u = g_u.expand(3, -1)
            for k in range(3):
                _scatter_row(gt, k, g_u[k], index, dx, dy)
        return gt, None, None, None


@dataclass(frozen=True, eq=False)
class _FaceTables:
    """Per-face tables of the ``U`` (view, face) pairs that won a pixel, and the per-pixel offsets.

    Attributes:
        ufaces: ``(U,)`` global face ids ``m * F + f``, ascending.
        urow: ``(M*F,)`` row of each global face in the tables, -1 if it won no pixel.
        inv: ``(P,)`` table row of each covered pixel's face.
        m_u, f_u: ``(U,)`` view ``m`` and local face ``f`` of each row.
        crow: ``(3U,)`` corner-major rows ``m * N + vertex`` into ``(M*N,)`` per-view planes.
        cx, cy, cz: ``(3, U)`` screen corners (pixels) and their depths (metres), differentiable.
        umat: ``(corner k, coefficient j, U)``: ``u_k = lambda_k / depth_k`` as
            ``umat[k, 0] dx + umat[k, 1] dy + umat[k, 2]``.
        dx, dy: ``(P,)`` pixel sample offsets from the image centre, pixels.
    """

    ufaces: Tensor
    urow: Tensor
    inv: Tensor
    m_u: Tensor
    f_u: Tensor
    crow: Tensor
    cx: Tensor
    cy: Tensor
    cz: Tensor
    umat: Tensor
    dx: Tensor
    dy: Tensor

    @property
    def geom(self) -> Tensor:
        """``(9, U)``: the affine rows of ``u_0, u_1, u_2`` (3 coefficients each)."""
        return self.umat.reshape(9, self.umat.shape[-1])


def _face_tables(fr: Fragments) -> _FaceTables:
    """The interpolation tables of ``fr``, built once per grad mode and cached on the fragments."""
    key = ("tables", torch.is_grad_enabled())
    tabs = fr._cache.get(key)
    if tabs is None:
        tabs = fr._cache[key] = _build_face_tables(fr)
    return tabs


def _build_face_tables(fr: Fragments) -> _FaceTables:
    sx, sy, sz = fr.screen
    m_views, n_verts = sx.shape
    n_faces = fr.n_faces
    size = fr.image_size
    ox, oy = fr.sample_offset
    dev, dt = sx.device, sx.dtype
    faces, gf = fr.faces, fr.pixel_faces
    # Only faces that won a pixel get a row.
    with torch.no_grad():
        present = torch.zeros(m_views * n_faces, dtype=torch.bool, device=dev)
        present[gf] = True
        ufaces = present.nonzero().squeeze(1)
        n_u = ufaces.numel()
        # Row of each winning face in the per-face tables (-1 for the others).
        urow = torch.full((m_views * n_faces,), -1, dtype=torch.long, device=dev)
        urow[ufaces] = torch.arange(n_u, device=dev)
        inv = urow.index_select(0, gf)
    m_u = torch.div(ufaces, n_faces, rounding_mode="floor")
    f_u = ufaces - m_u * n_faces
    crow = (faces.index_select(0, f_u) + (m_u * n_verts).unsqueeze(1)).t().reshape(-1)  # corner-major (3U,)
    cx, cy, cz = (t.reshape(-1).index_select(0, crow).reshape(3, n_u) for t in (sx, sy, sz))
    x0, y0 = cx[0], cy[0]
    # Per-pixel offsets are taken from the image centre, a constant: no per-pixel
    # anchor gather, and offsets of at most size/2 keep float32 barycentrics to ~1e-6.
    anchor = 0.5 * size
    ex1, ey1 = cx[1] - x0, cy[1] - y0
    ex2, ey2 = cx[2] - x0, cy[2] - y0
    ia2 = 1.0 / (ex1 * ey2 - ey1 * ex2)
    # Screen barycentrics lambda_k = L_k . (p - anchor, 1).
    l1x, l1y = ey2 * ia2, -ex2 * ia2
    l2x, l2y = -ey1 * ia2, ex1 * ia2
    offx, offy = anchor - x0, anchor - y0
    l1c = l1x * offx + l1y * offy
    l2c = l2x * offx + l2y * offy
    lam = torch.stack([
        torch.stack([-(l1x + l2x), -(l1y + l2y), 1.0 - l1c - l2c]),
        torch.stack([l1x, l1y, l1c]),
        torch.stack([l2x, l2y, l2c]),
    ])  # (corner k, coefficient j, U)
    # Perspective correction: u_k = lambda_k / depth_k is affine too, sum_k u_k = 1/depth.
    umat = lam / cz.unsqueeze(1)
    pi, pj = _pixel_coords(fr.pixels, size)
    dx = pi.to(dt) + (ox - anchor)
    dy = pj.to(dt) + (oy - anchor)
    return _FaceTables(ufaces, urow, inv, m_u, f_u, crow, cx, cy, cz, umat, dx, dy)


def _corner_rows(fr: Fragments, tabs: _FaceTables, owner: Tensor, n_verts: int) -> Tensor:
    """``(3U,)`` corner-major rows ``owner * N + vertex`` of the table rows' corners.

    ``owner (U,)`` is the row's mesh ``b`` for per-mesh attributes, its view
    ``m`` for per-view ones.
    """
    return (fr.faces.index_select(0, tabs.f_u) + (owner * n_verts).unsqueeze(1)).t().reshape(-1)


def _attribute_table(values: Tensor, rows: Tensor, umat: Tensor) -> Tensor:
    """``(C, 3, U)``: affine rows of ``sum_k u_k a_k`` for per-vertex values ``(C, K)`` at corner ``rows (3U,)``."""
    n_u = umat.shape[-1]
    ak = values.index_select(1, rows).reshape(values.shape[0], 3, n_u)  # (channel c, corner k, U)
    return (ak.unsqueeze(2) * umat.unsqueeze(0)).sum(1)


def _attribute_rows(values: Tensor, rows: Tensor, tabs: _FaceTables) -> tuple[Tensor, Tensor]:
    """``(C, P)`` numerators ``sum_k u_k a_k`` and ``(P,)`` denominators ``sum_k u_k = 1 / depth``."""
    atab = _attribute_table(values, rows, tabs.umat).reshape(3 * values.shape[0], tabs.umat.shape[-1])
    u = _AffineEval.apply(tabs.geom, tabs.inv, tabs.dx, tabs.dy)
    return _AffineEval.apply(atab, tabs.inv, tabs.dx, tabs.dy), u[0] + u[1] + u[2]


def interpolate(attr: Tensor, fragments: Fragments) -> Tensor:
    """Perspective-correct interpolation of a per-vertex attribute at the rasterized pixels.

    Like nvdiffrast's ``interpolate``: each covered pixel gets
    ``sum_k lambda_k a_k / depth_k / sum_k lambda_k / depth_k`` over the corners
    ``k`` of its visible face (``lambda`` the screen barycentrics), i.e. the
    attribute varies linearly over the 3-D triangle.

    Args:
        attr: per-vertex values, float: ``(B, N, C)`` per mesh, ``(N, C)`` shared
            by the batch, or ``(B, V, N, C)`` per view (e.g. camera-space
            quantities). Cast to the fragments' dtype and device.
        fragments: from :func:`lego.render.rasterize` or ``RenderOutput.fragments``.

    Returns:
        ``(B, V, H, W, C)``, 0 where empty. Differentiable with respect to
        ``attr`` and (through ``fragments.screen``) the vertices and cameras the
        fragments were rasterized from; call it before ``backward`` on anything
        that shares that graph (as for ``RenderOutput.depth``).

    Raises:
        ValueError: ``attr`` is not a float tensor of one of those shapes.
    """
    bsz, n_views = fragments.batch_shape
    sx = fragments.screen[0]
    n_verts = sx.shape[1]
    if not isinstance(attr, Tensor) or not attr.is_floating_point():
        raise ValueError(f"attr must be a floating-point tensor, got {type(attr).__name__}"
                         + (f" of dtype {attr.dtype}" if isinstance(attr, Tensor) else ""))
    shapes = {2: (n_verts,), 3: (bsz, n_verts), 4: (bsz, n_views, n_verts)}
    if attr.ndim not in shapes or tuple(attr.shape[:-1]) != shapes[attr.ndim] or attr.shape[-1] < 1:
        raise ValueError(
            f"attr must have shape ({n_verts}, C), ({bsz}, {n_verts}, C) or ({bsz}, {n_views}, {n_verts}, C), "
            f"got {tuple(attr.shape)}"
        )
    attr = attr.to(device=sx.device, dtype=sx.dtype)
    if attr.ndim == 2:
        attr = attr.unsqueeze(0).expand(bsz, n_verts, attr.shape[-1])
    n_ch = attr.shape[-1]
    tabs = _face_tables(fragments)
    # Per-mesh values are shared by the mesh's V views: index them by mesh, per-view ones by view.
    owner = tabs.m_u if attr.ndim == 4 else torch.div(tabs.m_u, n_views, rounding_mode="floor")
    rows = _corner_rows(fragments, tabs, owner, n_verts)
    num, inv_depth = _attribute_rows(attr.reshape(-1, n_ch).t(), rows, tabs)
    size = fragments.image_size
    flat = torch.zeros(n_ch, bsz * n_views * size * size, dtype=sx.dtype, device=sx.device)
    flat = flat.index_copy(1, fragments.pixels, num / inv_depth)
    return flat.reshape(n_ch, bsz, n_views, size, size).permute(1, 2, 3, 4, 0).contiguous()
