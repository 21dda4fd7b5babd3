"""``render()``: the convenience that runs the whole pipeline, and its :class:`RenderOutput`.

The stages, each in its own module and usable on its own (as nvdiffrast's ops are):

1. cameras (:mod:`~lego.render.cameras`): project the vertices into every view;
2. rasterize (:mod:`~lego.render.raster`): nearest face per pixel, not differentiable;
3. interpolate (:mod:`~lego.render.interpolate`): per-face affine tables, evaluated
   per covered pixel, differentiable;
4. shade (:mod:`~lego.render.shade`): Lambert + ambient, normals flipped on back faces;
5. soft edges (:mod:`~lego.render.silhouette`): fractional coverage at the silhouette;
6. composite (:mod:`~lego.render.shade`): over the background.

All (mesh, view) pairs go through one batched rasterization; see the stage
modules for the method and :mod:`lego.render.cameras` for the conventions.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import torch
from torch import Tensor

from .cameras import Cameras, _as_float_tensor, _cams_for, _check_verts
from .interpolate import _face_tables, _Interp
from .raster import (
    Fragments,
    RasterSettings,
    _check_faces,
    _check_sample_offset,
    _rasterize,
)
from .shade import (
    DEFAULT_ALBEDO,
    DEFAULT_BACKGROUND,
    Light,
    _albedo,
    _composite,
    _rgb,
    _shade,
)
from .silhouette import MeshTopology, _soft_band

__all__ = ["RenderOutput", "render"]


class RenderOutput:
    """Everything :func:`render` produces; ``B`` meshes x ``V`` views of ``H x W`` pixels.

    Attributes:
        image: ``(B, V, H, W, 3)`` RGB in [0, 1], shaded and composited over the
            background with the soft coverage.
        mask: ``(B, V, H, W)`` soft coverage in [0, 1] (equals ``hard_mask`` when
            ``soft_edges == 0``); differentiable at silhouettes.
        hard_mask: ``(B, V, H, W)`` bool, pixel centre covered by some face.
        depth: ``(B, V, H, W)`` distance along the optical axis (``-z_cam``,
            metres) at covered pixels, **0 where empty** (as pyrender).
        normals: ``(B, V, H, W, 3)`` unit camera-space normals (interpolated vertex
            normals, flipped on back faces so they face the camera), 0 where empty.
        face_id: ``(B, V, H, W)`` long index into ``faces`` of the visible face,
            -1 where empty.
        bary: ``(B, V, H, W, 3)`` perspective-correct barycentrics of the visible
            face (weights of ``faces[face_id]``'s corners), 0 where empty.
        fragments: the :class:`Fragments` the image was rasterized from (or
            ``None``), for :func:`lego.render.interpolate` of further attributes.

    ``depth``, ``normals`` and ``bary`` are assembled on first access (a
    training step that only needs ``image`` does not pay for them); access them
    before calling ``backward`` if you want gradients through them.
    """

    def __init__(
        self,
        image: Tensor,
        mask: Tensor,
        hard_mask: Tensor,
        face_id: Tensor,
        lazy: dict[str, Callable[[], Tensor]],
        fragments: Fragments | None = None,
    ) -> None:
        self.image = image
        self.mask = mask
        self.hard_mask = hard_mask
        self.face_id = face_id
        self.fragments = fragments
        self._lazy = lazy
        self._done: dict[str, Tensor] = {}

    def _get(self, name: str) -> Tensor:
        if name not in self._done:
            self._done[name] = self._lazy[name]()
        return self._done[name]

    @property
    def depth(self) -> Tensor:
        """``(B, V, H, W)`` optical-axis depth in metres, 0 where empty."""
        return self._get("depth")

    @property
    def normals(self) -> Tensor:
        """``(B, V, H, W, 3)`` unit camera-space normals, 0 where empty."""
        return self._get("normals")

    @property
    def bary(self) -> Tensor:
        """``(B, V, H, W, 3)`` perspective-correct barycentrics, 0 where empty."""
        return self._get("bary")

    def __repr__(self) -> str:
        return f"RenderOutput(image={tuple(self.image.shape)}, dtype={self.image.dtype})"


def render(
    verts: Tensor,
    faces: Tensor,
    cameras: Cameras,
    *,
    light: Light | None = None,
    soft_edges: float = 1.0,
    albedo: Tensor | Sequence[float] = DEFAULT_ALBEDO,
    background: Tensor | Sequence[float] = DEFAULT_BACKGROUND,
    sample_offset: tuple[float, float] = (0.5, 0.5),
    topology: MeshTopology | None = None,
    raster_settings: RasterSettings = RasterSettings(),
) -> RenderOutput:
    """Render ``B`` meshes from ``V`` views each, in one batched rasterization.

    Runs the stages cameras -> rasterize -> interpolate -> shade -> soft edges
    -> composite (see the module docstring); each is available on its own
    (:func:`rasterize`, :func:`interpolate`, ...).

    Args:
        verts: ``(B, N, 3)`` world positions, metres (float32 or float64; the
            computation follows this dtype and device).
        faces: ``(F, 3)`` integer vertex indices, shared by the batch.
        cameras: batch shape ``(B, V)``, ``(1, V)``, ``(V,)`` or ``()`` (see :class:`Cameras`).
        light: shading (defaults to ``Light()``: key light from the upper left
            in camera space).
        soft_edges: half-width ``w`` of the silhouette antialiasing ramp in
            pixels: coverage is ``clamp(0.5 + d / (2w), 0, 1)`` at signed distance
            ``d`` (pixels, positive inside) from the object/background
            boundary. ``0`` gives the hard mask (no silhouette gradients).
        albedo: ``(3,)`` surface colour, or ``(N, 3)`` / ``(B, N, 3)`` per-vertex
            colours, linear RGB in [0, 1].
        background: ``(3,)`` RGB in [0, 1] (a constant: no gradient).
        sample_offset: where inside a pixel the sample sits, in pixels from its
            top-left corner; ``(0.5, 0.5)`` is the centre (default). (Another value
            reproduces e.g. the first sample of an MSAA rasterizer.)
        topology: the faces' :class:`MeshTopology` (the soft edges need its face
            adjacency). Pass the same one to every call that renders these faces
            (``HierarchicalRig`` does); ``None`` builds a new one, i.e. computes
            the adjacency again (about a millisecond for the tiny head).
        raster_settings: the rasterizer's hidden-back-face culling
            (:class:`RasterSettings`); the images do not depend on it.

    Returns:
        :class:`RenderOutput`; ``image``, ``mask``, ``depth``, ``normals`` and
        ``bary`` are differentiable with respect to ``verts``, the cameras and the
        light (``face_id`` and ``hard_mask`` are not).

    Raises:
        ValueError: malformed shapes, NaN/inf vertices, out-of-range faces,
            negative ``soft_edges``, colours outside [0, 1], a ``topology`` of
            other faces.
    """
    verts, faces, cams, light, offset, bg, lcol, alb = _check_inputs(
        verts, faces, cameras, light, soft_edges, albedo, background, sample_offset, topology, raster_settings
    )
    fragments = _rasterize(verts, faces, cams, raster_settings, offset)
    tabs = _face_tables(fragments)
    color, normals = _shade(fragments, tabs, verts, cams, light, alb, lcol)
    band = None
    if soft_edges > 0 and fragments.pixels.numel() > 0:
        topology = MeshTopology(faces) if topology is None else topology
        band = _soft_band(fragments, tabs, color, topology._adjacency_on(verts.device), float(soft_edges))
    image, mask = _composite(fragments, color, band, bg)
    return _output(fragments, image, mask, normals)


def _check_inputs(
    verts: Any,
    faces: Any,
    cameras: Any,
    light: Any,
    soft_edges: Any,
    albedo: Any,
    background: Any,
    sample_offset: Any,
    topology: Any,
    raster_settings: Any,
) -> tuple[Tensor, Tensor, Cameras, Light, tuple[float, float], Tensor, Tensor, Tensor]:
    """:func:`render`'s arguments, checked and converted to ``verts``' dtype and device.

    Returns ``(verts, faces (F, 3) long, cameras (B, V), light, sample offset,
    background (3,), light colour (3,), albedo (3,) or (B, N, 3))``.
    """
    faces_arg = faces
    verts = _check_verts(verts)
    bsz, n_verts, _ = verts.shape
    dev, dt = verts.device, verts.dtype
    faces = _check_faces(faces, n_verts, dev)
    cams = _cams_for(cameras, bsz, dt, dev)
    if isinstance(soft_edges, bool) or not (
        isinstance(soft_edges, (int, float)) and math.isfinite(soft_edges) and soft_edges >= 0
    ):
        raise ValueError(f"soft_edges must be a finite number >= 0 (pixels), got {soft_edges!r}")
    light = Light() if light is None else light
    if not isinstance(light, Light):
        raise ValueError(f"light must be a lego.render.Light, got {type(light).__name__}")
    offset = _check_sample_offset(sample_offset)
    bg = _rgb(background, "background", dt, dev)
    lcol = _as_float_tensor(light.color, "Light.color", device=dev, dtype=dt)
    if lcol.shape != (3,):
        raise ValueError(f"Light.color must be an RGB triple, got shape {tuple(lcol.shape)}")
    alb = _albedo(albedo, bsz, n_verts, dt, dev)
    if topology is not None:
        if not isinstance(topology, MeshTopology):
            raise ValueError(f"topology must be a lego.render.MeshTopology, got {type(topology).__name__}")
        if not topology.matches(faces_arg):
            raise ValueError(
                f"topology was built for other faces ({topology.n_faces} faces; these have {faces.shape[0]})"
            )
    if not isinstance(raster_settings, RasterSettings):
        raise ValueError(f"raster_settings must be a lego.render.RasterSettings, got {type(raster_settings).__name__}")
    return verts, faces, cams, light, offset, bg, lcol, alb


def _output(fragments: Fragments, image: Tensor, mask: Tensor, normals: Tensor) -> RenderOutput:
    """Wrap the flat ``(3, M*H*W)`` image, ``(M*H*W,)`` mask and ``(3, P)`` normals as a :class:`RenderOutput`."""
    tabs = _face_tables(fragments)  # the tables render() built (cached on the fragments)
    bsz, n_views = fragments.batch_shape
    size = fragments.image_size
    shp = (bsz, n_views, size, size)
    total = bsz * n_views * size * size
    pix = fragments.pixels
    dt, dev = image.dtype, image.device

    def channels_last(t: Tensor) -> Tensor:
        # A contiguous copy (about a millisecond for 40 views): callers may .view() it.
        return t.reshape(3, *shp).permute(1, 2, 3, 4, 0).contiguous()

    interp: list[tuple[Tensor, Tensor]] = []

    def geometry() -> tuple[Tensor, Tensor]:
        if not interp:
            interp.append(_Interp.apply(tabs.geom, tabs.inv, tabs.dx, tabs.dy))
        return interp[0]

    def depth_img() -> Tensor:
        return torch.zeros(total, dtype=dt, device=dev).index_copy_(0, pix, geometry()[1]).reshape(shp)

    def bary_img() -> Tensor:
        return channels_last(torch.zeros(3, total, dtype=dt, device=dev).index_copy_(1, pix, geometry()[0]))

    def normals_img() -> Tensor:
        return channels_last(torch.zeros(3, total, dtype=dt, device=dev).index_copy_(1, pix, normals))

    return RenderOutput(
        image=channels_last(image),
        mask=mask.reshape(shp),
        hard_mask=fragments.covered.reshape(shp),
        face_id=fragments.face_index.reshape(shp),
        lazy={"depth": depth_img, "bary": bary_img, "normals": normals_img},
        fragments=fragments,
    )
