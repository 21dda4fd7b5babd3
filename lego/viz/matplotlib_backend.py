"""The no-GL backend: a painter's-algorithm rasteriser on an Agg canvas.

Depth-sorted 2D polygons (mesh faces and point dots) with per-face Lambert
shading that mimics pyrender's diffuse term under the same lights
(:mod:`lego.viz.scene`). Slower and flatter than pyrender, but it needs no GL,
so ``backend="auto"`` falls back to it when no context can be created.
"""

from __future__ import annotations

import math

import numpy as np

from lego.viz.geometry import _Geom
from lego.viz.scene import _AMBIENT, _LIGHTS_CAM, _View, _wire_alpha
from lego.viz.texture import _WIRE_COLOR, _checker_tone, _srgb_to_linear

# One depth-sortable group of 2D polygons: (polygons (K, V, 2) px, depth (K,)
# camera z, face colours (K, 3), edge colours (K, 3), line widths (K,) points).
_Layer = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _project(view: _View, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World (K, 3) -> pixel (K, 2) (x right, y down) and camera-space z (K,) (negative ahead)."""
    rot, pos = view.pose[:3, :3], view.pose[:3, 3]
    cam = (pts - pos) @ rot
    f = 1.0 / math.tan(view.fov / 2)
    zc = np.minimum(cam[:, 2], -1e-9)
    x = f * cam[:, 0] / -zc
    y = f * cam[:, 1] / -zc
    s = view.size
    return np.stack([(x + 1) * 0.5 * s, (1 - y) * 0.5 * s], axis=1), cam[:, 2]


def _lambert(normals_cam: np.ndarray) -> np.ndarray:
    """Per-row diffuse factor (K,) (linear) for unit normals (K, 3) in the camera frame."""
    shade = np.full(len(normals_cam), _AMBIENT)
    for direction, intensity in _LIGHTS_CAM:
        d = direction / np.linalg.norm(direction)
        # pyrender's diffuse term is (1 - 0.04) * albedo / pi * intensity * n.l
        shade += 0.96 * intensity / math.pi * np.clip(normals_cam @ d, 0.0, None)
    return shade


def _mpl_face_colors(view: _View, g: _Geom, p_cam: np.ndarray) -> np.ndarray:
    """Shaded sRGB colour per face, (F, 3) in [0, 1]; ``p_cam`` are (M, 3) camera-frame positions."""
    rot = view.pose[:3, :3]
    f = g.faces
    ncam = g.normals @ rot
    # Two-sided lighting: a face seen from behind is shaded with its flipped normal,
    # matching the reversed-copy trick used for pyrender.
    c = p_cam[f]
    fn = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    back = np.einsum("ij,ij->i", fn, -c.mean(1)) < 0
    sign = np.where(back, -1.0, 1.0)[:, None, None]
    shade = _lambert((ncam[f] * sign).reshape(-1, 3)).reshape(-1, 3).mean(1)
    albedo = np.broadcast_to(g.base, (len(f), 3)).copy()
    if g.vcolors is not None:
        albedo = albedo * g.vcolors[f].mean(1)
    if g.uv is not None:
        uvc = g.uv[f].mean(1)
        albedo = albedo * _checker_tone(uvc[:, 0], uvc[:, 1])[:, None]
    lin = _srgb_to_linear(albedo) * shade[:, None]
    return np.clip(lin, 0, 1) ** (1 / 2.2)


def _mesh_layer(view: _View, geom: _Geom, wireframe: bool) -> _Layer:
    """The mesh's faces in front of the near plane, shaded, with wireframe or crack-hiding edges."""
    px_to_pt = 72.0 / view.size  # the figure is 1 inch at dpi = size
    pix, zc = _project(view, geom.positions)
    rot, pos = view.pose[:3, :3], view.pose[:3, 3]
    cols = _mpl_face_colors(view, geom, (geom.positions - pos) @ rot)
    fz = zc[geom.faces]
    keep = (fz < -view.znear * 0.5).all(1)  # drop faces crossing behind the camera
    n = int(keep.sum())
    if wireframe:
        a = _wire_alpha(view, geom.positions, geom.faces)
        edges, width = a * np.array(_WIRE_COLOR) + (1 - a) * cols[keep], 0.6
    else:
        # Edges in the face colour hide the hairline cracks Agg leaves between
        # abutting antialiased triangles.
        edges, width = cols[keep], 1.0
    return pix[geom.faces][keep], fz.mean(1)[keep], cols[keep], edges, np.full(n, width * px_to_pt)


def _points_layer(view: _View, points: np.ndarray, colors: np.ndarray, point_px: float) -> _Layer:
    """Octagonal dots ``point_px`` wide for (P, 3) points with (P, 3) sRGB colours."""
    px_to_pt = 72.0 / view.size
    pix, zc = _project(view, points)
    keep = zc < -view.znear * 0.5
    k = np.linspace(0, 2 * np.pi, 9)[:-1]
    ring = np.stack([np.cos(k), np.sin(k)], 1) * (point_px / 2)
    # Points sit on the surface: pull them slightly toward the camera so they
    # sort after (in front of) the face they lie on.
    bias = 0.01 * (view.zfar - view.znear)
    pc = np.asarray(colors)[keep]
    return (pix[keep][:, None, :] + ring[None], zc[keep] + bias, pc, pc * 0.55,
            np.full(int(keep.sum()), 0.5 * px_to_pt))


def _rasterize(view: _View, layers: list[_Layer]) -> np.ndarray:
    """Paint all layers' polygons far to near on the background: (size, size, 3) uint8."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure

    s = view.size
    fig = Figure(figsize=(1, 1), dpi=s, facecolor=view.background)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, s)
    ax.set_ylim(s, 0)
    ax.set_axis_off()
    ax.set_facecolor(view.background)
    if layers:
        # Most negative camera z (farthest) first, so nearer polygons paint over it.
        order = np.argsort(np.concatenate([lay[1] for lay in layers]), kind="stable")
        all_polys = [p for lay in layers for p in lay[0]]
        coll = PolyCollection(
            [all_polys[i] for i in order],
            facecolors=np.concatenate([lay[2] for lay in layers])[order],
            edgecolors=np.concatenate([lay[3] for lay in layers])[order],
            linewidths=np.concatenate([lay[4] for lay in layers])[order],
            antialiaseds=True,
        )
        ax.add_collection(coll)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[:, :, :3]
    if img.shape[:2] != (s, s):  # dpi rounding on exotic sizes
        from PIL import Image

        img = np.asarray(Image.fromarray(np.ascontiguousarray(img)).resize((s, s)))
    return np.ascontiguousarray(img, dtype=np.uint8)


def _render_matplotlib(
    view: _View,
    geom: _Geom | None,
    wireframe: bool,
    points: np.ndarray | None = None,
    point_colors: np.ndarray | None = None,
    point_px: float = 4.0,
) -> np.ndarray:
    """Draw a mesh and/or (P, 3) points (``point_px`` wide dots) from ``view``: (size, size, 3) uint8."""
    layers: list[_Layer] = []
    if geom is not None:
        layers.append(_mesh_layer(view, geom, wireframe))
    if points is not None and len(points):
        layers.append(_points_layer(view, points, point_colors, point_px))
    return _rasterize(view, layers)
