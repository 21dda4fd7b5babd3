"""The public render functions and the choice between the two backends.

:func:`render_mesh`, :func:`render_points`, :func:`render_mesh_with_points` and
:func:`turntable` validate their inputs, frame the camera, then draw with
pyrender (:mod:`lego.viz.pyrender_backend`) or matplotlib
(:mod:`lego.viz.matplotlib_backend`). ``backend="auto"`` picks pyrender when
the shared GL context (:mod:`lego.viz.gl`) is available and falls back to
matplotlib when it is not, or when GL fails at the first draw.
"""

from __future__ import annotations

import os
import warnings
from typing import Any, Callable

import numpy as np

from lego.viz.geometry import _prepare_mesh, _spheres, _wire_geom
from lego.viz.gl import gl_available, gl_context
from lego.viz.inputs import (
    ArrayLike,
    _check_point_size,
    _check_size,
    _points_and_colors,
)
from lego.viz.matplotlib_backend import _render_matplotlib
from lego.viz.pyrender_backend import _render_pyrender
from lego.viz.scene import _make_view, _world_radius
from lego.viz.texture import DEFAULT_COLOR, DEFAULT_POINT_COLOR

__all__ = ["render_mesh", "render_points", "render_mesh_with_points", "turntable"]

_BACKENDS = ("auto", "pyrender", "matplotlib")


def _check_backend(backend: str) -> str:
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    return backend


def _resolve_backend(backend: str) -> str:
    """``"pyrender"`` or ``"matplotlib"``; ``"auto"`` honours ``LEGO_VIZ_BACKEND``, then GL availability."""
    backend = _check_backend(backend)
    if backend == "auto":
        forced = os.environ.get("LEGO_VIZ_BACKEND", "").strip().lower()
        if forced in ("pyrender", "matplotlib"):
            return forced
        return "pyrender" if gl_available() else "matplotlib"
    return backend


def _render_gl_or_fallback(backend: str, gl: Callable[[], np.ndarray], mpl: Callable[[], np.ndarray]) -> np.ndarray:
    """Run the GL render; under ``backend="auto"`` fall back to matplotlib if it fails.

    Some drivers create a context fine and only fail at the first draw (shader
    compile, missing extension). Under "auto" that marks GL as unavailable for the
    rest of the process (so the failure is paid once) and warns; an explicit
    ``backend="pyrender"`` surfaces the error instead.
    """
    if backend != "auto":
        return gl()
    try:
        return gl()
    except Exception as exc:
        ctx = gl_context()
        if ctx.disable(f"render failed: {type(exc).__name__}: {exc}"):  # threads that raced past stay quiet
            warnings.warn(f"pyrender failed ({ctx.error}); using the matplotlib renderer", RuntimeWarning, stacklevel=3)
        return mpl()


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
    px = 4.0  # unused without points, so point_size is only checked with them
    if points is not None:
        p, cols = _points_and_colors(points, DEFAULT_POINT_COLOR if point_color is None else point_color)
        px = _check_point_size(point_size)
    view = _make_view(g.positions, size, azimuth, elevation, distance, fov, background)

    def mpl() -> np.ndarray:
        return _render_matplotlib(view, g, wireframe, p, cols, px)

    if be == "matplotlib":
        return mpl()
    wire = _wire_geom(verts, faces) if wireframe else None
    geoms = [g] if p is None else [g, _spheres(p, _world_radius(view, px), cols)]
    return _render_gl_or_fallback(backend, lambda: _render_pyrender(view, geoms, wire), mpl)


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

    def mpl() -> np.ndarray:
        return _render_matplotlib(view, None, False, p, cols, px)

    if be == "matplotlib":
        return mpl()
    return _render_gl_or_fallback(
        backend, lambda: _render_pyrender(view, [_spheres(p, _world_radius(view, px), cols)], None), mpl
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
