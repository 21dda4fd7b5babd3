"""Shading: the light, Lambert + ambient shading of the covered pixels, and compositing.

Shading is Lambert + ambient with a directional light; normals are the
interpolated vertex normals (:func:`lego.mesh.vertex_normals`) in camera space,
flipped on back faces so that a pixel covered by a back-facing face is shaded
from the side the camera sees. The per-pixel step :class:`_Shade` has a
hand-written backward that scatters into the per-face tables of
:mod:`lego.render.interpolate`. Compositing lays the shaded pixels, softened at
the silhouette by :mod:`lego.render.silhouette`, over a constant background.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import torch
from torch import Tensor

from .cameras import Cameras, _as_float_tensor, _to_camera
from .interpolate import (
    _affine_rows,
    _attribute_rows,
    _attribute_table,
    _corner_rows,
    _FaceTables,
    _scatter_row,
)
from .raster import Fragments

__all__ = ["Light", "DEFAULT_ALBEDO", "DEFAULT_BACKGROUND"]

#: Default surface colour (linear RGB in [0, 1]): a light neutral grey-beige.
DEFAULT_ALBEDO = (0.80, 0.76, 0.72)
#: Default background colour: white-ish, like the viz module's renders.
DEFAULT_BACKGROUND = (1.0, 1.0, 1.0)


@dataclass(frozen=True, eq=False)
class Light:
    """A directional light plus ambient term (Lambert shading).

    ``shade = albedo * (ambient + diffuse * max(0, n . l)) * color``, clamped to [0, 1].

    Attributes:
        direction: unit-free vector pointing from the surface **toward** the
            light, ``(3,)`` or broadcastable to ``(B, V, 3)`` (per mesh and view).
            In camera space by default (x right, y up, +z toward the viewer), so
            the shading reads the same from every view. May require grad.
        ambient: ambient fraction (float or tensor broadcastable to ``(B, V)``).
        diffuse: diffuse intensity (float or tensor broadcastable to ``(B, V)``).
        color: ``(3,)`` light colour multiplier.
        space: ``"camera"`` (default) or ``"world"`` for ``direction``.
    """

    direction: Tensor | Sequence[float] = (-0.35, 0.45, 1.0)
    ambient: Tensor | float = 0.35
    diffuse: Tensor | float = 0.65
    color: Tensor | Sequence[float] = (1.0, 1.0, 1.0)
    space: str = "camera"

    def __post_init__(self) -> None:
        if self.space not in ("camera", "world"):
            raise ValueError(f"Light.space must be 'camera' or 'world', got {self.space!r}")



class _Shade(torch.autograd.Function):
    """Lambert shading of the covered pixels, with a hand-written backward.

    Inputs: ``tab (12, U)`` affine rows of the (unnormalized) camera-space normal
    ``nu`` (3 rows) and of ``diffuse * (nu . l)`` (1 row); ``amb (U,)``; the
    pixels' face rows ``index (P,)`` and offsets ``dx, dy (P,)``; ``rgb (3,)``
    albedo times light colour (constant).

    Outputs: ``color (3, P) = rgb * (amb + relu(nu . l) / |nu|)`` and
    ``normals (3, P) = nu / |nu|``. Writing the backward by hand avoids the
    dozens of full-size temporaries autograd would keep for the same maths.
    """

    @staticmethod
    def forward(ctx: Any, tab: Tensor, amb: Tensor, index: Tensor, dx: Tensor, dy: Tensor, rgb: Tensor):
        ctx.set_materialize_grads(False)
        val = _affine_rows(tab, index, dx, dy)
        nu, nl = val[:3], val[3]
        inv_len = torch.rsqrt((nu * nu).sum(0).clamp_min(1e-30))
        n = nu * inv_len
        shade = amb.index_select(0, index) + nl.clamp_min(0.0) * inv_len
        color = rgb.unsqueeze(1) * shade
        ctx.save_for_backward(index, dx, dy, n, inv_len, nl, rgb)
        ctx.n_faces = tab.shape[1]
        return color, n

    @staticmethod
    def backward(ctx: Any, g_color: Tensor | None, g_n: Tensor | None):
        index, dx, dy, n, inv_len, nl, rgb = ctx.saved_tensors
        gt = torch.zeros(12, ctx.n_faces, dtype=n.dtype, device=n.device)
        g_amb = None
        g_nu = None
        if g_color is not None:
            g_shade = g_color[0] * rgb[0] + g_color[1] * rgb[1] + g_color[2] * rgb[2]
            g_amb = torch.zeros(ctx.n_faces, dtype=n.dtype, device=n.device).index_add_(0, index, g_shade)
            gs = g_shade * inv_len
            _scatter_row(gt, 3, gs * (nl > 0), index, dx, dy)
            # d(relu(nl) / |nu|) / d nu = -relu(nl) nu / |nu|^3
            g_nu = n * (-gs * nl.clamp_min(0.0) * inv_len)
        if g_n is not None:
            # d(nu / |nu|) / d nu = (I - n n^T) / |nu|
            g2 = (g_n - n * (g_n * n).sum(0)) * inv_len
            g_nu = g2 if g_nu is None else g_nu + g2
        if g_nu is not None:
            for c in range(3):
                _scatter_row(gt, c, g_nu[c], index, dx, dy)
        return gt, g_amb, None, None, None, None



def _rgb(value: Any, name: str, dtype: torch.dtype, device: torch.device) -> Tensor:
    c = _as_float_tensor(value, name, device=device, dtype=dtype)
    if c.shape != (3,):
        raise ValueError(f"{name} must be an RGB triple, got shape {tuple(c.shape)}")
    if bool(((c < 0) | (c > 1)).any()):
        raise ValueError(f"{name} must lie in [0, 1], got {c.tolist()}")
    return c



def _as_light_tensor(value: Any, name: str, dt: torch.dtype, dev: torch.device, shape: tuple[int, ...]) -> Tensor:
    t = _as_float_tensor(value, name, device=dev, dtype=dt)
    try:
        return torch.broadcast_to(t, shape)
    except RuntimeError as exc:
        raise ValueError(f"{name} of shape {tuple(t.shape)} does not broadcast to {shape}") from exc


def _albedo(albedo: Any, bsz: int, n_verts: int, dt: torch.dtype, dev: torch.device) -> Tensor:
    a = _as_float_tensor(albedo, "albedo", device=dev, dtype=dt)
    if a.shape == (3,):
        pass
    elif a.shape == (n_verts, 3):
        a = a.unsqueeze(0).expand(bsz, n_verts, 3)
    elif a.shape != (bsz, n_verts, 3):
        raise ValueError(f"albedo must have shape (3,), ({n_verts}, 3) or ({bsz}, {n_verts}, 3), got {tuple(a.shape)}")
    if bool(((a < 0) | (a > 1)).any()):
        raise ValueError("albedo must lie in [0, 1]")
    return a


def _light_rows(light: Light, cams: Cameras, m_u: Tensor, dt: torch.dtype, dev: torch.device
                ) -> tuple[Tensor, Tensor, Tensor]:
    """``diffuse * l`` per table row ``(3, U)`` (unit camera-space light), and ambient, diffuse ``(M,)``."""
    bsz, n_views = cams.batch_shape
    ldir = _as_light_tensor(light.direction, "Light.direction", dt, dev, (bsz, n_views, 3))
    if light.space == "world":
        ldir = torch.einsum("bvij,bvj->bvi", cams.R, ldir)
    ldir = ldir / torch.linalg.vector_norm(ldir, dim=-1, keepdim=True).clamp_min(1e-12)
    amb = _as_light_tensor(light.ambient, "Light.ambient", dt, dev, (bsz, n_views)).reshape(-1)
    dif = _as_light_tensor(light.diffuse, "Light.diffuse", dt, dev, (bsz, n_views)).reshape(-1)
    l_u = (ldir.reshape(bsz * n_views, 3) * dif.unsqueeze(1)).index_select(0, m_u).t()  # (3, U)
    return l_u, amb, dif


def _shade(
    fr: Fragments,
    tabs: _FaceTables,
    verts: Tensor,
    cams: Cameras,
    light: Light,
    albedo: Tensor,
    light_rgb: Tensor,
) -> tuple[Tensor, Tensor]:
    """Lambert colour ``(3, P)`` in [0, 1] and unit camera-space normals ``(3, P)`` of the covered pixels.

    Args:
        fr, tabs: the fragments and their interpolation tables.
        verts: ``(B, N, 3)`` world positions (for the vertex normals).
        cams: the ``(B, V)`` cameras (camera-space normals, world-space light).
        light: the (checked) light.
        albedo: ``(3,)`` constant or ``(B, N, 3)`` per-vertex colour, checked.
        light_rgb: ``(3,)`` light colour, checked.
    """
    # lego.mesh imports trimesh (about a second): load it on the first render,
    # not on `import lego.render`.
    from lego.mesh import vertex_normals

    dt, dev = verts.dtype, verts.device
    n_views = cams.batch_shape[1]
    n_verts = verts.shape[1]
    n_u = tabs.ufaces.numel()
    # Camera-space vertex normals, flipped on back faces. n(p) ~ sum_k u_k n_k is
    # affine in p as well (the 1/depth scale drops out when normalizing).
    vn = vertex_normals(verts, fr.faces, validate=False)  # (B, N, 3) world; faces checked by the caller
    ncam = torch.stack([t.reshape(-1) for t in _to_camera(vn, cams.R, None)])  # (3, M*N)
    sign = torch.where(fr.front_facing.index_select(0, tabs.ufaces), 1.0, -1.0).to(dt)
    # nmat[c, j] = sign * sum_k n_k[c] * u_k[j]: (xyz c, coefficient j, U)
    nmat = _attribute_table(ncam, tabs.crow, tabs.umat) * sign
    l_u, amb, dif = _light_rows(light, cams, tabs.m_u, dt, dev)
    nl = (nmat * l_u.unsqueeze(1)).sum(0)  # diffuse * (n . l), unnormalized: (coefficient, U)
    shade_tab = torch.cat([nmat.reshape(9, n_u), nl], 0)  # rows: n_x, n_y, n_z, diffuse n.l

    amb_u = amb.index_select(0, tabs.m_u)
    if albedo.ndim == 3:  # per-vertex colours: sum_k u_k a_k / sum_k u_k
        shade, normals = _Shade.apply(shade_tab, amb_u, tabs.inv, tabs.dx, tabs.dy, light_rgb)
        arow = _corner_rows(fr, tabs, torch.div(tabs.m_u, n_views, rounding_mode="floor"), n_verts)
        num, inv_depth = _attribute_rows(albedo.reshape(-1, 3).t(), arow, tabs)
        color = shade * num / inv_depth
        peak = float((amb + dif).detach().max()) * float(light_rgb.detach().max())
    else:
        color, normals = _Shade.apply(shade_tab, amb_u, tabs.inv, tabs.dx, tabs.dy, albedo * light_rgb)
        peak = float((amb + dif).detach().max()) * float((albedo * light_rgb).detach().max())
    if peak > 1.0 or float(amb.detach().min()) < 0.0 or float(dif.detach().min()) < 0.0:
        color = color.clamp(0.0, 1.0)  # only then can the shading leave [0, 1]
    return color, normals


def _composite(
    fr: Fragments, color: Tensor, band: tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None, background: Tensor
) -> tuple[Tensor, Tensor]:
    """Lay the shaded pixels over the background: ``(3, M*H*W)`` image planes and ``(M*H*W,)`` coverage.

    ``band`` is the soft silhouette band of :func:`lego.render.silhouette._soft_band`
    (``None`` for hard edges): its covered pixels blend toward the background,
    its background pixels toward the colour of the nearest covered one.
    """
    pix = fr.pixels
    dt, dev = color.dtype, color.device
    image = torch.empty(3, fr.covered.numel(), dtype=dt, device=dev)
    for ch in range(3):
        image[ch].fill_(float(background[ch]))
    mask = fr.covered.to(dt)
    if band is None:
        image.index_copy_(1, pix, color)
        return image, mask
    p_band, c_band, q_band, q_cov, q_col = band
    bgc = background.unsqueeze(1)
    # Covered band pixels blend toward the background; the others keep their colour.
    color = color.index_copy(1, p_band, c_band * color.index_select(1, p_band) + (1.0 - c_band) * bgc)
    image.index_copy_(1, torch.cat([pix, q_band]), torch.cat([color, q_cov * q_col + (1.0 - q_cov) * bgc], 1))
    mask.index_copy_(0, torch.cat([pix.index_select(0, p_band), q_band]), torch.cat([c_band, q_cov]))
    return image, mask
