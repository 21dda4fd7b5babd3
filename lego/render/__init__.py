"""Differentiable mesh rendering in pure PyTorch, and the hierarchical camera rig.

The renderer is a small nvdiffrast-style rasterizer that runs on any torch
device (CPU or CUDA) without a compiled extension. Like nvdiffrast it is a set
of composable ops, with :func:`render` as the convenience on top:

=================  ==========================================================
module             owns
=================  ==========================================================
``cameras``        :class:`Cameras`, :func:`look_at`, :func:`project`; the
                   world / camera / screen conventions
``raster``         :func:`rasterize`: visibility (covered-pixel enumeration,
                   ``scatter_reduce`` z-buffer, hierarchical-z culling of
                   hidden back faces, :class:`RasterSettings`) giving
                   :class:`Fragments`; not differentiable
``interpolate``    per-face affine tables and their autograd functions;
                   :func:`interpolate` of any per-vertex attribute
``shade``          :class:`Light`, Lambert + ambient shading, compositing
``silhouette``     soft edges (silhouette gradients) and the
                   :class:`MeshTopology` (face adjacency) they need
``pipeline``       :func:`render` and :class:`RenderOutput`
``rig``            :class:`HierarchicalRig`, :class:`RigView`, :class:`RigJitter`
=================  ==========================================================

A typical step renders every (mesh, view) pair in one batched rasterization::

    rig = HierarchicalRig.default(model)
    images = rig.render(verts, faces, generator)          # (B, V, H, W, 3)

    # or by hand, keeping the topology across calls:
    topo = MeshTopology(faces)
    out = render(verts, faces, cams, topology=topo)
    frags = rasterize(verts, faces, cams)                  # visibility only
    uv = interpolate(per_vertex_uv, out.fragments)         # (B, V, H, W, 2)
"""

from __future__ import annotations

from .cameras import Cameras, look_at, project
from .interpolate import interpolate
from .pipeline import RenderOutput, render
from .raster import Fragments, RasterSettings, rasterize
from .rig import HierarchicalRig, RigJitter, RigView
from .shade import DEFAULT_ALBEDO, DEFAULT_BACKGROUND, Light
from .silhouette import MeshTopology

__all__ = [
    "Cameras",
    "Light",
    "RenderOutput",
    "RigJitter",
    "RigView",
    "HierarchicalRig",
    "look_at",
    "project",
    "render",
    "DEFAULT_ALBEDO",
    "DEFAULT_BACKGROUND",
    # composable pieces of render()
    "Fragments",
    "MeshTopology",
    "RasterSettings",
    "interpolate",
    "rasterize",
]
