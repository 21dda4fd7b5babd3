"""The OpenGL backend: ``_Geom`` s, a ``_View`` and the shared lights -> a pyrender scene -> pixels.

Fast and smooth-shaded. Renders on the one shared context of
:mod:`lego.viz.gl`; everything here is private, reached through
:func:`lego.viz.render_mesh` and friends.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lego.viz.geometry import _Geom
from lego.viz.gl import gl_context
from lego.viz.scene import _AMBIENT, _LIGHTS_CAM, _ROUGHNESS, _View, _wire_alpha
from lego.viz.texture import _WIRE_COLOR, _checker_texture, _srgb_to_linear


def _light_pose(cam_pose: np.ndarray, to_light_cam: np.ndarray) -> np.ndarray:
    """World (4, 4) pose for a directional light shining from ``to_light_cam`` (camera frame, (3,))."""
    z = to_light_cam / np.linalg.norm(to_light_cam)
    a = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    local = np.eye(4)
    local[:3, :3] = np.stack([x, y, z], axis=1)  # pyrender lights shine along local -z
    return cam_pose @ local


def _surface_primitive(g: _Geom) -> Any:
    """A shaded pyrender primitive for ``g`` (vertex colours, checker texture when it has UVs).

    Shaded meshes hold both windings with culling on (``g.two_sided``):
    pyrender's ``doubleSided`` only disables culling; its shader never flips the
    normal for back faces, so the inside of an open mesh would be lit from behind
    (black). A reversed copy with negated normals, culled normally, shows each side
    with the right normal and cannot z-fight with its twin.
    """
    import pyrender

    m = len(g.positions)
    if g.two_sided:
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
    reps = 2 if g.two_sided else 1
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


def _wire_primitive(g: _Geom, offset: float, cam_pos: np.ndarray, alpha: float) -> Any:
    """``g`` 's unique edges as dark GL_LINES, pulled ``offset`` metres toward ``cam_pos`` ((3,)).

    Unique edges as lines: half the line work of polygon-mode triangles (each
    interior edge would be drawn twice) and no culling, so edges seen from inside
    an open mesh show too. Sliding vertices toward the camera leaves their screen
    position unchanged and only shrinks their depth, so they win the depth test
    against the surface they lie on from either side.
    """
    import pyrender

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


def _wire_offset(view: _View) -> float:
    # Pull the lines toward the camera by 0.2% of its distance: enough to beat the
    # depth of the surface they lie on except at grazing angles, far too little to
    # let edges on the far side show through (about 1 mm for a head at 0.6 m).
    return 2e-3 * view.distance


def _render_pyrender(view: _View, geoms: list[_Geom], wire: _Geom | None) -> np.ndarray:
    """Draw ``geoms`` (and ``wire`` 's edges on top) from ``view``: (size, size, 3) uint8.

    Raises:
        RuntimeError: no GL context (checked first, so it is not an ImportError).
    """
    gl = gl_context()
    gl.require()
    import pyrender

    scene = pyrender.Scene(
        bg_color=(*view.background.astype(np.float64), 1.0),  # floats: ints would be /255
        ambient_light=(_AMBIENT, _AMBIENT, _AMBIENT),
    )
    for g in geoms:
        scene.add(pyrender.Mesh([_surface_primitive(g)]))
    if wire is not None:
        alpha = _wire_alpha(view, wire.positions, wire.faces)
        scene.add(pyrender.Mesh([_wire_primitive(wire, _wire_offset(view), view.pose[:3, 3], alpha)]))
    cam = pyrender.PerspectiveCamera(yfov=view.fov, znear=view.znear, zfar=view.zfar, aspectRatio=1.0)
    scene.add(cam, pose=view.pose)
    for direction, intensity in _LIGHTS_CAM:
        scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=intensity),
                  pose=_light_pose(view.pose, direction))
    # current() holds the lock across resize and render, so another thread cannot
    # evict (delete) the renderer in between, and the context is current in one
    # thread at a time.
    with gl.current(view.size) as r:
        color, _ = r.render(scene)
    return np.ascontiguousarray(color[:, :, :3], dtype=np.uint8)
