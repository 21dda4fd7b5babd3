"""Pictures of meshes and point clouds: shaded renders, checkerboards, wireframes, grids, GIFs.

Everything returns plain ``numpy.uint8`` images of shape ``(H, W, 3)`` so that the
notebooks can show, grid and save them without caring how they were made.

Two backends draw the same picture with the same camera and lights:

* ``pyrender`` (OpenGL; headless through EGL, which ``lego/__init__`` selects when
  there is no display). Fast and smooth-shaded. It renders on the process's one
  offscreen context, :func:`gl_context`, created on first use and reused (resized
  per call), because creating a GL context costs far more than a render.
* ``matplotlib``: a painter's-algorithm rasteriser (depth-sorted 2D polygons on an
  Agg canvas) with per-face Lambert shading. Slower and flatter, but it needs no GL,
  so ``backend="auto"`` falls back to it when no context can be created.

Conventions (FLAME): metres, y up, the face looks toward +z. The camera looks at
the bounding-box centre from the +z side; ``azimuth`` (degrees) swings it about
the y axis toward +x, ``elevation`` (degrees) raises it above the xz plane.

Layout (each module says what it owns):

=========================  ==========================================================
``draw``                   render_mesh, render_points, render_mesh_with_points,
                           turntable; backend choice and the GL -> matplotlib fallback
``gl``                     OffscreenGL, gl_context, gl_available: the one GL context
``pyrender_backend``       scenes, primitives, lights for pyrender
``matplotlib_backend``     the no-GL rasteriser
``scene``                  camera_pose, framing, lights shared by both backends
``geometry``               meshes / points -> triangles to draw, vertex normals
``texture``                default colours, sRGB, cylindrical_uv, the checker
``images``                 image_grid, save_png, save_gif, show, error_colormap
``inputs``                 argument checks
=========================  ==========================================================

``vertex_normals`` here is :func:`lego.mesh.vertex_normals` (torch in and out),
loaded on first access so ``import lego.viz`` stays cheap; pyrender is imported
lazily for the same reason.
"""

from __future__ import annotations

from lego.viz.draw import render_mesh, render_mesh_with_points, render_points, turntable
from lego.viz.gl import OffscreenGL, gl_available, gl_context
from lego.viz.images import error_colormap, image_grid, save_gif, save_png, show
from lego.viz.inputs import ArrayLike  # noqa: F401  (importable as before; not in __all__)
from lego.viz.scene import camera_pose
from lego.viz.texture import DEFAULT_COLOR, DEFAULT_POINT_COLOR, cylindrical_uv  # noqa: F401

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
    "gl_context",
    "OffscreenGL",
    "cylindrical_uv",
    "camera_pose",
]
