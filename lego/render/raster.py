"""Visibility: which face is nearest at each pixel sample, for every (mesh, view) pair at once.

Not differentiable (what is seen changes in steps). All ``M = B x V`` views
are flattened into one rasterization. Each face is cut into per-row spans (the
x-interval where the row's sample line crosses the triangle), so only pixel
centres that the triangle really covers are enumerated, fully vectorized (no
loop over faces, pixels or views). A z-buffer keeps the nearest fragment per
pixel with one ``scatter_reduce(reduce="amax")`` over an int64 key that packs
the fragment's ``1/depth`` (its float32 bits, which order like the floats for
positive values) above the face id, so the winning face comes out of the same
reduction. Front faces go first; back faces then go through a conservative
hierarchical-z test against that buffer (tiles and thresholds in
:class:`RasterSettings`) and only those that may be visible (through the neck
opening, say) are rasterized, which halves the work on a head without changing
the result.

Conventions (besides those of :mod:`lego.render.cameras`):

* Faces are rasterized from both sides (no culling: the tiny head is open at the
  neck). A face is front-facing when its corners appear counter-clockwise on
  screen with y up (OpenGL's rule).
* Faces with a corner at or behind the camera plane are dropped (no geometric
  clipping); fragments nearer than ``near`` or farther than ``far`` are discarded
  per pixel, as OpenGL does.

The result is a :class:`Fragments`: the z-buffer's winners plus the (still
differentiable) projected vertices, which is all that
:func:`lego.render.interpolate` needs.

Layout note: per-pixel and per-fragment data are kept as separate 1-D planes
("structure of arrays"): torch's CPU kernels are several times slower on
(n, 3)-shaped tensors, whose innermost dimension is too short to vectorize.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .cameras import _MIN_DEPTH, Cameras, _cams_for, _check_verts, _project

__all__ = ["Fragments", "RasterSettings", "rasterize", "visibility"]

# Screen-space doubled areas below this (pixels^2) are treated as degenerate.
_MIN_AREA = 1e-12


@dataclass(frozen=True)
class RasterSettings:
    """How the rasterizer skips hidden back faces; never changes what is drawn.

    Attributes:
        hiz_tiles: hierarchical-z tile sizes in pixels, strictly increasing
            powers of two. A back face whose screen box fits in 2 x 2 tiles of
            some level, all nearer than the face's nearest point, is skipped.
            Levels that do not divide the image size (or are not smaller than
            it) end the list. ``()`` turns the test off: every back face is
            rasterized (the reference the culling must agree with).
        hiz_min_back: below this many back faces in the whole batch, one pass
            over all faces is cheaper than two passes plus the test.
    """

    hiz_tiles: tuple[int, ...] = (8, 32)
    hiz_min_back: int = 10_000

    def __post_init__(self) -> None:
        tiles = tuple(self.hiz_tiles)
        for t in tiles:
            if isinstance(t, bool) or not isinstance(t, int) or t < 1 or t & (t - 1):
                raise ValueError(f"RasterSettings.hiz_tiles must be powers of two (pixels), got {tiles}")
        if any(b <= a for a, b in zip(tiles, tiles[1:])):
            raise ValueError(f"RasterSettings.hiz_tiles must be strictly increasing, got {tiles}")
        m = self.hiz_min_back
        if isinstance(m, bool) or not isinstance(m, int) or m < 0:
            raise ValueError(f"RasterSettings.hiz_min_back must be an int >= 0, got {m!r}")
        object.__setattr__(self, "hiz_tiles", tiles)


@dataclass(frozen=True, eq=False)
class Fragments:
    """What :func:`rasterize` found: the nearest face per pixel, ``M = B x V`` views of ``H x W``.

    The visibility fields are flat and carry no gradient; ``screen`` keeps the
    projected vertices in the autograd graph, so :func:`lego.render.interpolate`
    can evaluate attributes differentiably at the fragments.

    Attributes:
        face_index: ``(M*H*W,)`` long local face id (row of ``faces``) of the
            nearest face at each pixel, -1 where empty. Flat pixel id is
            ``m * H * W + j * W + i`` for view ``m = b * V + v``, row ``j``, column ``i``.
        covered: ``(M*H*W,)`` bool, the pixel's sample is covered by some face.
        pixels: ``(P,)`` long flat ids of the covered pixels, ascending.
        pixel_faces: ``(P,)`` long their global face ids ``m * F + f``.
        front_facing: ``(M*F,)`` bool, face ``f`` is front-facing in view ``m``
            (counter-clockwise on screen with y up).
        rasterizable: ``(M*F,)`` bool, face could be rasterized in that view (every
            corner in front of the camera, non-degenerate on screen).
        screen: ``(x, y, depth)``, each ``(M, N)``: the vertices' screen position
            in pixels and optical-axis depth in metres (differentiable).
        faces: ``(F, 3)`` long vertex indices (already checked).
        batch_shape: ``(B, V)``.
        image_size: ``H = W`` in pixels.
        sample_offset: where inside a pixel the sample sits, pixels from its top-left corner.
    """

    face_index: Tensor
    covered: Tensor
    pixels: Tensor
    pixel_faces: Tensor
    front_facing: Tensor
    rasterizable: Tensor
    screen: tuple[Tensor, Tensor, Tensor]
    faces: Tensor
    batch_shape: tuple[int, int]
    image_size: int
    sample_offset: tuple[float, float] = (0.5, 0.5)
    # Per-face interpolation tables, built once by lego.render.interpolate and
    # shared by shading and every later interpolate() call on these fragments.
    _cache: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def face_id(self) -> Tensor:
        """``(B, V, H, W)`` long index into ``faces`` of the visible face, -1 where empty."""
        return self.face_index.reshape(*self.batch_shape, self.image_size, self.image_size)

    @property
    def hard_mask(self) -> Tensor:
        """``(B, V, H, W)`` bool, pixel sample covered."""
        return self.covered.reshape(*self.batch_shape, self.image_size, self.image_size)

    @property
    def n_faces(self) -> int:
        """``F``."""
        return int(self.faces.shape[0])

    def __repr__(self) -> str:
        b, v = self.batch_shape
        return (f"Fragments({b} meshes x {v} views of {self.image_size}x{self.image_size}, "
                f"{self.pixels.numel()} covered pixels, {self.n_faces} faces)")


def _face_tensor(faces: Any) -> Tensor:
    """``faces`` as an ``(F, 3)`` integer tensor with ``F >= 1``, or ``ValueError`` (indices not checked)."""
    if not isinstance(faces, Tensor):
        try:
            faces = torch.as_tensor(faces)
        except Exception as exc:
            raise ValueError(f"faces must be an (F, 3) integer tensor ({exc})") from exc
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {tuple(faces.shape)}")
    if faces.is_floating_point() or faces.is_complex() or faces.dtype == torch.bool:
        raise ValueError(f"faces must be integer vertex indices, got dtype {faces.dtype}")
    return faces


def _check_faces(faces: Any, n_verts: int, device: torch.device) -> Tensor:
    """``(F, 3)`` long on ``device``, every index in ``[0, n_verts)`` (one device sync)."""
    faces = _face_tensor(faces).to(device=device, dtype=torch.long)
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= n_verts:
        raise ValueError(f"faces index vertices outside [0, {n_verts}): range {lo}..{hi}")
    return faces



def _check_sample_offset(sample_offset: Any) -> tuple[float, float]:
    """``(ox, oy)`` floats in ``[0, 1)`` pixels."""
    ox, oy = (float(v) for v in sample_offset)
    if not (0.0 <= ox < 1.0 and 0.0 <= oy < 1.0):
        raise ValueError(f"sample_offset must lie in [0, 1) x [0, 1) pixels, got {sample_offset}")
    return ox, oy


def rasterize(
    verts: Tensor,
    faces: Tensor,
    cameras: Cameras,
    *,
    settings: RasterSettings = RasterSettings(),
    sample_offset: tuple[float, float] = (0.5, 0.5),
) -> Fragments:
    """Project ``B`` meshes into ``V`` views each and find the nearest face at every pixel.

    Args:
        verts: ``(B, N, 3)`` world positions, metres (float32 or float64).
        faces: ``(F, 3)`` integer vertex indices, shared by the batch.
        cameras: batch shape ``(B, V)``, ``(1, V)``, ``(V,)`` or ``()``.
        settings: hidden-back-face culling (:class:`RasterSettings`); the result
            does not depend on it.
        sample_offset: where inside a pixel the sample sits, in pixels from its
            top-left corner; ``(0.5, 0.5)`` is the centre.

    Returns:
        :class:`Fragments` (face ids are not differentiable; ``screen`` is).

    Raises:
        ValueError: malformed shapes, NaN/inf vertices, out-of-range faces, a bad offset.
    """
    verts = _check_verts(verts)
    faces = _check_faces(faces, verts.shape[1], verts.device)
    cams = _cams_for(cameras, verts.shape[0], verts.dtype, verts.device)
    if not isinstance(settings, RasterSettings):
        raise ValueError(f"settings must be a lego.render.RasterSettings, got {type(settings).__name__}")
    return _rasterize(verts, faces, cams, settings, _check_sample_offset(sample_offset))


def _rasterize(
    verts: Tensor, faces: Tensor, cams: Cameras, settings: RasterSettings, offset: tuple[float, float]
) -> Fragments:
    """:func:`rasterize` on checked inputs (``cams`` of batch shape ``(B, V)``)."""
    m_views = cams.batch_shape[0] * cams.batch_shape[1]
    screen = tuple(t.reshape(m_views, verts.shape[1]) for t in _project(verts, cams))  # (M, N) planes
    return visibility(screen, faces, cams, settings, offset)


def _expand(counts: Tensor, total: int) -> tuple[Tensor, Tensor]:
    """For ``counts (K,)`` summing to ``total``: (owner (total,), offset within owner (total,)).

    ``owner`` is ``repeat_interleave(arange(K), counts)``, built as a cumulative
    sum of run starts, which is about three times cheaper on CPU.
    """
    start = torch.cumsum(counts, 0) - counts
    marks = torch.zeros(total + 1, dtype=counts.dtype, device=counts.device)
    # Empty runs share their start with the next run, which then counts both.
    marks.scatter_add_(0, start, torch.ones_like(start))
    owner = torch.cumsum(marks[:total], 0) - 1
    offset = torch.arange(total, device=counts.device) - start.index_select(0, owner)
    return owner, offset


def _pixel_coords(pix: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Column and row of flat pixel ids ``m * H * W + j * W + i``."""
    if size & (size - 1) == 0:  # power of two: bit operations, far cheaper than int64 division
        sh = size.bit_length() - 1
        return pix & (size - 1), (pix >> sh) & (size - 1)
    loc = pix % (size * size)
    return loc % size, torch.div(loc, size, rounding_mode="floor")


def _view_of(pix: Tensor, hw: int) -> Tensor:
    """View index ``m`` of flat pixel ids."""
    if hw & (hw - 1) == 0:
        return pix >> (hw.bit_length() - 1)
    return torch.div(pix, hw, rounding_mode="floor")



def _sort3(ka: Tensor, kb: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
    return torch.where(cond, kb, ka), torch.where(cond, ka, kb)



@torch.no_grad()
def visibility(
    screen: tuple[Tensor, Tensor, Tensor],
    faces: Tensor,
    cameras: Cameras,
    settings: RasterSettings = RasterSettings(),
    sample_offset: tuple[float, float] = (0.5, 0.5),
) -> Fragments:
    """Rasterize every face of every view at once and z-buffer the fragments.

    Two passes: front faces first, then the back faces that a conservative
    hierarchical-z test cannot prove hidden behind them. On a closed-ish head
    about half the faces are back-facing and almost all are hidden, so this
    halves the enumeration; the neck opening's inside still renders.

    Args:
        screen: ``(x, y, depth)`` of the vertices, each ``(M, N)``: screen pixels
            and metres (as :func:`lego.render.cameras._project` gives them,
            flattened to ``M = B x V`` views); kept in the result as they are.
        faces: ``(F, 3)`` long, already checked.
        cameras: the ``(B, V)`` batch the vertices were projected with (image
            size and per-fragment ``near``/``far`` clip range).
        settings: the hidden-back-face culling.
        sample_offset: sample position inside a pixel (0.5, 0.5 = centre), checked.
    """
    sx, sy, sz = screen
    size, near, far = cameras.image_size, cameras.near, cameras.far
    ox, oy = sample_offset
    m_views = sx.shape[0]
    n_faces = faces.shape[0]
    hw = size * size
    dev = sx.device
    corners = [faces[:, k] for k in range(3)]
    x0, x1, x2 = (sx.index_select(1, c) for c in corners)  # (M, F) each
    y0, y1, y2 = (sy.index_select(1, c) for c in corners)
    z0, z1, z2 = (sz.index_select(1, c) for c in corners)
    area2 = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)  # twice the signed area, y-down screen
    zmin = torch.minimum(torch.minimum(z0, z1), z2)
    zmax = torch.maximum(torch.maximum(z0, z1), z2)
    valid = (zmin > _MIN_DEPTH) & (area2.abs() > _MIN_AREA)
    # Counter-clockwise with y up (OpenGL's front) is clockwise with y down.
    front = area2 < 0
    # Rows whose sample line y = j + oy meets the face's y-range (inclusive at
    # both ends, so a sample exactly on a shared edge is never a hole).
    j0 = torch.ceil(torch.minimum(torch.minimum(y0, y1), y2) - oy).clamp_min(0)
    j1 = torch.floor(torch.maximum(torch.maximum(y0, y1), y2) - oy).clamp_max(size - 1)
    i0 = torch.ceil(torch.minimum(torch.minimum(x0, x1), x2) - ox).clamp_min(0)
    i1 = torch.floor(torch.maximum(torch.maximum(x0, x1), x2) - ox).clamp_max(size - 1)
    keep = valid & (j1 >= j0) & (i1 >= i0) & (zmax >= near) & (zmin <= far)
    planes = [t.reshape(-1) for t in (x0, x1, x2, y0, y1, y2, z0, z1, z2, area2, j0, j1, zmin, zmax)]
    zbuf = torch.zeros(m_views * hw, dtype=torch.int64, device=dev)
    back = (keep & ~front).reshape(-1).nonzero().squeeze(1)
    if back.numel() < settings.hiz_min_back:  # too few to pay for a second pass
        _raster_pass(keep.reshape(-1).nonzero().squeeze(1), planes, zbuf, n_faces, size, near, far, ox, oy)
    else:
        _raster_pass((keep & front).reshape(-1).nonzero().squeeze(1), planes, zbuf, n_faces, size, near, far, ox, oy)
        boxes = [t.reshape(-1).index_select(0, back).long() for t in (i0, i1, j0, j1)]
        back = back[~_hidden_by_front(back, boxes, zmin, zbuf, n_faces, m_views, size, settings.hiz_tiles)]
        _raster_pass(back, planes, zbuf, n_faces, size, near, far, ox, oy)

    fid = (zbuf & 0xFFFFFFFF) - 1
    hard = zbuf > 0
    pix = hard.nonzero().squeeze(1)
    gf = fid.index_select(0, pix) + _view_of(pix, hw) * n_faces
    bsz, n_views = cameras.batch_shape
    return Fragments(
        face_index=fid,
        covered=hard,
        pixels=pix,
        pixel_faces=gf,
        front_facing=front.reshape(-1),
        rasterizable=valid.reshape(-1),
        screen=(sx, sy, sz),
        faces=faces,
        batch_shape=(int(bsz), int(n_views)),
        image_size=size,
        sample_offset=(ox, oy),
    )


def _hidden_by_front(
    back: Tensor,
    boxes: list[Tensor],
    zmin: Tensor,
    zbuf: Tensor,
    n_faces: int,
    m_views: int,
    size: int,
    tiles: tuple[int, ...],
) -> Tensor:
    """``(K,)`` bool: back face ``back[k]`` is provably behind the front faces already in ``zbuf``.

    ``boxes`` are the faces' pixel boxes ``i0, i1, j0, j1 (K,)``; ``zmin (M, F)``
    their nearest depths. Conservative: a face is only marked hidden when every
    tile its box touches is entirely covered by nearer front fragments.
    """
    dev = zbuf.device
    # 1/depth of the nearest front fragment per pixel (0 where empty), then
    # per tile its minimum: everything in the tile is at least that near.
    wimg = (zbuf >> 32).to(torch.int32).view(torch.float32)
    w_back = (1.0 / zmin.reshape(-1).index_select(0, back)).float()  # nearest possible point of the face
    hidden = torch.zeros(back.numel(), dtype=torch.bool, device=dev)
    todo = torch.ones_like(hidden)
    bi0, bi1, bj0, bj1 = boxes
    bm = torch.div(back, n_faces, rounding_mode="floor")
    tmin = wimg.reshape(m_views, size, size)
    done = 1
    for tile in tiles:  # powers of two: tile indices are shifts
        if tile >= size or size % tile:
            break
        sh = tile.bit_length() - 1
        nt = size // tile
        # Min-pool from the previous (finer) level.
        k = tile // done
        tmin = tmin.reshape(m_views, nt, k, nt, k).amin(4).amin(2)
        done = tile
        tflat = tmin.reshape(-1)
        ti0, ti1, tj0, tj1 = bi0 >> sh, bi1 >> sh, bj0 >> sh, bj1 >> sh
        # The four corner tiles cover the face's box when it spans <= 2 tiles per axis.
        fits = todo & (ti1 - ti0 <= 1) & (tj1 - tj0 <= 1)
        r0 = bm * (nt * nt) + tj0 * nt
        r1 = r0 + (tj1 - tj0) * nt
        occ = torch.minimum(
            torch.minimum(tflat.index_select(0, r0 + ti0), tflat.index_select(0, r0 + ti1)),
            torch.minimum(tflat.index_select(0, r1 + ti0), tflat.index_select(0, r1 + ti1)),
        )
        # A margin keeps the test conservative against rounding in the fragments' 1/depth.
        hidden |= fits & (w_back * (1.0 + 1e-5) < occ)
        todo &= ~fits
    return hidden


def _raster_pass(
    fidx: Tensor,
    planes: list[Tensor],
    zbuf: Tensor,
    n_faces: int,
    size: int,
    near: float,
    far: float,
    ox: float,
    oy: float,
) -> None:
    """Rasterize the faces ``fidx`` (global ids) into ``zbuf`` (amax of packed keys)."""
    if fidx.numel() == 0:
        return
    hw = size * size
    x0, x1, x2, y0, y1, y2, z0, z1, z2, a2, j0f, j1f, zmin, zmax = (t.index_select(0, fidx) for t in planes)
    # Per-fragment clipping is only needed where a face straddles a clip plane.
    straddle = bool(((zmin < near) | (zmax > far)).any())

    # Corners sorted by y (a top, b middle, c bottom) by a 3-element sorting
    # network. A row's span is bounded by the long edge a-c and by a-b above b,
    # b-c below. Every edge is evaluated from its upper endpoint with the same
    # slope expression, so an edge shared by two faces gives bit-identical
    # crossings in both: no cracks between faces.
    xa, xb, xc, ya, yb, yc = x0, x1, x2, y0, y1, y2
    c = yb < ya
    xa, xb = _sort3(xa, xb, c)
    ya, yb = _sort3(ya, yb, c)
    c = yc < yb
    xb, xc = _sort3(xb, xc, c)
    yb, yc = _sort3(yb, yc, c)
    c = yb < ya
    xa, xb = _sort3(xa, xb, c)
    ya, yb = _sort3(ya, yb, c)
    one = torch.ones_like(ya)
    s_ac = (xc - xa) / (yc - ya)  # yc > ya: the face has non-zero area
    dab, dbc = yb - ya, yc - yb
    s_ab = torch.where(dab > 0, (xb - xa) / torch.where(dab > 0, dab, one), 0.0)
    s_bc = torch.where(dbc > 0, (xc - xb) / torch.where(dbc > 0, dbc, one), 0.0)
    # 1/depth is affine in screen space: w(p) = wc + wgx * px + wgy * py.
    w0, w1, w2 = 1.0 / z0, 1.0 / z1, 1.0 / z2
    dw1, dw2 = (w1 - w0) / a2, (w2 - w0) / a2
    wgx = dw1 * (y2 - y0) - dw2 * (y1 - y0)
    wgy = dw2 * (x1 - x0) - dw1 * (x2 - x0)
    wc = w0 - wgx * x0 - wgy * y0
    nrows = (j1f - j0f + 1).long()
    m_f = torch.div(fidx, n_faces, rounding_mode="floor")
    # The key's low bits hold f + 1, so an empty pixel (key 0) decodes to -1.
    f1 = fidx - m_f * n_faces + 1
    base = m_f * hw  # first pixel of the face's view

    # ---- faces -> rows
    k2 = int(nrows.sum())
    rface, roff = _expand(nrows, k2)
    ya, xa, s_ac, yb, xb, s_ab, s_bc, j0r, wc, wgx, wgy = (
        t.index_select(0, rface) for t in (ya, xa, s_ac, yb, xb, s_ab, s_bc, j0f, wc, wgx, wgy)
    )
    jr = j0r + roff.to(ya.dtype)
    ys = jr + oy
    x_long = xa + (ys - ya) * s_ac
    x_short = torch.where(ys < yb, xa + (ys - ya) * s_ab, xb + (ys - yb) * s_bc)
    ci0 = torch.ceil(torch.minimum(x_long, x_short) - ox).clamp_min(0)
    ci1 = torch.floor(torch.maximum(x_long, x_short) - ox).clamp_max(size - 1)
    ncols = (ci1 - ci0 + 1).clamp_min(0).long()
    wrow = wc + wgx * (ci0 + ox) + wgy * ys  # 1/depth at the row's first sample
    prow0 = base.index_select(0, rface) + jr.long() * size + ci0.long()
    f1_r = f1.index_select(0, rface)

    # ---- rows -> pixels
    k3 = int(ncols.sum())
    prow, poff = _expand(ncols, k3)
    pix = prow0.index_select(0, prow) + poff
    wv = torch.addcmul(wrow.index_select(0, prow), wgx.index_select(0, prow), poff.to(wrow.dtype))
    # The float32 bits of a positive float order like the float itself: pack them
    # above the face id so one amax finds both the nearest depth and its face.
    key = (wv.float().view(torch.int32).to(torch.int64) << 32) | f1_r.index_select(0, prow)
    if straddle:
        key = key * ((wv >= 1.0 / far) & (wv <= 1.0 / near))
    zbuf.scatter_reduce_(0, pix, key, reduce="amax", include_self=True)
