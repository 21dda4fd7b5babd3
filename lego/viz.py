"""Pictures of meshes and point clouds: shaded renders, checkerboards, wireframes, grids, GIFs.

Everything returns plain ``numpy.uint8`` images of shape ``(H, W, 3)`` so that the
notebooks can show, grid and save them without caring how they were made.

Two backends draw the same picture with the same camera:

* ``pyrender`` (OpenGL; headless through EGL, which ``lego/__init__`` selects when
  there is no display). Fast and smooth-shaded. One offscreen renderer is created
  on first use and reused (resized per call), because creating a GL context costs
  far more than a render.
* ``matplotlib``: a painter's-algorithm rasteriser (depth-sorted 2D polygons on an
  Agg canvas) with per-face Lambert shading. Slower and flatter, but it needs no GL,
  so ``backend="auto"`` falls back to it when no context can be created.

Conventions (FLAME): metres, y up, the face looks toward +z. The camera looks at
the bounding-box centre from the +z side; ``azimuth`` (degrees) swings it about
the y axis toward +x, ``elevation`` (degrees) raises it above the xz plane.

``pyrender`` is imported lazily inside functions so ``import lego.viz`` stays cheap.
"""

from __future__ import annotations

import atexit
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from lego.utils import atomic_path

if TYPE_CHECKING:  # pragma: no cover
    import matplotlib.axes
    import torch

    ArrayLike = np.ndarray | torch.Tensor | Sequence[Sequence[float]]
else:
    ArrayLike = Any

__all__ = [
    "render_mesh",
    "render_points",
    "render_mesh_with_points",
    "error_colormap",
    "image_grid",
    "turntable",
    "save_png",
    "save_gif",
    "show",
    "gl_available",
    "cylindrical_uv",
    "camera_pose",
    "vertex_normals",
]

DEFAULT_COLOR = (0.75, 0.72, 0.68)
DEFAULT_POINT_COLOR = (0.85, 0.12, 0.10)
_BACKENDS = ("auto", "pyrender", "matplotlib")

# Lights live in the camera frame (x right, y up, +z toward the viewer) so the face
# reads the same from every azimuth. The key comes from the upper left at a fairly
# oblique angle (relief: nose, brows, lips get soft gradients), a weaker fill from
# the right keeps that side out of black, and a faint frontal light plus a little
# ambient lift the crevices. Intensities are pyrender's (linear radiance); ambient
# is a fraction of the albedo.
_LIGHTS_CAM = (
    (np.array([-0.5, 0.7, 0.7]), 3.6),
    (np.array([0.9, 0.0, 0.5]), 1.0),
    (np.array([0.0, 0.0, 1.0]), 0.6),
)
_AMBIENT = 0.08
_ROUGHNESS = 0.75
# Checker tones, multiplied into the surface colour (sRGB-ish space).
_CHECK_LIGHT = 1.0
_CHECK_DARK = 0.22
_WIRE_COLOR = (0.06, 0.06, 0.07)

# --------------------------------------------------------------------------- helpers


def _to_numpy(x: Any, name: str) -> np.ndarray:
    """Torch tensor / sequence -> numpy array (no copy when already numpy)."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as exc:  # ragged lists etc.
        raise ValueError(f"{name}: cannot convert to an array ({exc})") from exc


def _check_verts(verts: Any, name: str = "verts") -> np.ndarray:
    v = _to_numpy(verts, name)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N >= 1, got {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise ValueError(f"{name} must be real numbers, got dtype {v.dtype}")
    v = v.astype(np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return v


def _check_faces(faces: Any, n_verts: int) -> np.ndarray:
    f = _to_numpy(faces, "faces")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {f.shape}")
    if np.issubdtype(f.dtype, np.floating):
        # Some loaders hand back float faces; accept them only when they are whole.
        if not np.isfinite(f).all() or not np.all(f == np.round(f)):
            raise ValueError("faces must be integer vertex indices")
    elif not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= n_verts:
        raise ValueError(f"faces index vertices outside [0, {n_verts}): range {f.min()}..{f.max()}")
    return f


def _rgb(color: Any, name: str) -> np.ndarray:
    """A single colour: (3,)/(4,) floats in [0, 1], uint8 triple, or a matplotlib name."""
    if isinstance(color, str):
        from matplotlib.colors import to_rgb

        try:
            return np.array(to_rgb(color), dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{name}: unknown colour {color!r}") from exc
    c = _to_numpy(color, name)
    if c.shape not in ((3,), (4,)):
        raise ValueError(f"{name} must be an RGB triple, got shape {c.shape}")
    if np.issubdtype(c.dtype, np.integer) and c.dtype != np.bool_ and c.max() > 1:
        c = c / 255.0
    c = c[:3].astype(np.float64)
    if not np.isfinite(c).all() or c.min() < 0 or c.max() > 1:
        raise ValueError(f"{name} must lie in [0, 1], got {c}")
    return c


def _colors(color: Any, n: int, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Return (base (3,), per-item (n,3) or None); all sRGB in [0, 1]."""
    if isinstance(color, str):
        return _rgb(color, name), None
    c = _to_numpy(color, name)
    if c.ndim == 1:
        return _rgb(c, name), None
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise ValueError(f"{name} must be an RGB triple or shape ({n}, 3), got {c.shape}")
    if np.issubdtype(c.dtype, np.integer) and c.dtype != np.bool_:
        c = c / 255.0
    c = c[:, :3].astype(np.float64)
    if not np.isfinite(c).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return np.ones(3), np.clip(c, 0.0, 1.0)


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    # pyrender gamma-encodes its output with a 2.2 power (not the sRGB curve), so
    # the inverse of that same power makes the displayed colour match the request.
    return np.power(np.clip(c, 0.0, 1.0), 2.2)


def _check_size(size: Any) -> int:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 8 or size > 8192:
        raise ValueError(f"size must be an int in [8, 8192], got {size!r}")
    return int(size)


def _check_backend(backend: str) -> str:
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    return backend


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (N, 3); isolated vertices get +z."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    fn = np.cross(v1 - v0, v2 - v0)  # length = 2 * area, so the sum is area weighted
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    bad = norm[:, 0] < 1e-20
    vn = vn / np.where(norm < 1e-20, 1.0, norm)
    vn[bad] = (0.0, 0.0, 1.0)
    return vn


def cylindrical_uv(verts: ArrayLike) -> np.ndarray:
    """Cylindrical UVs about the vertical (y) axis through the bounding-box centre.

    ``u = atan2(x - cx, z - cz) / 2pi + 1/2`` (so the seam sits at the back, -z) and
    ``v = (y - y_min) / (pi * (w_x + w_z) / 2)``, i.e. ``y`` measured in units of the
    approximate circumference, so one unit of ``u`` and of ``v`` span about the same
    arc length and checker squares come out square. Only the bounding box enters,
    so two topologies of the same surface get (nearly) the same pattern.

    Args:
        verts: (N, 3) positions, metres.

    Returns:
        (N, 2) float64; ``u`` in [0, 1], ``v`` >= 0.
    """
    v = _check_verts(verts)
    lo, hi = v.min(0), v.max(0)
    c = 0.5 * (lo + hi)
    u = np.arctan2(v[:, 0] - c[0], v[:, 2] - c[2]) / (2 * np.pi) + 0.5
    circ = np.pi * 0.5 * ((hi[0] - lo[0]) + (hi[2] - lo[2]))
    circ = circ if circ > 1e-12 else 1.0
    return np.stack([u, (v[:, 1] - lo[1]) / circ], axis=1)


def _split_seam(
    faces: np.ndarray, uv: np.ndarray, extra: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Unweld faces that straddle the u = 0/1 wrap so the texture does not run backwards.

    A face with corners at u = 0.98 and 0.02 would otherwise interpolate through the
    whole texture. Its low-u corners get duplicated vertices with u + 1; a REPEAT
    sampler maps those to the right texels. ``extra`` are per-vertex arrays
    (positions, normals, colours) duplicated alongside.
    """
    uf = uv[faces, 0]
    seam = (uf.max(1) - uf.min(1)) > 0.5
    if not seam.any():
        return faces, uv, extra
    faces = faces.copy()
    idx = faces[seam]
    low = uv[idx, 0] < 0.5
    src, inv = np.unique(idx[low], return_inverse=True)
    n = uv.shape[0]
    idx[low] = n + inv
    faces[seam] = idx
    uv_new = uv[src].copy()
    uv_new[:, 0] += 1.0
    uv = np.concatenate([uv, uv_new])
    extra = [np.concatenate([a, a[src]]) for a in extra]
    return faces, uv, extra


def _checker_texture(px: int = 32) -> np.ndarray:
    """A 2x2-square RGB tile, (2px, 2px, 3) uint8; tiled by a REPEAT sampler.

    Built from the same parity rule as the matplotlib path (light where
    ``floor(2u) + floor(2v)`` is even) so both backends agree. Row 0 is v = 1
    because pyrender flips the image on upload.
    """
    n = 2 * px
    uu = (np.arange(n) + 0.5) / n
    vv = 1.0 - (np.arange(n) + 0.5) / n
    par = (np.floor(2 * uu)[None, :] + np.floor(2 * vv)[:, None]) % 2
    tone = np.where(par == 0, _CHECK_LIGHT, _CHECK_DARK)
    return np.repeat((tone * 255).round().astype(np.uint8)[:, :, None], 3, axis=2)


@dataclass
class _Geom:
    """Triangles ready for either backend (seams already split)."""

    positions: np.ndarray  # (M, 3) float64, metres
    normals: np.ndarray  # (M, 3) unit
    faces: np.ndarray  # (K, 3) int64
    base: np.ndarray  # (3,) sRGB multiplier
    vcolors: np.ndarray | None  # (M, 3) sRGB or None
    uv: np.ndarray | None  # (M, 2) in checker-tile units (1 unit = 2x2 squares)
    two_sided: bool = True  # False for closed shapes whose insides are never seen


@dataclass
class _View:
    size: int
    pose: np.ndarray  # (4, 4) camera-to-world, OpenGL convention (looks along -z)
    fov: float  # radians, vertical (= horizontal: square images)
    znear: float
    zfar: float
    distance: float
    background: np.ndarray  # (3,) in [0, 1]


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def camera_pose(
    center: np.ndarray, distance: float, azimuth: float = 0.0, elevation: float = 0.0
) -> np.ndarray:
    """Camera-to-world (4, 4) pose looking at ``center`` from ``distance`` metres.

    At azimuth = elevation = 0 the camera sits on the +z side looking toward -z
    (at the face). Positive azimuth (degrees) moves it toward +x about the y axis;
    positive elevation (degrees) moves it up. Composing rotations (instead of a
    look-at) keeps it well defined at elevation = +-90.
    """
    rot = _rot_y(math.radians(azimuth)) @ _rot_x(-math.radians(elevation))
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = np.asarray(center, dtype=np.float64) + distance * rot[:, 2]
    return pose


def _make_view(
    points: np.ndarray,
    size: int,
    azimuth: float,
    elevation: float,
    distance: float | None,
    fov: float,
    background: Any,
) -> _View:
    for name, val in (("azimuth", azimuth), ("elevation", elevation), ("fov", fov)):
        if not np.isfinite(val):
            raise ValueError(f"{name} must be finite, got {val}")
    if not 1.0 <= fov <= 170.0:
        raise ValueError(f"fov must be in [1, 170] degrees, got {fov}")
    lo, hi = points.min(0), points.max(0)
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(points - center, axis=1).max())
    radius = max(radius, 1e-6)
    half = math.radians(fov) / 2
    if distance is None:
        # The bounding sphere (not the box) so the framing does not change with azimuth
        # and turntables do not breathe; 5% margin keeps silhouettes off the edge.
        distance = 1.05 * radius / math.sin(half)
    elif not np.isfinite(distance) or distance <= 0:
        raise ValueError(f"distance must be a positive number, got {distance}")
    distance = float(distance)
    # Tight clip planes keep depth precision high enough for the wireframe offset.
    znear = max(distance - 1.5 * radius, 0.01 * distance)
    zfar = distance + 1.5 * radius
    return _View(
        size=size,
        pose=camera_pose(center, distance, azimuth, elevation),
        fov=2 * half,
        znear=znear,
        zfar=zfar,
        distance=distance,
        background=_rgb(background, "background"),
    )


def _prepare_mesh(
    verts: Any,
    faces: Any,
    color: Any,
    checkerboard: bool,
    checker_squares: int,
    uv: Any,
) -> _Geom:
    v = _check_verts(verts)
    f = _check_faces(faces, v.shape[0])
    base, vcol = _colors(color, v.shape[0], "color")
    n = vertex_normals(v, f)
    tex_uv = None
    if checkerboard:
        if isinstance(checker_squares, bool) or int(checker_squares) != checker_squares or checker_squares < 1:
            raise ValueError(f"checker_squares must be a positive int, got {checker_squares!r}")
        if uv is None:
            tex_uv = cylindrical_uv(v)
            extra = [v, n] + ([vcol] if vcol is not None else [])
            f, tex_uv, extra = _split_seam(f, tex_uv, extra)
            v, n = extra[0], extra[1]
            vcol = extra[2] if vcol is not None else None
        else:
            tex_uv = _to_numpy(uv, "uv").astype(np.float64)
            if tex_uv.shape != (v.shape[0], 2):
                raise ValueError(f"uv must have shape ({v.shape[0]}, 2), got {tex_uv.shape}")
            if not np.isfinite(tex_uv).all():
                raise ValueError("uv contains NaN or infinite values")
        # One texture tile holds 2x2 squares; u in [0, 1] spans checker_squares.
        tex_uv = tex_uv * (checker_squares / 2.0)
    return _Geom(positions=v, normals=n, faces=f, base=base, vcolors=vcol, uv=tex_uv)


_SPHERE_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _unit_sphere(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    if subdiv not in _SPHERE_CACHE:
        import trimesh

        s = trimesh.creation.icosphere(subdivisions=subdiv, radius=1.0)
        _SPHERE_CACHE[subdiv] = (np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64))
    return _SPHERE_CACHE[subdiv]


def _spheres(points: np.ndarray, radius: float, colors: np.ndarray) -> _Geom:
    """Merge one small icosphere per point into a single vertex-coloured mesh.

    One merged primitive (instead of pyrender instancing) lets every point carry
    its own colour and costs a single draw call.
    """
    sv, sf = _unit_sphere(1 if len(points) <= 20000 else 0)
    p = len(points)
    pos = (points[:, None, :] + radius * sv[None]).reshape(-1, 3)
    nrm = np.broadcast_to(sv[None], (p, len(sv), 3)).reshape(-1, 3)
    fac = (sf[None] + (np.arange(p) * len(sv))[:, None, None]).reshape(-1, 3)
    col = np.repeat(colors, len(sv), axis=0)
    return _Geom(positions=pos, normals=nrm.copy(), faces=fac, base=np.ones(3), vcolors=col, uv=None, two_sided=False)


# --------------------------------------------------------------------------- GL state

_LOCK = threading.RLock()  # one GL context may only be current in one thread at a time
_renderer: Any = None  # the one pyrender.OffscreenRenderer, resized per call
_gl_error: str | None = None
_gl_pid: int | None = None


def _forked_reset() -> None:
    # GL state does not survive fork(). A child of a process that already made a
    # context must not use or free the parent's, and creating a fresh one there
    # hangs with Mesa llvmpipe (its worker threads are gone), so such a child
    # renders with matplotlib. Use the "spawn" start method to get GL in workers.
    global _gl_pid, _gl_error, _renderer
    if _gl_pid is not None and _gl_pid != os.getpid():
        if _renderer is not None:
            _gl_error = "this process was forked from one holding a GL context"
        _renderer = None
    _gl_pid = os.getpid()


def _release_current(r: Any) -> None:
    """Detach the EGL context from this thread so another thread can render.

    pyrender's EGL ``make_uncurrent`` is a no-op, and EGL refuses to make a context
    current in a second thread while the first still holds it (EGL_BAD_ACCESS).
    """
    dpy = getattr(getattr(r, "_platform", None), "_egl_display", None)
    if dpy is not None:
        from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

        eglMakeCurrent(dpy, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)


def _import_torch_compiler_first() -> None:
    """Import torch's compiler stack before the first GL context exists.

    With a torch build that ships triton, importing triton after a Mesa GL
    context was created segfaults the process, and ``torch.optim`` imports it
    lazily on its first step. Importing it here, before the context, is safe.
    """
    try:
        import torch._dynamo  # noqa: F401
    except Exception:  # a torch without the compiler stack has nothing to protect
        pass


def _get_renderer(size: int) -> Any:
    """The cached ``pyrender.OffscreenRenderer``, set to ``size`` px; RuntimeError if no GL.

    One renderer serves every size: its framebuffers are reallocated when the size
    changes (about a millisecond), whereas a context costs ~0.1-0.3 s to create.
    Several renderers would also be fragile: they share one EGL display, and
    deleting any of them calls ``eglTerminate``, which kills the others' contexts.
    """
    global _gl_error, _renderer
    with _LOCK:
        _forked_reset()
        if _gl_error is not None:
            raise RuntimeError(f"pyrender/OpenGL is not available: {_gl_error}")
        if _renderer is None:
            _import_torch_compiler_first()
            try:
                import pyrender

                r = pyrender.OffscreenRenderer(size, size)
                _release_current(r)
            except Exception as exc:  # ImportError, EGL/GLX errors, missing drivers...
                _gl_error = f"{type(exc).__name__}: {exc}".strip()
                raise RuntimeError(
                    f"pyrender/OpenGL is not available: {_gl_error}. "
                    "Use backend='matplotlib' (or 'auto') or install an EGL/OSMesa driver."
                ) from exc
            _renderer = r
        _renderer.viewport_width = size
        _renderer.viewport_height = size
        return _renderer


def _drop_renderer() -> None:
    global _renderer
    with _LOCK:
        r, _renderer = _renderer, None
        if r is not None and _gl_pid == os.getpid():
            try:
                r.delete()
            except Exception:  # a half-dead context (or one at exit) must not raise
                pass


# Freeing the context before interpreter teardown avoids EGL errors printed (or
# crashes) when the driver is unloaded with a context still alive.
atexit.register(_drop_renderer)


def gl_available() -> bool:
    """True when a pyrender offscreen renderer can be created (tried once, then cached)."""
    try:
        _get_renderer(256)
    except RuntimeError:
        return False
    return True


def _resolve_backend(backend: str) -> str:
    backend = _check_backend(backend)
    if backend == "auto":
        forced = os.environ.get("LEGO_VIZ_BACKEND", "").strip().lower()
        if forced in ("pyrender", "matplotlib"):
            return forced
        return "pyrender" if gl_available() else "matplotlib"
    return backend


# --------------------------------------------------------------------------- pyrender


def _light_pose(cam_pose: np.ndarray, to_light_cam: np.ndarray) -> np.ndarray:
    """World pose for a directional light shining from ``to_light_cam`` (camera frame)."""
    z = to_light_cam / np.linalg.norm(to_light_cam)
    a = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    local = np.eye(4)
    local[:3, :3] = np.stack([x, y, z], axis=1)  # pyrender lights shine along local -z
    return cam_pose @ local


def _pyrender_primitive(
    g: _Geom,
    wire: bool = False,
    offset: float = 0.0,
    cam_pos: np.ndarray | None = None,
    two_sided: bool = True,
    alpha: float = 1.0,
) -> Any:
    """A pyrender primitive for ``g``: shaded triangles, or its edges when ``wire``.

    Shaded meshes hold both windings with culling on (``two_sided``):
    pyrender's ``doubleSided`` only disables culling; its shader never flips the
    normal for back faces, so the inside of an open mesh would be lit from behind
    (black). A reversed copy with negated normals, culled normally, shows each side
    with the right normal and cannot z-fight with its twin.
    """
    import pyrender

    m = len(g.positions)
    if wire:
        # Unique edges as GL_LINES: half the line work of polygon-mode triangles
        # (each interior edge would be drawn twice) and no culling, so edges seen
        # from inside an open mesh show too. Vertices slide toward the camera by
        # ``offset`` metres: their screen position is unchanged, only their depth
        # shrinks, so they win the depth test against the surface they lie on
        # from either side.
        e = np.sort(np.concatenate([g.faces[:, [0, 1]], g.faces[:, [1, 2]], g.faces[:, [2, 0]]]), axis=1)
        e = np.unique(e, axis=0)
        to_cam = cam_pos[None] - g.positions
        to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
        mat = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=(*_srgb_to_linear(np.array(_WIRE_COLOR)), alpha),
            metallicFactor=0.0,
            roughnessFactor=1.0,
            alphaMode="BLEND" if alpha < 1.0 else "OPAQUE",
        )
        # No normals: pyrender then lights the lines as if they faced the camera,
        # so they come out the same dark tone everywhere.
        return pyrender.Primitive(
            positions=(g.positions + offset * to_cam).astype(np.float32),
            indices=e.astype(np.uint32),
            material=mat,
            mode=pyrender.GLTF.LINES,
        )
    if two_sided:
        pos = np.concatenate([g.positions, g.positions])
        nrm = np.concatenate([g.normals, -g.normals])
        idx = np.concatenate([g.faces, g.faces[:, ::-1] + m])
    else:
        pos, nrm, idx = g.positions, g.normals, g.faces
    tex = None
    if g.uv is not None:
        tex = pyrender.Texture(
            source=_checker_texture(),
            source_channels="RGB",
            sampler=pyrender.Sampler(wrapS=pyrender.GLTF.REPEAT, wrapT=pyrender.GLTF.REPEAT),
        )
    mat = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=(*_srgb_to_linear(g.base), 1.0),
        baseColorTexture=tex,
        metallicFactor=0.0,
        roughnessFactor=_ROUGHNESS,
    )
    reps = 2 if two_sided else 1
    col = None
    if g.vcolors is not None:
        col = np.tile(_srgb_to_linear(g.vcolors), (reps, 1)).astype(np.float32)
    uv = None if g.uv is None else np.tile(g.uv, (reps, 1)).astype(np.float32)
    return pyrender.Primitive(
        positions=pos.astype(np.float32),
        normals=nrm.astype(np.float32),
        texcoord_0=uv,
        color_0=col,
        indices=idx.astype(np.uint32),
        material=mat,
    )


def _wire_alpha(view: _View, positions: np.ndarray, faces: np.ndarray) -> float:
    """Line opacity from how far apart edges land on screen.

    Dense meshes (a Loop-subdivided head at 256 px has edges ~1 px apart) would
    otherwise turn solid black; fading their lines keeps the surface (and its
    checker) readable while the density still shows which topology it is.
    Edges 10+ px long get fully opaque lines, shorter ones proportionally less,
    down to 20% (edges of 2 px or less).
    """
    e = np.linalg.norm(positions[faces[:, 1]] - positions[faces[:, 0]], axis=1)
    px = float(np.median(e)) / (2 * view.distance * math.tan(view.fov / 2)) * view.size
    return float(np.clip(px / 10.0, 0.2, 1.0))


def _wire_offset(view: _View) -> float:
    # Pull the lines toward the camera by 0.2% of its distance: enough to beat the
    # depth of the surface they lie on except at grazing angles, far too little to
    # let edges on the far side show through (about 1 mm for a head at 0.6 m).
    return 2e-3 * view.distance


def _render_pyrender(view: _View, geoms: list[_Geom], wire: _Geom | None, wire_offset: float) -> np.ndarray:
    _get_renderer(view.size)  # first, so a missing GL is a RuntimeError, not an ImportError
    import pyrender

    scene = pyrender.Scene(
        bg_color=(*view.background.astype(np.float64), 1.0),  # floats: ints would be /255
        ambient_light=(_AMBIENT, _AMBIENT, _AMBIENT),
    )
    for g in geoms:
        scene.add(pyrender.Mesh([_pyrender_primitive(g, two_sided=g.two_sided)]))
    if wire is not None:
        prim = _pyrender_primitive(
            wire,
            wire=True,
            offset=wire_offset,
            cam_pos=view.pose[:3, 3],
            alpha=_wire_alpha(view, wire.positions, wire.faces),
        )
        scene.add(pyrender.Mesh([prim]))
    cam = pyrender.PerspectiveCamera(yfov=view.fov, znear=view.znear, zfar=view.zfar, aspectRatio=1.0)
    scene.add(cam, pose=view.pose)
    for direction, intensity in _LIGHTS_CAM:
        scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=intensity),
                  pose=_light_pose(view.pose, direction))
    # Held across lookup and render so another thread cannot evict (delete) the
    # renderer in between, and a context is current in one thread at a time.
    with _LOCK:
        r = _get_renderer(view.size)
        try:
            color, _ = r.render(scene)
        finally:
            _release_current(r)
    return np.ascontiguousarray(color[:, :, :3], dtype=np.uint8)


# --------------------------------------------------------------------------- matplotlib


def _project(view: _View, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World (K, 3) -> pixel (K, 2) (x right, y down) and camera-space z (negative ahead)."""
    rot, pos = view.pose[:3, :3], view.pose[:3, 3]
    cam = (pts - pos) @ rot
    f = 1.0 / math.tan(view.fov / 2)
    zc = np.minimum(cam[:, 2], -1e-9)
    x = f * cam[:, 0] / -zc
    y = f * cam[:, 1] / -zc
    s = view.size
    return np.stack([(x + 1) * 0.5 * s, (1 - y) * 0.5 * s], axis=1), cam[:, 2]


def _lambert(normals_cam: np.ndarray) -> np.ndarray:
    """Per-row diffuse factor (linear) for unit normals in the camera frame."""
    shade = np.full(len(normals_cam), _AMBIENT)
    for direction, intensity in _LIGHTS_CAM:
        d = direction / np.linalg.norm(direction)
        # pyrender's diffuse term is (1 - 0.04) * albedo / pi * intensity * n.l
        shade += 0.96 * intensity / math.pi * np.clip(normals_cam @ d, 0.0, None)
    return shade


def _mpl_face_colors(view: _View, g: _Geom, p_cam: np.ndarray) -> np.ndarray:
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
        par = (np.floor(2 * uvc[:, 0]) + np.floor(2 * uvc[:, 1])) % 2
        albedo = albedo * np.where(par == 0, _CHECK_LIGHT, _CHECK_DARK)[:, None]
    lin = _srgb_to_linear(albedo) * shade[:, None]
    return np.clip(lin, 0, 1) ** (1 / 2.2)


def _render_matplotlib(
    view: _View,
    geom: _Geom | None,
    wireframe: bool,
    points: np.ndarray | None = None,
    point_colors: np.ndarray | None = None,
    point_px: float = 4.0,
) -> np.ndarray:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure

    s = view.size
    polys: list[np.ndarray] = []
    depth: list[np.ndarray] = []
    fcol: list[np.ndarray] = []
    ecol: list[np.ndarray] = []
    lw: list[np.ndarray] = []
    px_to_pt = 72.0 / s  # the figure is 1 inch at dpi = size
    if geom is not None:
        pix, zc = _project(view, geom.positions)
        rot, pos = view.pose[:3, :3], view.pose[:3, 3]
        cols = _mpl_face_colors(view, geom, (geom.positions - pos) @ rot)
        fz = zc[geom.faces]
        keep = (fz < -view.znear * 0.5).all(1)  # drop faces crossing behind the camera
        polys.append(pix[geom.faces][keep])
        depth.append(fz.mean(1)[keep])
        fcol.append(cols[keep])
        if wireframe:
            a = _wire_alpha(view, geom.positions, geom.faces)
            ecol.append(a * np.array(_WIRE_COLOR) + (1 - a) * cols[keep])
            lw.append(np.full(int(keep.sum()), 0.6 * px_to_pt))
        else:
            # Edges in the face colour hide the hairline cracks Agg leaves between
            # abutting antialiased triangles.
            ecol.append(cols[keep])
            lw.append(np.full(int(keep.sum()), 1.0 * px_to_pt))
    if points is not None and len(points):
        pix, zc = _project(view, points)
        keep = zc < -view.znear * 0.5
        k = np.linspace(0, 2 * np.pi, 9)[:-1]
        ring = np.stack([np.cos(k), np.sin(k)], 1) * (point_px / 2)
        polys.append(pix[keep][:, None, :] + ring[None])
        # Points sit on the surface: pull them slightly toward the camera so they
        # sort after (in front of) the face they lie on.
        bias = 0.01 * (view.zfar - view.znear)
        depth.append(zc[keep] + bias)
        pc = np.asarray(point_colors)[keep]
        fcol.append(pc)
        ecol.append(pc * 0.55)
        lw.append(np.full(int(keep.sum()), 0.5 * px_to_pt))

    fig = Figure(figsize=(1, 1), dpi=s, facecolor=view.background)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, s)
    ax.set_ylim(s, 0)
    ax.set_axis_off()
    ax.set_facecolor(view.background)
    if polys:
        order_depth = np.concatenate(depth)
        order = np.argsort(order_depth, kind="stable")  # most negative z = farthest first
        all_polys = [p for group in polys for p in group]
        coll = PolyCollection(
            [all_polys[i] for i in order],
            facecolors=np.concatenate(fcol)[order],
            edgecolors=np.concatenate(ecol)[order],
            linewidths=np.concatenate(lw)[order],
            antialiaseds=True,
        )
        ax.add_collection(coll)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[:, :, :3]
    if img.shape[:2] != (s, s):  # dpi rounding on exotic sizes
        from PIL import Image

        img = np.asarray(Image.fromarray(np.ascontiguousarray(img)).resize((s, s)))
    return np.ascontiguousarray(img, dtype=np.uint8)


def _wire_geom(verts: Any, faces: Any) -> _Geom:
    v = _check_verts(verts)
    f = _check_faces(faces, v.shape[0])
    return _Geom(v, vertex_normals(v, f), f, np.ones(3), None, None)


def _render_gl_or_fallback(backend: str, gl: Any, mpl: Any) -> np.ndarray:
    """Run the GL render; under ``backend="auto"`` fall back to matplotlib if it fails.

    Some drivers create a context fine and only fail at the first draw (shader
    compile, missing extension). Under "auto" that marks GL as unavailable for the
    rest of the process (so the failure is paid once) and warns; an explicit
    ``backend="pyrender"`` surfaces the error instead.
    """
    global _gl_error
    if backend != "auto":
        return gl()
    try:
        return gl()
    except Exception as exc:
        import warnings

        with _LOCK:
            first = _gl_error is None
            if first:
                _gl_error = f"render failed: {type(exc).__name__}: {exc}"
                _drop_renderer()
        if first:  # threads that raced past the check stay quiet
            warnings.warn(f"pyrender failed ({_gl_error}); using the matplotlib renderer", RuntimeWarning, stacklevel=3)
        return mpl()


# --------------------------------------------------------------------------- public API


def render_mesh(
    verts: ArrayLike,
    faces: ArrayLike,
    *,
    size: int = 256,
    azimuth: float = 0.0,
    elevation: float = 0.0,
    distance: float | None = None,
    fov: float = 30.0,
    color: Any = DEFAULT_COLOR,
    checkerboard: bool = False,
    checker_squares: int = 16,
    uv: ArrayLike | None = None,
    wireframe: bool = False,
    backend: str = "auto",
    background: Any = (1.0, 1.0, 1.0),
    points: ArrayLike | None = None,
    point_color: Any = None,
    point_size: float = 4.0,
) -> np.ndarray:
    """Render a shaded triangle mesh to an RGB image.

    Args:
        verts: (N, 3) float positions in metres (numpy or torch; FLAME axes).
        faces: (F, 3) int vertex indices. Open meshes are fine: both sides render,
            each lit with its own normal.
        size: image side in pixels (square).
        azimuth: degrees about +y; 0 looks at the face from +z, 90 from +x.
        elevation: degrees; positive raises the camera (looks down).
        distance: camera distance from the bbox centre in metres; ``None`` fits the
            bounding sphere into the field of view (stable across azimuths).
        fov: vertical field of view in degrees.
        color: one sRGB colour (3,) in [0, 1] (or a matplotlib name), or (N, 3)
            per-vertex colours in [0, 1] (uint8 is divided by 255).
        checkerboard: texture the surface with a checker pattern (as in the LeGO
            topology figure). Without ``uv``, cylindrical UVs about y
            (:func:`cylindrical_uv`) keep it stable across topologies.
        checker_squares: squares around the circumference (cylindrical UVs) or per
            unit of ``uv``; use an even number for a clean wrap at the back seam.
        uv: optional (N, 2) texture coordinates for the checker.
        wireframe: overlay the mesh edges as dark lines. Lines fade (down to 20%
            opacity) when edges are under ~10 px on screen, so dense meshes
            (Loop subdivision) do not turn solid black.
        backend: ``"auto"`` (pyrender, else matplotlib), ``"pyrender"`` (raise
            RuntimeError without GL) or ``"matplotlib"``. ``LEGO_VIZ_BACKEND`` in the
            environment overrides ``"auto"``.
        background: sRGB background colour in [0, 1].
        points: optional (P, 3) positions in metres drawn as small spheres on the
            mesh (hidden where the surface hides them); the camera frames the mesh alone.
        point_color: one sRGB colour or (P, 3) per-point colours in [0, 1].
        point_size: dot diameter in pixels at the look-at distance.

    Returns:
        (size, size, 3) uint8 image.

    Raises:
        ValueError: malformed or non-finite inputs.
        RuntimeError: ``backend="pyrender"`` and no GL context can be created.
    """
    size = _check_size(size)
    be = _resolve_backend(backend)
    g = _prepare_mesh(verts, faces, color, checkerboard, checker_squares, uv)
    p = cols = None
    if points is not None:
        p, cols = _points_and_colors(points, DEFAULT_POINT_COLOR if point_color is None else point_color)
        px = _check_point_size(point_size)
    view = _make_view(g.positions, size, azimuth, elevation, distance, fov, background)
    if be == "matplotlib":
        return _render_matplotlib(view, g, wireframe, p, cols, px) if p is not None else _render_matplotlib(view, g, wireframe)
    # The unsplit mesh for the lines: seam duplicates would only double edges.
    wire = _wire_geom(verts, faces) if wireframe else None
    geoms = [g] if p is None else [g, _spheres(p, _world_radius(view, px), cols)]
    return _render_gl_or_fallback(
        backend,
        lambda: _render_pyrender(view, geoms, wire, _wire_offset(view)),
        lambda: (_render_matplotlib(view, g, wireframe, p, cols, px) if p is not None
                 else _render_matplotlib(view, g, wireframe)),
    )


def _points_and_colors(points: Any, color: Any, name: str = "points") -> tuple[np.ndarray, np.ndarray]:
    p = _check_verts(points, name)
    base, per = _colors(color, len(p), "point_color" if name == "points" else "color")
    cols = per if per is not None else np.broadcast_to(base, (len(p), 3)).copy()
    return p, cols


def _check_point_size(point_size: float) -> float:
    if not np.isfinite(point_size) or point_size <= 0:
        raise ValueError(f"point_size must be a positive number of pixels, got {point_size}")
    return float(point_size)


def _world_radius(view: _View, point_px: float) -> float:
    # Radius that spans point_px pixels (diameter) at the look-at distance.
    return 0.5 * point_px * 2 * view.distance * math.tan(view.fov / 2) / view.size


def render_points(
    points: ArrayLike,
    *,
    size: int = 256,
    azimuth: float = 0.0,
    elevation: float = 0.0,
    distance: float | None = None,
    fov: float = 30.0,
    color: Any = DEFAULT_POINT_COLOR,
    point_size: float = 4.0,
    backend: str = "auto",
    background: Any = (1.0, 1.0, 1.0),
) -> np.ndarray:
    """Render a point cloud (e.g. surface samples) as small shaded spheres.

    Args:
        points: (P, 3) positions in metres.
        color: one sRGB colour or (P, 3) per-point colours in [0, 1].
        point_size: dot diameter in pixels at the look-at distance.
        Other arguments as in :func:`render_mesh`; the camera frames the points'
        bounding sphere.

    Returns:
        (size, size, 3) uint8 image.
    """
    size = _check_size(size)
    be = _resolve_backend(backend)
    p, cols = _points_and_colors(points, color)
    px = _check_point_size(point_size)
    view = _make_view(p, size, azimuth, elevation, distance, fov, background)
    if be == "matplotlib":
        return _render_matplotlib(view, None, False, p, cols, px)
    return _render_gl_or_fallback(
        backend,
        lambda: _render_pyrender(view, [_spheres(p, _world_radius(view, px), cols)], None, 0.0),
        lambda: _render_matplotlib(view, None, False, p, cols, px),
    )


def render_mesh_with_points(
    verts: ArrayLike,
    faces: ArrayLike,
    points: ArrayLike,
    point_color: Any = DEFAULT_POINT_COLOR,
    **render_kwargs: Any,
) -> np.ndarray:
    """A shaded mesh with sample points on it (e.g. SIMS vs vertex sampling).

    Same as ``render_mesh(verts, faces, points=points, point_color=point_color, ...)``;
    ``render_kwargs`` are :func:`render_mesh`'s keyword options, ``point_size`` included.

    Returns:
        (size, size, 3) uint8 image.
    """
    return render_mesh(verts, faces, points=points, point_color=point_color, **render_kwargs)


def turntable(verts: ArrayLike, faces: ArrayLike, n_frames: int = 12, **render_kwargs: Any) -> list[np.ndarray]:
    """Render ``n_frames`` views sweeping the azimuth through a full turn.

    Azimuths are ``azimuth0 + 360 * k / n_frames`` (the last frame stops one step
    short of 360 so a looping GIF does not stutter); ``azimuth0`` is
    ``render_kwargs.get("azimuth", 0)``. The auto distance is rotation invariant, so
    the framing stays fixed.

    Returns:
        list of (size, size, 3) uint8 images.
    """
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise ValueError(f"n_frames must be a positive int, got {n_frames!r}")
    start = float(render_kwargs.pop("azimuth", 0.0))
    return [
        render_mesh(verts, faces, azimuth=start + 360.0 * k / n_frames, **render_kwargs)
        for k in range(int(n_frames))
    ]


def error_colormap(
    values: ArrayLike, vmax: float | None = None, cmap: str = "magma", vmin: float = 0.0
) -> np.ndarray:
    """Map per-vertex errors to colours for :func:`render_mesh` (``color=``).

    Args:
        values: (N,) errors (e.g. metres). Non-finite entries are shown grey.
        vmax: value mapped to the top of the colormap; ``None`` uses the largest
            finite value. Values are clipped to ``[vmin, vmax]``.
        cmap: matplotlib colormap name.
        vmin: value mapped to the bottom (default 0: errors are non-negative).

    Returns:
        (N, 3) float64 sRGB colours in [0, 1].
    """
    import matplotlib

    x = _to_numpy(values, "values")
    if x.ndim != 1:
        raise ValueError(f"values must have shape (N,), got {x.shape}")
    x = x.astype(np.float64)
    finite = np.isfinite(x)
    if vmax is None:
        vmax = float(x[finite].max()) if finite.any() else 1.0
    if not np.isfinite(vmax) or not np.isfinite(vmin):
        raise ValueError("vmin and vmax must be finite")
    span = vmax - vmin if vmax > vmin else 1.0
    t = np.clip((np.where(finite, x, vmin) - vmin) / span, 0.0, 1.0)
    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError as exc:
        raise ValueError(f"unknown colormap {cmap!r}") from exc
    out = np.asarray(cm(t))[:, :3].astype(np.float64)
    out[~finite] = 0.5
    return out


def _as_image(image: Any, name: str = "image") -> np.ndarray:
    """Validate an image; return uint8 (H, W), (H, W, 3) or (H, W, 4).

    Floats must lie in [0, 1] and are scaled to 0..255; (H, W, 1) is squeezed.
    """
    a = _to_numpy(image, name)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise ValueError(f"{name} must have shape (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name} is empty: shape {a.shape}")
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.bool_:
        return (a.astype(np.uint8) * 255)
    if np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} contains NaN or infinite values")
        if a.min() < 0 or a.max() > 1:
            raise ValueError(f"float {name} must lie in [0, 1], got [{a.min():.3g}, {a.max():.3g}]")
        return (a * 255.0 + 0.5).astype(np.uint8)
    if np.issubdtype(a.dtype, np.integer):
        if a.min() < 0 or a.max() > 255:
            raise ValueError(f"integer {name} must lie in [0, 255]")
        return a.astype(np.uint8)
    raise ValueError(f"{name} has unsupported dtype {a.dtype}")


def _to_rgb(a: np.ndarray) -> np.ndarray:
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    if a.shape[2] == 4:
        # Composite on white: transparent pixels should look like empty grid space.
        alpha = a[:, :, 3:4].astype(np.float64) / 255.0
        return (a[:, :, :3] * alpha + 255.0 * (1 - alpha) + 0.5).astype(np.uint8)
    return a


def image_grid(
    images: Sequence[ArrayLike],
    ncols: int | None = None,
    labels: Sequence[str] | None = None,
    pad: int = 4,
    background: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Tile images into one RGB image, optionally with a text label above each tile.

    Cells are the size of the largest image (tiles are centred in their cell).
    With ``h, w`` the cell size, ``L`` the label strip height (0 without labels)
    and ``R = ceil(n / ncols)`` rows, the result is
    ``(R * (L + h) + (R + 1) * pad, ncols * w + (ncols + 1) * pad, 3)``.

    Args:
        images: list of (H, W), (H, W, 3) or (H, W, 4) images (uint8, or float in [0, 1]).
        ncols: tiles per row; ``None`` puts all in one row.
        labels: one string per image (PIL's default font), or ``None``.
        pad: pixels between tiles and around the border.
        background: RGB uint8 fill.

    Returns:
        (H_grid, W_grid, 3) uint8.
    """
    if len(images) == 0:
        raise ValueError("image_grid needs at least one image")
    imgs = [_to_rgb(_as_image(im, f"images[{i}]")) for i, im in enumerate(images)]
    n = len(imgs)
    ncols = n if ncols is None else ncols
    if isinstance(ncols, bool) or not isinstance(ncols, (int, np.integer)) or ncols < 1:
        raise ValueError(f"ncols must be a positive int, got {ncols!r}")
    ncols = min(int(ncols), n)
    if isinstance(pad, bool) or not isinstance(pad, (int, np.integer)) or pad < 0:
        raise ValueError(f"pad must be a non-negative int, got {pad!r}")
    if labels is not None and len(labels) != n:
        raise ValueError(f"got {len(labels)} labels for {n} images")
    nrows = -(-n // ncols)
    h = max(im.shape[0] for im in imgs)
    w = max(im.shape[1] for im in imgs)

    font = None
    lh = 0
    if labels is not None:
        from PIL import Image, ImageDraw, ImageFont

        font = ImageFont.load_default()
        probe = ImageDraw.Draw(Image.new("RGB", (8, 8)))
        box = probe.textbbox((0, 0), "Ag|", font=font)
        lh = int(box[3] - box[1]) + 6

    H = nrows * (lh + h) + (nrows + 1) * pad
    W = ncols * w + (ncols + 1) * pad
    grid = np.empty((H, W, 3), dtype=np.uint8)
    grid[:] = np.asarray(background, dtype=np.uint8)
    for i, im in enumerate(imgs):
        r, c = divmod(i, ncols)
        y0 = pad + r * (lh + h + pad) + lh + (h - im.shape[0]) // 2
        x0 = pad + c * (w + pad) + (w - im.shape[1]) // 2
        grid[y0 : y0 + im.shape[0], x0 : x0 + im.shape[1]] = im

    if labels is not None:
        from PIL import Image, ImageDraw

        pil = Image.fromarray(grid)
        draw = ImageDraw.Draw(pil)
        for i, text in enumerate(labels):
            r, c = divmod(i, ncols)
            text = str(text)
            # Shorten labels that would spill into the neighbouring cell.
            while text and draw.textlength(text, font=font) > w:
                text = text[:-2] + "…" if len(text) > 1 else ""
            tw = draw.textlength(text, font=font)
            x = pad + c * (w + pad) + (w - tw) / 2
            y = pad + r * (lh + h + pad) + 2
            draw.text((x, y), text, fill=(20, 20, 20), font=font)
        grid = np.asarray(pil).copy()
    return grid


def save_png(path: str | os.PathLike, image: ArrayLike) -> Path:
    """Write ``image`` ((H, W), (H, W, 3) or (H, W, 4); uint8 or float in [0, 1]) as PNG.

    The image is validated before anything touches the disk, and the file is
    written to a temporary name and moved into place, so a failure never leaves
    a partial or empty file behind.

    Returns:
        the destination path.
    """
    from PIL import Image

    a = _as_image(image)
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(a)).save(tmp, format="PNG")
    return path


def save_gif(path: str | os.PathLike, frames: Sequence[ArrayLike], fps: float = 8) -> Path:
    """Write ``frames`` (same-shape images) as a looping GIF at ``fps`` frames/second.

    Validated first, written atomically (see :func:`save_png`). Note that PIL
    merges consecutive identical frames (adding up their durations), so a GIF of
    a symmetric object may hold fewer frames than given.

    Returns:
        the destination path.
    """
    from PIL import Image

    if len(frames) == 0:
        raise ValueError("save_gif needs at least one frame")
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    arrs = [_to_rgb(_as_image(f, f"frames[{i}]")) for i, f in enumerate(frames)]
    if any(a.shape != arrs[0].shape for a in arrs):
        raise ValueError(f"all frames must have the same shape, got {sorted({a.shape for a in arrs})}")
    pils = [Image.fromarray(np.ascontiguousarray(a)) for a in arrs]
    path = Path(path)
    with atomic_path(path) as tmp:
        pils[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=pils[1:],
            duration=max(int(round(1000.0 / fps)), 10),
            loop=0,
        )
    return path


def show(image: ArrayLike, ax: matplotlib.axes.Axes | None = None, title: str | None = None) -> matplotlib.axes.Axes:
    """Show an image in a notebook (imshow, no axes); returns the Axes.

    A new figure sized to the image's pixels (at 100 dpi, capped at 8 inches) is
    created when ``ax`` is None.
    """
    import matplotlib.pyplot as plt

    a = _as_image(image)
    if ax is None:
        h, w = a.shape[:2]
        scale = min(1.0, 8.0 / (max(h, w) / 100.0))
        _, ax = plt.subplots(figsize=(w / 100.0 * scale, h / 100.0 * scale))
    ax.imshow(a, cmap="gray" if a.ndim == 2 else None, vmin=0, vmax=255, interpolation="antialiased")
    ax.set_axis_off()
    if title is not None:
        ax.set_title(title)
    return ax
