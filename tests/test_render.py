"""lego.render: conventions, agreement with pyrender, gradients, the hierarchical rig.

The pyrender comparisons build their own scenes with exactly the cameras of
``lego.render`` and run on the shared offscreen renderer of ``lego.viz``; they
are skipped where no OpenGL context can be created.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lego.mesh import vertex_normals
from lego.render import (
    Cameras,
    Fragments,
    HierarchicalRig,
    Light,
    MeshTopology,
    RasterSettings,
    RigJitter,
    RigView,
    interpolate,
    look_at,
    project,
    rasterize,
    render,
)

# pyrender's depth read-back from its 4x MSAA buffer is sample 0, which sits at
# this offset (pixels from the pixel's top-left corner, y down): the centre plus
# (-0.125, +0.375), i.e. the standard 4x pattern's first sample in GL's y-up
# framebuffer. Measured on Mesa llvmpipe by scanning candidate offsets.
MSAA_SAMPLE0 = (0.375, 0.875)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    # These renders are a few milliseconds each: with 2 OpenMP threads on shared
    # CI cores the barrier waits, not the work, would dominate the runtime.
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def variants(head):
    """The template and a posed, expressive variant, (2, N, 3) float32."""
    g = torch.Generator().manual_seed(7)
    beta, psi = head.sample_coefficients(1, generator=g)
    pose = torch.zeros(1, 3 * head.n_joints)
    pose[0, 3:6] = torch.tensor([0.25, 0.35, 0.05])  # neck
    pose[0, 6] = 0.3  # jaw open
    posed = head(beta, 1.5 * psi, pose)
    return torch.cat([head.v_template[None], posed]).detach()


@pytest.fixture(scope="module")
def rig(head):
    return HierarchicalRig.default(head, image_size=128, jitter=None)


# --------------------------------------------------------------------------- pyrender helpers


@pytest.fixture(scope="module")
def gl():
    """(pyrender, lego.viz) when an OpenGL context can be made, else skip."""
    from lego import viz

    if not viz.gl_available():
        pytest.skip("no OpenGL context (pyrender) on this machine")
    import pyrender

    return pyrender, viz


def pyrender_depth(gl, verts: np.ndarray, faces: np.ndarray, cams: Cameras, msaa: bool) -> np.ndarray:
    """pyrender's linear depth (0 = empty) for one camera, both sides of every face.

    ``msaa=False`` renders in segmentation mode, which disables GL_MULTISAMPLE:
    every sample then takes the pixel-centre value. ``msaa=True`` is pyrender's
    normal 4x multisampled pass, whose depth read-back is sample 0.
    Segmentation mode always culls back faces (pyrender forces it), so every
    face is drawn twice, once per winding: then culling removes nothing.
    """
    import trimesh

    pyrender, viz = gl
    size = cams.image_size
    both = np.concatenate([faces, faces[:, ::-1]])
    scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 0.0))
    node = scene.add(pyrender.Mesh.from_trimesh(trimesh.Trimesh(verts, both, process=False), smooth=False))
    cam = pyrender.PerspectiveCamera(yfov=math.radians(float(cams.fov)), aspectRatio=1.0,
                                     znear=cams.near, zfar=cams.far)
    scene.add(cam, pose=cams.camera_to_world().double().numpy())
    flags = pyrender.RenderFlags.SKIP_CULL_FACES
    with viz.gl_context().current(size) as r:  # lock held, context released afterwards
        if msaa:
            _, depth = r.render(scene, flags=flags | pyrender.RenderFlags.FLAT)
        else:
            _, depth = r.render(scene, flags=flags | pyrender.RenderFlags.SEG, seg_node_map={node: (255, 255, 255)})
    return np.asarray(depth, dtype=np.float64)


def compare(ours_mask: np.ndarray, ours_depth: np.ndarray, depth_gl: np.ndarray) -> tuple[float, float, float]:
    """(IoU, median, 99th percentile of |depth difference| on pixels both cover)."""
    gl_mask = depth_gl > 0
    iou = (ours_mask & gl_mask).sum() / max((ours_mask | gl_mask).sum(), 1)
    both = ours_mask & gl_mask
    diff = np.abs(ours_depth[both] - depth_gl[both])
    return float(iou), float(np.median(diff)), float(np.percentile(diff, 99))


# --------------------------------------------------------------------------- conventions


def test_look_at_and_project_conventions():
    cams = look_at(torch.tensor([[0.0, 0.0, 1.0]]), torch.zeros(1, 3), fov_deg=40.0, image_size=64)
    R = cams.R[0]
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6) and torch.det(R) > 0.999
    # The camera looks down its -z: the target is in front, at positive depth.
    pts = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.1, 0.0], [0.1, 0.0, 0.0]]])
    xy, depth = project(pts, cams)
    assert torch.allclose(depth[0, 0], torch.full((3,), 1.0))
    assert torch.allclose(xy[0, 0, 0], torch.tensor([32.0, 32.0]))  # optical axis -> image centre
    assert xy[0, 0, 1, 1] < 32.0  # world up -> smaller row: y grows downward
    assert xy[0, 0, 2, 0] > 32.0  # world +x (camera right) -> larger column
    f = 32.0 / math.tan(math.radians(20.0))
    assert torch.allclose(xy[0, 0, 1, 1], torch.tensor(32.0 - 0.1 * f), atol=1e-4)
    # Pose for pyrender is the inverse of (R, T).
    pose = cams.camera_to_world()[0]
    assert torch.allclose(pose[:3, 3], torch.tensor([0.0, 0.0, 1.0]), atol=1e-6)
    # Looking straight down the up vector still yields a proper frame.
    down = look_at(torch.tensor([0.0, 2.0, 0.0]), torch.zeros(3))
    assert torch.isfinite(down.R).all() and torch.det(down.R) > 0.999


def test_pixel_centres_and_rows_top_down():
    """A screen-aligned square covers exactly the pixels whose centres it contains."""
    size, d = 32, 1.0
    cams = look_at(torch.tensor([0.0, 0.0, d]), torch.zeros(3), fov_deg=60.0, image_size=size)
    f = (size / 2) / math.tan(math.radians(30.0))
    # Square from screen x in [10.2, 20.7] and y in [3.6, 9.4] (y down) at depth 1.
    x0, x1, y0, y1 = 10.2, 20.7, 3.6, 9.4
    wx = lambda x: (x - size / 2) / f * d  # noqa: E731
    wy = lambda y: (size / 2 - y) / f * d  # noqa: E731
    verts = torch.tensor([[[wx(x0), wy(y0), 0.0], [wx(x1), wy(y0), 0.0],
                           [wx(x1), wy(y1), 0.0], [wx(x0), wy(y1), 0.0]]])
    faces = torch.tensor([[0, 3, 2], [0, 2, 1]])
    out = render(verts, faces, cams, soft_edges=0.0)
    cols = torch.arange(size) + 0.5
    want = ((cols >= x0) & (cols <= x1))[None, :] & ((cols >= y0) & (cols <= y1))[:, None]
    assert torch.equal(out.hard_mask[0, 0], want)
    assert out.hard_mask[0, 0, 4, 11] and not out.hard_mask[0, 0, 28, 11]  # near the top, not the bottom


def test_shapes_ranges_and_empty_pixels(head, variants, rig):
    cams = rig.cameras(variants)[:, :3]
    out = render(variants, head.faces, cams)
    b, v, s = 2, 3, 128
    assert out.image.shape == (b, v, s, s, 3) and out.image.is_contiguous()
    assert out.mask.shape == out.hard_mask.shape == out.depth.shape == out.face_id.shape == (b, v, s, s)
    assert out.normals.shape == out.bary.shape == (b, v, s, s, 3)
    assert out.image.min() >= 0 and out.image.max() <= 1
    assert out.mask.min() >= 0 and out.mask.max() <= 1
    empty = ~out.hard_mask
    assert (out.face_id[empty] == -1).all() and (out.face_id[~empty] >= 0).all()
    assert (out.depth[empty] == 0).all() and (out.depth[~empty] > 0).all()
    assert (out.image[empty & (out.mask == 0)] == 1.0).all()  # white background
    bary = out.bary[~empty]
    assert torch.allclose(bary.sum(-1), torch.ones(()), atol=1e-4) and bary.min() > -1e-3
    assert torch.allclose(out.normals[~empty].norm(dim=-1), torch.ones(()), atol=1e-4)
    # Interpolated normals face the camera (+z in camera space) almost everywhere.
    assert (out.normals[~empty][:, 2] > 0).float().mean() > 0.97
    # The soft mask keeps the hard mask's area (the ramp is symmetric about the edge).
    assert abs(float(out.mask.sum() / out.hard_mask.sum()) - 1.0) < 0.01
    hard = render(variants, head.faces, cams, soft_edges=0.0)
    assert torch.equal(hard.mask.bool(), hard.hard_mask) and torch.equal(hard.face_id, out.face_id)
    # Per-vertex colours interpolate: a uniform per-vertex colour equals the constant albedo.
    per_vertex = render(variants, head.faces, cams, albedo=torch.tensor([0.3, 0.5, 0.7]).expand(head.n_verts, 3))
    constant = render(variants, head.faces, cams, albedo=(0.3, 0.5, 0.7))
    assert torch.allclose(per_vertex.image, constant.image, atol=1e-4)  # float32 rounding


def _front_sign(out) -> torch.Tensor:
    """``(B, V, H, W)``: +1 where the visible face is front-facing, -1 where back-facing (meaningless where empty)."""
    fr = out.fragments
    m_views = fr.batch_shape[0] * fr.batch_shape[1]
    fid = out.face_id.reshape(m_views, -1)
    gf = (fid + torch.arange(m_views)[:, None] * fr.n_faces).clamp_min(0)
    return torch.where(fr.front_facing[gf], 1.0, -1.0).reshape(out.face_id.shape)


def test_normals_are_the_mesh_modules_vertex_normals_interpolated(head, variants, rig):
    """One vertex_normals for the package: render's normals are lego.mesh's, interpolated and flipped."""
    import sys

    for name in ("lego.render", "lego.render.shade", "lego.render.pipeline", "lego.render.interpolate"):
        assert not hasattr(sys.modules[name], "_vertex_normals"), name
    cams = rig.cameras(variants)[:, [0, 1, 8]]
    out = render(variants, head.faces, cams)
    ncam = torch.einsum("bvij,bnj->bvni", cams.R, vertex_normals(variants, head.faces))  # (B, V, N, 3)
    n = interpolate(ncam, out.fragments) * _front_sign(out)[..., None]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    hit = out.hard_mask
    assert torch.allclose(n[hit], out.normals[hit], atol=1e-5)
    assert (n[~hit] == 0).all()


def test_interpolate_matches_render_depth_and_its_gradient(head, variants, rig):
    """Perspective-correct interpolation of per-vertex depth is the rendered depth, gradients included."""
    cams = rig.cameras(variants)[:, [0, 4, 8]]
    v1 = variants.double().clone().requires_grad_(True)
    out = render(v1, head.faces, cams)
    fr = out.fragments
    assert isinstance(fr, Fragments)
    assert torch.equal(fr.face_id, out.face_id) and torch.equal(fr.hard_mask, out.hard_mask)
    (g_render,) = torch.autograd.grad(out.depth.sum(), v1)
    v2 = variants.double().clone().requires_grad_(True)
    fr2 = rasterize(v2, head.faces, cams)  # the visibility stage alone
    assert torch.equal(fr2.face_id, out.face_id)
    _, depth = project(v2, cams)  # (B, V, N): a per-view attribute
    d = interpolate(depth[..., None], fr2)[..., 0]
    assert d.shape == out.depth.shape
    assert torch.allclose(d, out.depth.detach(), rtol=1e-9, atol=1e-12)
    (g_interp,) = torch.autograd.grad(d.sum(), v2)
    assert torch.allclose(g_interp, g_render, rtol=1e-7, atol=1e-9)
    # A per-mesh attribute (B, N, C) and a shared one (N, C): a constant stays constant.
    ones = interpolate(torch.ones(head.n_verts, 2), fr2)
    assert ones.shape == (2, 3, 128, 128, 2) and ones.dtype == torch.float64
    assert torch.allclose(ones[out.hard_mask], torch.ones((), dtype=torch.float64), atol=1e-9)
    assert (ones[~out.hard_mask] == 0).all()
    # Per-vertex colours through interpolate() equal render's per-vertex albedo before shading.
    colours = torch.rand(2, head.n_verts, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    flat = render(variants.double(), head.faces, cams, albedo=colours, light=Light(ambient=1.0, diffuse=0.0),
                  soft_edges=0.0)
    assert torch.allclose(interpolate(colours, fr2)[out.hard_mask], flat.image[out.hard_mask], atol=1e-9)
    with pytest.raises(ValueError, match="attr must have shape"):
        interpolate(torch.ones(head.n_verts + 1, 3), fr2)


def test_batched_equals_per_mesh(head, variants, rig):
    cams = rig.cameras(variants)[:, [0, 4, 8]]
    both = render(variants, head.faces, cams)
    for b in range(2):
        one = render(variants[b : b + 1], head.faces, cams[b : b + 1])
        for name in ("image", "mask", "depth", "normals", "bary"):
            assert torch.allclose(getattr(both, name)[b], getattr(one, name)[0], atol=1e-5), name
        # A batch runs in other vector lanes than one mesh: a depth tie on a shared edge may
        # resolve the other way on some CPUs, so allow a few pixels, not bit-equality.
        assert (both.face_id[b] != one.face_id[0]).float().mean() < 1e-3
    # Shared cameras (V,) broadcast over the batch.
    shared = render(variants, head.faces, cams[0])
    assert (shared.face_id[0] != both.face_id[0]).float().mean() < 1e-3


def test_hidden_back_face_culling_is_exact(head, variants, rig, monkeypatch):
    import sys

    raster = sys.modules["lego.render.raster"]
    culled = []
    real = raster._hidden_by_front

    def counting(*args, **kwargs):
        hidden = real(*args, **kwargs)
        culled.append(int(hidden.sum()))
        return hidden

    monkeypatch.setattr(raster, "_hidden_by_front", counting)
    verts = variants.repeat(3, 1, 1)
    cams = rig.cameras(verts)  # 60 views: enough back faces to take the culling path
    with_cull = render(verts, head.faces, cams, soft_edges=0.0)
    assert len(culled) == 1 and culled[0] > 0, "the default settings must take the culling path"
    # No hierarchical-z test: every back face goes through the second pass.
    without = render(verts, head.faces, cams, soft_edges=0.0, raster_settings=RasterSettings(hiz_tiles=()))
    assert culled[1] == 0
    assert torch.equal(with_cull.face_id, without.face_id)
    # One pass over all faces, front and back together.
    one_pass = rasterize(verts, head.faces, cams, settings=RasterSettings(hiz_min_back=10**9))
    assert len(culled) == 2 and torch.equal(one_pass.face_id, with_cull.face_id)
    assert RasterSettings() == RasterSettings(hiz_tiles=(8, 32), hiz_min_back=10_000)
    for bad in ({"hiz_tiles": (8, 12)}, {"hiz_tiles": (32, 8)}, {"hiz_min_back": -1}):
        with pytest.raises(ValueError, match="RasterSettings"):
            RasterSettings(**bad)


def test_topology_is_kept_by_the_caller_not_a_global_cache(head, variants, monkeypatch):
    import sys

    names = ("lego.render", *(f"lego.render.{m}" for m in
                              ("cameras", "raster", "interpolate", "shade", "silhouette", "pipeline", "rig")))
    for name in names:
        caches = [k for k, v in vars(sys.modules[name]).items() if isinstance(v, dict) and not k.startswith("__")]
        assert caches == [], f"{name} holds module-level dicts {caches}"
    silhouette = sys.modules["lego.render.silhouette"]
    computed = []
    real = silhouette._face_adjacency
    monkeypatch.setattr(silhouette, "_face_adjacency", lambda faces: computed.append(1) or real(faces))

    rig = HierarchicalRig.default(head, image_size=48, jitter=None)
    cams = rig.cameras(variants)[:, :2]
    topo = MeshTopology(head.faces)
    assert computed == [], "adjacency is computed lazily"
    a = render(variants, head.faces, cams, topology=topo)
    b = render(variants, head.faces, cams, topology=topo)
    assert len(computed) == 1, "one topology object: adjacency computed once for two renders"
    render(variants, head.faces, cams, soft_edges=0.0, topology=topo)  # hard edges need no adjacency
    fresh = render(variants, head.faces, cams)  # no topology given: render builds a new one
    assert len(computed) == 2
    assert torch.equal(a.image, b.image) and torch.equal(a.image, fresh.image) and torch.equal(a.mask, fresh.mask)
    # The rig keeps one topology per face list across calls.
    rig.render(variants, head.faces)
    rig.render(variants, head.faces)
    assert len(computed) == 3
    # An equal copy of the faces is accepted; other faces, or the same tensor edited in place, are not.
    render(variants, head.faces.clone(), cams, topology=topo)
    with pytest.raises(ValueError, match="topology was built for other faces"):
        render(variants, head.faces.flip(1), cams, topology=topo)
    faces = head.faces.clone()
    mine = MeshTopology(faces)
    assert mine.matches(faces)
    faces[0] = faces[0].flip(0)
    assert not mine.matches(faces)
    assert len(computed) == 3


# --------------------------------------------------------------------------- pyrender agreement


@pytest.mark.parametrize("msaa", [False, True], ids=["centre-samples", "msaa-sample0"])
def test_matches_pyrender_wide_views(gl, head, variants, rig, msaa):
    """Coverage IoU >= 0.99 and depth within 1e-5 m (median) / 1e-4 m (99th pct) on the wide views.

    ``centre-samples``: pyrender without multisampling against our pixel-centre
    samples. ``msaa-sample0``: pyrender's normal MSAA pass, whose depth buffer
    holds sample 0 at (0.375, 0.875) px, against our renderer sampling there.
    """
    cams = rig.cameras(variants)
    offset = MSAA_SAMPLE0 if msaa else (0.5, 0.5)
    out = render(variants, head.faces, cams, soft_edges=0.0, sample_offset=offset)
    faces = head.faces.numpy()
    stats = []
    for b in range(2):
        for v, name in enumerate(rig.view_names):
            if not name.startswith("wide"):
                continue
            dgl = pyrender_depth(gl, variants[b].numpy().astype(np.float64), faces, cams[b, v], msaa)
            iou, med, p99 = compare(out.hard_mask[b, v].numpy(), out.depth[b, v].double().numpy(), dgl)
            stats.append((b, name, iou, med, p99))
            assert iou >= 0.99, stats[-1]
            assert med < 1e-5 and p99 < 1e-4, stats[-1]
    print("\n".join(f"mesh {b} {n:10s} IoU {i:.5f}  |dz| median {m:.1e} m  p99 {p:.1e} m" for b, n, i, m, p in stats))


def test_matches_pyrender_all_rig_views(gl, head, variants, rig):
    cams = rig.cameras(variants[1:])
    out = render(variants[1:], head.faces, cams, soft_edges=0.0)
    for v, name in enumerate(rig.view_names):
        dgl = pyrender_depth(gl, variants[1].numpy().astype(np.float64), head.faces.numpy(), cams[0, v], False)
        iou, med, p99 = compare(out.hard_mask[0, v].numpy(), out.depth[0, v].double().numpy(), dgl)
        assert iou >= 0.995 and med < 1e-5 and p99 < 1e-4, (name, iou, med, p99)


def _neck_view(head, size: int = 96) -> Cameras:
    """A camera below the head looking up into the open neck."""
    adj = MeshTopology(head.faces).adjacency
    rim = torch.unique(head.faces[(adj < 0).any(1)].reshape(-1))  # vertices on boundary edges
    centre = head.v_template[rim].mean(0)
    eye = centre + torch.tensor([0.0, -0.45, 0.02])
    return look_at(eye[None], centre[None], up=(0.0, 0.0, 1.0), fov_deg=30.0, image_size=size)


def test_back_faces_render_inside_the_neck(head):
    """Looking up into the open neck: the inside of the head is covered and lit."""
    verts = head.v_template[None]
    cams = _neck_view(head)
    out = render(verts, head.faces, cams, soft_edges=0.0)
    c = 48
    assert out.hard_mask[0, 0, c - 3 : c + 4, c - 3 : c + 4].all(), "pixels inside the neck opening must be covered"
    # What is seen there is the inside: back-facing faces, shaded with flipped normals.
    f = head.faces[out.face_id[0, 0, c, c]]
    xy, _ = project(verts, cams)
    p = xy[0, 0, f]
    area2 = (p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[1, 1] - p[0, 1]) * (p[2, 0] - p[0, 0])
    assert area2 > 0, "expected a back-facing face (clockwise with y up)"
    assert out.normals[0, 0, c, c, 2] > 0  # flipped toward the camera
    assert out.image[0, 0, c, c].mean() > 0.3  # lit, not black


def test_neck_view_matches_pyrender(gl, head):
    verts = head.v_template[None]
    cams = _neck_view(head)
    out = render(verts, head.faces, cams, soft_edges=0.0)
    dgl = pyrender_depth(gl, verts[0].numpy().astype(np.float64), head.faces.numpy(), cams[0], False)
    iou, med, p99 = compare(out.hard_mask[0, 0].numpy(), out.depth[0, 0].double().numpy(), dgl)
    assert iou >= 0.99 and med < 1e-5 and p99 < 1e-4, (iou, med, p99)


# --------------------------------------------------------------------------- gradients


def _fd_check(loss_fn, verts: torch.Tensor, coords: list[tuple[int, int]], eps: float = 1e-6) -> None:
    v = verts.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loss_fn(v), v)
    for n, c in coords:
        vp, vm = verts.clone(), verts.clone()
        vp[0, n, c] += eps
        vm[0, n, c] -= eps
        fd = (loss_fn(vp) - loss_fn(vm)).item() / (2 * eps)
        an = grad[0, n, c].item()
        assert abs(an - fd) <= 1e-4 * max(1.0, abs(fd)), (n, c, an, fd)


def test_image_gradients_match_finite_differences(head, rig):
    verts = head.v_template[None].double()
    cams = rig.cameras(verts)[:, [3, 8]]  # medium front, nose close-up
    ref = render(verts, head.faces, cams)
    w = torch.rand(ref.image.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    # Interior pixels: well inside their face (visibility cannot flip under eps) and off the soft band.
    interior = ((ref.bary.min(-1).values > 0.05) & (ref.mask == 1)).double()

    def loss(v):
        out = render(v, head.faces, cams)
        assert torch.equal(out.face_id, ref.face_id)
        return ((out.image * w).sum(-1) * interior).sum()

    used = head.faces[ref.face_id[interior.bool()].unique()].unique()
    pick = used[torch.randperm(used.numel(), generator=torch.Generator().manual_seed(0))[:4]]
    _fd_check(loss, verts, [(int(n), c) for n in pick for c in range(3)])


def test_silhouette_gradients_match_finite_differences(head, rig):
    verts = head.v_template[None].double()
    cams = rig.cameras(verts)[:, [1]]  # wide profile
    ref = render(verts, head.faces, cams)
    band = ((ref.mask > 0) & (ref.mask < 1)).double()
    assert band.sum() > 50

    def loss(v):
        out = render(v, head.faces, cams)
        return (out.mask * band).sum()

    edge_faces = ref.face_id[(band > 0) & ref.hard_mask].unique()
    cand = head.faces[edge_faces].unique()
    pick = cand[torch.randperm(cand.numel(), generator=torch.Generator().manual_seed(0))[:4]]
    _fd_check(loss, verts, [(int(n), c) for n in pick for c in range(3)])


def test_light_is_differentiable(head, rig):
    verts = head.v_template[None].double()
    cams = rig.cameras(verts)[:, [0]]
    d = torch.tensor([-0.3, 0.5, 1.0], dtype=torch.float64, requires_grad=True)
    img = render(verts, head.faces, cams, light=Light(direction=d)).image
    (g,) = torch.autograd.grad(img.mean(), d)
    eps = 1e-6
    for k in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[k] = eps
        fd = (render(verts, head.faces, cams, light=Light(direction=d.detach() + e)).image.mean()
              - render(verts, head.faces, cams, light=Light(direction=d.detach() - e)).image.mean()) / (2 * eps)
        assert abs(g[k].item() - fd.item()) < 1e-6 + 1e-4 * abs(fd.item())


def fit_to_silhouette(head, soft_edges: float, steps: int = 120) -> dict[str, float]:
    """Recover a translation (3) and a scale from a target silhouette (2 views).

    Returns the initial and final translation error (mm) and scale error (%).
    """
    v0 = head.v_template[None]
    rig = HierarchicalRig.default(head, image_size=96, jitter=None)
    cams = rig.cameras(v0)[:, [0, 1]]  # wide front and profile, held fixed
    c0 = v0.mean(1, keepdim=True)
    t_true, s_true = torch.tensor([0.012, -0.008, 0.015]), 1.08

    def place(t: torch.Tensor, log_s: torch.Tensor) -> torch.Tensor:
        return (v0 - c0) * log_s.exp() + c0 + t

    with torch.no_grad():
        target = render(place(t_true, torch.tensor(math.log(s_true))), head.faces, cams, soft_edges=0.0).hard_mask
    t = torch.zeros(3, requires_grad=True)
    log_s = torch.zeros((), requires_grad=True)
    # A hand-written Adam: torch.optim imports torch._dynamo (and triton, where
    # installed), whose bundled LLVM can crash a process that already holds a
    # Mesa llvmpipe GL context, as the pyrender tests in this session do.
    params, lrs = [t, log_s], [1e-3, 1e-2]
    m1 = [torch.zeros_like(p) for p in params]
    m2 = [torch.zeros_like(p) for p in params]

    def errors() -> tuple[float, float]:
        return float((t.detach() - t_true).norm()) * 1e3, abs(float(log_s.detach().exp()) - s_true) * 100

    start = errors()
    moved = False
    for step in range(steps):
        loss = ((render(place(t, log_s), head.faces, cams, soft_edges=soft_edges).mask - target.float()) ** 2).mean()
        if not loss.requires_grad:  # hard coverage is piecewise constant: no gradient at all
            break
        grads = torch.autograd.grad(loss, params)
        moved = moved or bool(grads[0].abs().sum() > 0)
        with torch.no_grad():
            for p, g, a, b, lr in zip(params, grads, m1, m2, lrs):
                a.mul_(0.9).add_(g, alpha=0.1)
                b.mul_(0.999).addcmul_(g, g, value=0.001)
                k = step + 1
                p -= lr * (a / (1 - 0.9**k)) / ((b / (1 - 0.999**k)).sqrt() + 1e-8)
    end = errors()
    return {"t0_mm": start[0], "s0_pct": start[1], "t_mm": end[0], "s_pct": end[1], "moved": moved}


def test_soft_silhouettes_recover_translation_and_scale(head):
    soft = fit_to_silhouette(head, soft_edges=1.0)
    hard = fit_to_silhouette(head, soft_edges=0.0)
    print(f"\nsoft edges: translation {soft['t0_mm']:.1f} -> {soft['t_mm']:.2f} mm, "
          f"scale {soft['s0_pct']:.1f} -> {soft['s_pct']:.2f} %")
    print(f"hard edges: translation {hard['t0_mm']:.1f} -> {hard['t_mm']:.2f} mm, "
          f"scale {hard['s0_pct']:.1f} -> {hard['s_pct']:.2f} %")
    assert soft["t_mm"] < 1.0 and soft["s_pct"] < 0.5  # ~1/3 px at this framing
    assert not hard["moved"] and hard["t_mm"] == pytest.approx(hard["t0_mm"])


# --------------------------------------------------------------------------- hierarchical rig


def test_rig_layout(head, monkeypatch):
    rig = HierarchicalRig.default(head)
    assert rig.n_views == len(rig.view_names) == 10
    assert [v.level for v in rig.views].count("close") == 4
    single = HierarchicalRig.single_view(head, image_size=64)
    assert single.n_views == 1 and single.view_names == ["wide_front"]
    import sys

    raster = sys.modules["lego.render.raster"]
    calls = []
    real = raster.visibility

    def counting(screen, *args, **kwargs):
        calls.append(screen[0].shape[0])  # number of (mesh, view) pairs rasterized at once
        return real(screen, *args, **kwargs)

    monkeypatch.setattr(raster, "visibility", counting)
    imgs = rig.render(head.v_template[None].repeat(2, 1, 1), head.faces)
    assert imgs.shape == (2, 10, 128, 128, 3)
    assert calls == [20], "all B x V views go through one rasterization"
    assert rig.levels == ["wide"] * 3 + ["medium"] * 3 + ["close"] * 4
    assert single.render(head.v_template[None], head.faces).shape == (1, 1, 64, 64, 3)


def test_close_up_follows_its_anchor(head, rig):
    verts = head.v_template[None].clone()
    nose = head.regions["nose"]
    moved = verts.clone()
    moved[0, nose, 0] += 0.02  # the stylized nose moved 2 cm sideways
    i = rig.view_names.index("close_nose")
    a, b = rig.cameras(verts), rig.cameras(moved)
    target_a = a.position[0, i] - rig.views[i].distance * -a.R[0, i, 2]
    target_b = b.position[0, i] - rig.views[i].distance * -b.R[0, i, 2]
    assert torch.allclose(target_b - target_a, torch.tensor([0.02, 0.0, 0.0]), atol=1e-6)
    # The nose stays centred in its close-up ...
    xy, _ = project(moved[:, nose].mean(1, keepdim=True), b)
    assert torch.allclose(xy[0, i, 0], torch.tensor([64.0, 64.0]), atol=1e-3)
    out = render(moved, head.faces, b[:, i : i + 1], soft_edges=0.0)
    assert torch.isin(head.faces[out.face_id[0, 0, 64, 64]], nose).any()
    # ... while the views anchored elsewhere do not move.
    j = rig.view_names.index("close_left_eye")
    assert torch.allclose(a.T[0, j], b.T[0, j]) and torch.allclose(a.R[0, j], b.R[0, j])


def test_jitter_is_reproducible(head):
    rig = HierarchicalRig.default(head, jitter=RigJitter(azimuth_deg=10, elevation_deg=10, light_deg=20))
    verts = head.v_template[None].repeat(2, 1, 1)
    c1 = rig.cameras(verts, torch.Generator().manual_seed(3))
    c2 = rig.cameras(verts, torch.Generator().manual_seed(3))
    c3 = rig.cameras(verts, torch.Generator().manual_seed(4))
    assert torch.equal(c1.R, c2.R) and torch.equal(c1.T, c2.T)
    assert not torch.allclose(c1.R, c3.R)
    assert not torch.allclose(c1.R[0], c1.R[1])  # each mesh gets its own draw
    # shared_jitter: one draw for the batch, so two meshes are compared under the same cameras and light.
    # Equal to rounding, not bit for bit: the two meshes go through different vector lanes.
    shared = rig.cameras(verts, torch.Generator().manual_seed(3), shared_jitter=True)
    assert torch.allclose(shared.R[0], shared.R[1], rtol=0, atol=1e-6)
    assert not torch.allclose(c1.R[0], c1.R[1], rtol=0, atol=1e-3)
    assert not torch.allclose(shared.R[0], HierarchicalRig.default(head, jitter=None).cameras(verts).R[0])
    two = rig.render(verts, head.faces, torch.Generator().manual_seed(5), shared_jitter=True)
    assert (two[0] - two[1]).abs().max() < 1e-3
    # No generator: the canonical cameras, identical to a rig without jitter.
    canon = HierarchicalRig.default(head, jitter=None).cameras(verts)
    assert torch.equal(rig.cameras(verts).R, canon.R)
    i1 = rig.render(verts[:1], head.faces, torch.Generator().manual_seed(3))
    i2 = rig.render(verts[:1], head.faces, torch.Generator().manual_seed(3))
    assert torch.equal(i1, i2)
    # fixed_seed: jittered but identical on every call (evaluation mode).
    ev = HierarchicalRig.default(head, jitter=RigJitter(fixed_seed=11))
    assert torch.equal(ev.cameras(verts).R, ev.cameras(verts).R)
    assert not torch.allclose(ev.cameras(verts).R, canon.R)


# --------------------------------------------------------------------------- bad inputs


def test_bad_inputs_raise_clear_errors(head, rig):
    verts = head.v_template[None].clone()
    cams = rig.cameras(verts)[:, :1]
    bad = verts.clone()
    bad[0, 5, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        render(bad, head.faces, cams)
    with pytest.raises(ValueError, match="outside"):
        render(verts, head.faces.clone().index_fill_(0, torch.tensor([0]), 5000), cams)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        render(verts[0], head.faces, cams)
    with pytest.raises(ValueError, match=r"\(F, 3\)"):
        render(verts, head.faces[:, :2], cams)
    with pytest.raises(ValueError, match="integer"):
        render(verts, head.faces.float(), cams)
    with pytest.raises(ValueError, match="batch shape"):
        render(verts.repeat(3, 1, 1), head.faces, rig.cameras(verts.repeat(2, 1, 1)))
    with pytest.raises(ValueError, match="soft_edges"):
        render(verts, head.faces, cams, soft_edges=-1.0)
    with pytest.raises(ValueError, match="background"):
        render(verts, head.faces, cams, background=(2.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="coincide"):
        look_at(torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError, match="fov"):
        Cameras(R=torch.eye(3)[None], T=torch.zeros(1, 3), fov=0.0)
    with pytest.raises(ValueError, match="anchors index"):
        rig.cameras(verts[:, :100])


def test_rig_rejects_bad_regions(head):
    class NoNose:
        v_template = head.v_template
        regions = {k: v for k, v in head.regions.items() if k != "nose"}

    with pytest.raises(ValueError, match="'nose'"):
        HierarchicalRig.default(NoNose())

    class OutOfRange:
        v_template = head.v_template
        regions = {**head.regions, "mouth": torch.tensor([0, 99999])}

    with pytest.raises(ValueError, match="mouth"):
        HierarchicalRig.default(OutOfRange())
    with pytest.raises(ValueError, match="out of range"):
        HierarchicalRig([RigView("x", "close", torch.tensor([5000]), 0.1)], n_verts=100)
    with pytest.raises(ValueError, match="level"):
        HierarchicalRig([RigView("x", "huge", torch.tensor([5]), 0.1)], n_verts=100)
