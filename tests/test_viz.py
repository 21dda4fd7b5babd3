"""Tests for lego.viz: renders (pyrender and matplotlib), grids, colour maps, saving."""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest
import torch
import trimesh

import lego  # noqa: F401  (sets PYOPENGL_PLATFORM before pyrender is imported)
from lego import viz

SIZE = 96
GL = viz.gl_available()
needs_gl = pytest.mark.skipif(not GL, reason="no OpenGL/EGL context on this machine")


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def sphere() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.12)
    return np.asarray(m.vertices), np.asarray(m.faces)


@pytest.fixture(scope="module")
def cup() -> tuple[np.ndarray, np.ndarray]:
    """A cylinder along z with its +z cap removed: open toward the default camera."""
    m = trimesh.creation.cylinder(radius=0.1, height=0.2, sections=48)
    keep = m.face_normals[:, 2] < 0.5
    cup = trimesh.Trimesh(m.vertices, m.faces[keep], process=False)
    cup.remove_unreferenced_vertices()
    assert not cup.is_watertight
    return np.asarray(cup.vertices), np.asarray(cup.faces)


@pytest.fixture(scope="module")
def slab() -> tuple[np.ndarray, np.ndarray]:
    """A box three times wider in x than in y and z."""
    m = trimesh.creation.box(extents=(0.3, 0.1, 0.1))
    m = m.subdivide().subdivide()  # enough vertices for per-vertex colours to read
    return np.asarray(m.vertices), np.asarray(m.faces)


BACKENDS = [pytest.param("pyrender", marks=needs_gl), "matplotlib"]
WHITE = np.array([255, 255, 255])


def _covered(img: np.ndarray, bg=WHITE, tol: int = 3) -> np.ndarray:
    return np.abs(img.astype(int) - np.asarray(bg)).max(axis=2) > tol


def _corners(img: np.ndarray, k: int = 4) -> np.ndarray:
    return np.concatenate(
        [img[:k, :k], img[:k, -k:], img[-k:, :k], img[-k:, -k:]], axis=0
    ).reshape(-1, 3)


# --------------------------------------------------------------------------- render_mesh


@pytest.mark.parametrize("backend", BACKENDS)
def test_render_shape_coverage_background(sphere, backend):
    v, f = sphere
    img = viz.render_mesh(v, f, size=SIZE, backend=backend)
    assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
    c = SIZE // 2
    assert _covered(img)[c - 8 : c + 8, c - 8 : c + 8].all()
    assert (np.abs(_corners(img).astype(int) - 255) <= 1).all()
    # A non-white background comes through unchanged at the corners.
    bg = (0.2, 0.4, 0.6)
    img2 = viz.render_mesh(v, f, size=SIZE, backend=backend, background=bg)
    assert (np.abs(_corners(img2).astype(int) - np.round(np.array(bg) * 255)) <= 1).all()
    # Shading: the surface is neither flat nor blown out.
    lum = img[_covered(img)].mean(1)
    assert lum.std() > 8 and 60 < lum.mean() < 250


@needs_gl
def test_torch_and_numpy_agree_and_renderer_is_cached(sphere):
    v, f = sphere
    a = viz.render_mesh(v, f, size=SIZE)
    with viz.gl_context().current(SIZE) as r:
        pass
    b = viz.render_mesh(torch.tensor(v, dtype=torch.float32), torch.tensor(f), size=SIZE)
    big = viz.render_mesh(v, f, size=2 * SIZE)
    with viz.gl_context().current(SIZE) as r2:
        assert r2 is r  # one context, reused across calls and sizes
    assert big.shape == (2 * SIZE, 2 * SIZE, 3)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 2
    assert np.array_equal(viz.render_mesh(v, f, size=SIZE), a)  # deterministic after a resize


@needs_gl
def test_render_from_other_threads(sphere):
    v, f = sphere
    ref = viz.render_mesh(v, f, size=SIZE)
    out: dict[int, np.ndarray] = {}

    def work(i: int) -> None:
        out[i] = viz.render_mesh(v, f, size=SIZE, backend="pyrender")

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(out) == 3 and all(np.array_equal(o, ref) for o in out.values())


@pytest.mark.parametrize("backend", BACKENDS)
def test_open_mesh_shows_inside(cup, backend):
    v, f = cup
    img = viz.render_mesh(v, f, size=SIZE, backend=backend)
    c = SIZE // 2
    centre = img[c - 4 : c + 4, c - 4 : c + 4].reshape(-1, 3).astype(int)
    # The ray through the centre enters the open end and hits the bottom cap
    # from inside (a back face): it must be drawn, and lit rather than black.
    assert (np.abs(centre - 255).max(1) > 10).all()
    assert centre.mean() > 40


@pytest.mark.parametrize("backend", BACKENDS)
def test_camera_convention(slab, backend):
    v, f = slab
    front = viz.render_mesh(v, f, size=SIZE, backend=backend)
    side = viz.render_mesh(v, f, size=SIZE, backend=backend, azimuth=90)
    width = lambda im: _covered(im).any(0).sum()  # noqa: E731
    assert width(front) > 1.8 * width(side)  # x is horizontal at azimuth 0
    assert np.abs(front.astype(int) - side.astype(int)).mean() > 5

    # Red on +x, blue on -x: at azimuth 0 red is on the right; at 90 the camera
    # sits on +x and sees mostly red.
    red = np.where(v[:, :1] > 0, [[0.9, 0.1, 0.1]], [[0.1, 0.1, 0.9]])
    img = viz.render_mesh(v, f, size=SIZE, backend=backend, color=red).astype(int)
    redness = img[..., 0] - img[..., 2]
    cov = _covered(img)
    half = SIZE // 2
    assert redness[:, half:][cov[:, half:]].mean() > 40
    assert redness[:, :half][cov[:, :half]].mean() < -40
    img90 = viz.render_mesh(v, f, size=SIZE, backend=backend, color=red, azimuth=90).astype(int)
    assert (img90[..., 0] - img90[..., 2])[_covered(img90)].mean() > 40

    # Positive elevation looks down: the top (+y, red) fills more of the image.
    top = np.where(v[:, 1:2] > 0, [[0.9, 0.1, 0.1]], [[0.1, 0.1, 0.9]])
    up = viz.render_mesh(v, f, size=SIZE, backend=backend, color=top, elevation=60).astype(int)
    r = ((up[..., 0] - up[..., 2]) > 40).sum()
    b = ((up[..., 2] - up[..., 0]) > 40).sum()
    assert r > 2 * b


@needs_gl
def test_checkerboard_two_tones_and_topology_stable(sphere):
    v, f = sphere
    s = 128
    plain = viz.render_mesh(v, f, size=s)
    check = viz.render_mesh(v, f, size=s, checkerboard=True, checker_squares=8)
    win = slice(s // 2 - 24, s // 2 + 24)
    lum_plain = plain[win, win].mean(2).ravel()
    lum = check[win, win].mean(2).ravel()
    assert lum_plain.std() < 20
    lo, hi = np.percentile(lum, [15, 85])
    assert hi - lo > 90  # two far-apart tones
    mid = (lum > lo + 0.3 * (hi - lo)) & (lum < hi - 0.3 * (hi - lo))
    assert mid.mean() < 0.25  # ... and little in between: bimodal, not a gradient

    # The same sphere in a finer topology gets the same pattern (UVs depend only on
    # the surface), far closer than to a differently tiled checker.
    fine = trimesh.creation.icosphere(subdivisions=4, radius=0.12)
    check_fine = viz.render_mesh(fine.vertices, fine.faces, size=s, checkerboard=True, checker_squares=8)
    other = viz.render_mesh(v, f, size=s, checkerboard=True, checker_squares=10)
    d_same = np.abs(check.astype(int) - check_fine.astype(int)).mean()
    d_other = np.abs(check.astype(int) - other.astype(int)).mean()
    assert d_same < 0.4 * d_other

    # Explicit UVs (here the cylindrical ones) are accepted; seams are then the
    # caller's business, so only check that it renders.
    uv = viz.cylindrical_uv(v)
    img = viz.render_mesh(v, f, size=SIZE, checkerboard=True, uv=uv)
    assert img.shape == (SIZE, SIZE, 3)
    with pytest.raises(ValueError):
        viz.render_mesh(v, f, checkerboard=True, uv=uv[:10])


def test_checkerboard_matplotlib(sphere):
    v, f = sphere
    img = viz.render_mesh(v, f, size=SIZE, checkerboard=True, checker_squares=8, backend="matplotlib")
    lum = img[_covered(img)].mean(1)
    lo, hi = np.percentile(lum, [10, 90])
    assert hi - lo > 70


def test_cylindrical_uv_front_and_seam():
    pts = np.array([[0, 0, 1.0], [1.0, 0, 0], [-1.0, 0, 0], [0, 0.5, -1.0], [0, -0.5, 1]])
    uv = viz.cylindrical_uv(pts)
    assert uv[0, 0] == pytest.approx(0.5)  # the face (+z) sits mid-texture
    assert uv[1, 0] == pytest.approx(0.75) and uv[2, 0] == pytest.approx(0.25)
    assert uv[3, 0] in (pytest.approx(0.0), pytest.approx(1.0))  # seam at the back
    assert uv[:, 1].min() == 0 and uv[3, 1] > uv[0, 1]


@pytest.mark.parametrize("backend", BACKENDS)
def test_wireframe_differs(sphere, backend):
    v, f = sphere
    plain = viz.render_mesh(v, f, size=SIZE, backend=backend)
    wire = viz.render_mesh(v, f, size=SIZE, backend=backend, wireframe=True)
    cov = _covered(plain)
    assert np.abs(plain.astype(int) - wire.astype(int)).mean() > 5
    assert wire[cov].mean() < plain[cov].mean() - 10  # dark lines on the surface
    # Two topologies of the same surface look different in wireframe.
    coarse = trimesh.creation.icosphere(subdivisions=2, radius=0.12)
    wire2 = viz.render_mesh(coarse.vertices, coarse.faces, size=SIZE, backend=backend, wireframe=True)
    assert np.abs(wire.astype(int) - wire2.astype(int)).mean() > 5


@pytest.mark.parametrize("backend", BACKENDS)
def test_points_and_mesh_with_points(sphere, backend):
    v, f = sphere
    rng = np.random.default_rng(0)
    front = v[v[:, 2] > 0.05]
    pts = front[rng.choice(len(front), 60, replace=False)]
    img = viz.render_points(pts, size=SIZE, backend=backend, point_size=5)
    assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
    redish = (img[..., 0].astype(int) - img[..., 2]) > 60
    assert redish.sum() > 60

    plain = viz.render_mesh(v, f, size=SIZE, backend=backend)
    over = viz.render_mesh_with_points(v, f, pts, size=SIZE, backend=backend, point_size=5)
    red_over = (over[..., 0].astype(int) - over[..., 2]) > 60
    assert red_over.sum() > 60
    # A point on the far side is hidden by the surface.
    back = viz.render_mesh_with_points(v, f, np.array([[0.0, 0.0, -0.12]]), size=SIZE, backend=backend)
    assert np.abs(back.astype(int) - plain.astype(int)).max() <= 3
    # Per-point colours.
    cols = np.tile([[0.1, 0.8, 0.1]], (len(pts), 1))
    green = viz.render_points(pts, size=SIZE, backend=backend, color=cols, point_size=5)
    assert ((green[..., 1].astype(int) - green[..., 0]) > 60).sum() > 60


@pytest.fixture
def shared_gl(monkeypatch):
    """The shared GL context, restored after a test that disables it.

    ``close`` is stubbed so a simulated failure keeps the real context alive for
    the tests after this one; a real failure (no GL here) is put back as it was.
    """
    ctx = viz.gl_context()
    before = ctx.error
    monkeypatch.setattr(ctx, "close", lambda: None)
    monkeypatch.delenv("LEGO_VIZ_BACKEND", raising=False)
    yield ctx
    ctx.reset()
    if before is not None:
        ctx.disable(before)


def test_gl_missing_falls_back(shared_gl, sphere):
    v, f = sphere
    shared_gl.reset()
    assert shared_gl.disable("simulated: no EGL") is True
    assert viz.gl_available() is False and shared_gl.error == "simulated: no EGL"
    img = viz.render_mesh(v, f, size=SIZE)  # auto -> matplotlib
    assert img.shape == (SIZE, SIZE, 3) and _covered(img)[SIZE // 2, SIZE // 2]
    with pytest.raises(RuntimeError, match="not available"):
        viz.render_mesh(v, f, size=SIZE, backend="pyrender")
    with pytest.raises(RuntimeError):
        viz.render_points(v, size=SIZE, backend="pyrender")


def test_env_var_forces_backend(monkeypatch, sphere):
    v, f = sphere
    monkeypatch.setenv("LEGO_VIZ_BACKEND", "matplotlib")
    assert np.array_equal(viz.render_mesh(v, f, size=48), viz.render_mesh(v, f, size=48, backend="matplotlib"))


@needs_gl
def test_gl_failing_at_draw_falls_back_under_auto(monkeypatch, shared_gl, sphere):
    v, f = sphere

    @contextlib.contextmanager
    def boom(size):  # the context exists; the draw on it fails
        raise RuntimeError("shader compile failed")
        yield

    monkeypatch.setattr(shared_gl, "current", boom)
    with pytest.raises(RuntimeError, match="shader"):
        viz.render_mesh(v, f, size=SIZE, backend="pyrender")
    with pytest.warns(RuntimeWarning, match="matplotlib"):
        img = viz.render_mesh(v, f, size=SIZE)
    assert _covered(img)[SIZE // 2, SIZE // 2]
    assert viz.gl_available() is False  # paid once, then remembered
    assert "shader compile failed" in shared_gl.error


@pytest.mark.parametrize(
    "make",
    [
        lambda v, f: (np.where(np.arange(len(v))[:, None] == 3, np.nan, v), f),
        lambda v, f: (v, np.zeros((0, 3), dtype=int)),
        lambda v, f: (v, f + len(v)),
        lambda v, f: (v[:, :2], f),
        lambda v, f: (v, f[:, :2]),
        lambda v, f: (v, f + 0.5),
        lambda v, f: (np.zeros((0, 3)), f),
    ],
    ids=["nan_verts", "empty_faces", "index_out_of_range", "verts_2d", "faces_2col", "float_faces", "no_verts"],
)
@pytest.mark.parametrize("backend", ["auto", "matplotlib"])
def test_bad_mesh_inputs_raise(sphere, make, backend):
    v, f = make(*sphere)
    with pytest.raises(ValueError):
        viz.render_mesh(v, f, size=SIZE, backend=backend)


def test_bad_options_raise(sphere):
    v, f = sphere
    for kwargs in (
        dict(backend="opengl"),
        dict(size=0),
        dict(size=64.0),
        dict(fov=0.0),
        dict(distance=-1.0),
        dict(azimuth=float("nan")),
        dict(color=(2.0, 0.0, 0.0)),
        dict(color=np.ones((5, 3))),
        dict(checkerboard=True, checker_squares=0),
    ):
        with pytest.raises(ValueError):
            viz.render_mesh(v, f, **kwargs)
    with pytest.raises(ValueError):
        viz.render_points(np.full((4, 3), np.nan))
    with pytest.raises(ValueError):
        viz.render_points(v, point_size=0)


def test_turntable(slab):
    v, f = slab
    frames = viz.turntable(v, f, n_frames=4, size=64, backend="matplotlib")
    assert len(frames) == 4 and all(fr.shape == (64, 64, 3) for fr in frames)
    first = viz.render_mesh(v, f, size=64, backend="matplotlib")
    assert np.array_equal(frames[0], first)
    assert np.abs(frames[0].astype(int) - frames[1].astype(int)).mean() > 5
    with pytest.raises(ValueError):
        viz.turntable(v, f, n_frames=0)


# --------------------------------------------------------------------------- the shared GL context


def _raw_scene(sphere):
    """A bare pyrender scene (as tests and benchmarks build them), the sphere seen from +z."""
    import pyrender

    v, f = sphere
    scene = pyrender.Scene(bg_color=(1.0, 1.0, 1.0, 1.0), ambient_light=(0.3, 0.3, 0.3))
    scene.add(pyrender.Mesh.from_trimesh(trimesh.Trimesh(v, f, process=False)))
    scene.add(pyrender.PerspectiveCamera(yfov=0.6, aspectRatio=1.0), pose=viz.camera_pose(np.zeros(3), 0.6))
    scene.add(pyrender.DirectionalLight(intensity=3.0), pose=viz.camera_pose(np.zeros(3), 0.6))
    return scene


def test_gl_context_is_shared_and_reports_availability():
    ctx = viz.gl_context()
    assert ctx is viz.gl_context() and isinstance(ctx, viz.OffscreenGL)
    assert ctx.available() is GL and viz.gl_available() is GL
    assert (ctx.error is None) is GL
    assert ("unavailable" in repr(ctx)) is not GL
    if not GL:
        with pytest.raises(RuntimeError, match="not available"):
            ctx.renderer(SIZE)


def test_offscreen_gl_disable_and_reset_without_a_context():
    # A fresh instance disabled before first use never creates a context, so this
    # runs anywhere and cannot disturb the shared one.
    gl = viz.OffscreenGL()
    assert gl.error is None and "not created" in repr(gl)
    assert gl.disable("simulated") is True
    assert gl.disable("second reason") is False and gl.error == "simulated"  # the first reason is kept
    assert gl.available() is False
    with pytest.raises(RuntimeError, match="not available: simulated"):
        gl.renderer(SIZE)
    with pytest.raises(RuntimeError, match="not available"):
        with gl.current(SIZE):
            pass
    gl.release()  # no context: nothing to detach
    gl.close()
    gl.reset()
    assert gl.error is None
    with pytest.raises(ValueError):
        gl.renderer(0)


@needs_gl
def test_gl_context_one_renderer_across_sizes(sphere):
    ctx = viz.gl_context()
    with ctx.current(SIZE) as r:
        assert (r.viewport_width, r.viewport_height) == (SIZE, SIZE)
        small, _ = r.render(_raw_scene(sphere))
    viz.render_mesh(*sphere, size=SIZE + 8)
    with ctx.current(2 * SIZE) as r2:
        assert r2 is r and r2.viewport_width == 2 * SIZE
        big, _ = r2.render(_raw_scene(sphere))
    # The lower-level pair current() wraps: lock, renderer(size), release().
    with ctx.lock:
        r3 = ctx.renderer(SIZE)
        try:
            again, _ = r3.render(_raw_scene(sphere))
        finally:
            ctx.release()
    assert r3 is r and small.shape == (SIZE, SIZE, 3) and big.shape == (2 * SIZE, 2 * SIZE, 3)
    assert np.array_equal(again, small) and _covered(small)[SIZE // 2, SIZE // 2]


@needs_gl
def test_gl_context_from_other_threads_and_lock(sphere):
    ctx = viz.gl_context()
    with ctx.current(SIZE) as r:
        ref, _ = r.render(_raw_scene(sphere))
    out: dict[str, np.ndarray] = {}

    def raw() -> None:
        with ctx.current(SIZE) as rr:
            out["raw"], _ = rr.render(_raw_scene(sphere))

    t = threading.Thread(target=raw)
    t.start()
    t.join()
    assert np.array_equal(out["raw"], ref)  # the context was released by the main thread

    # While one thread holds the lock, another thread's render waits for it.
    mesh_ref = viz.render_mesh(*sphere, size=SIZE, backend="pyrender")

    def mesh() -> None:
        out["mesh"] = viz.render_mesh(*sphere, size=SIZE, backend="pyrender")

    t = threading.Thread(target=mesh)
    with ctx.lock:
        t.start()
        time.sleep(0.5)
        assert t.is_alive() and "mesh" not in out
    t.join()
    assert np.array_equal(out["mesh"], mesh_ref)


# --------------------------------------------------------------------------- colour maps, grids


def test_error_colormap():
    vals = np.array([0.0, 0.5, 1.0, 2.0, np.nan])
    c = viz.error_colormap(vals, vmax=1.0)
    assert c.shape == (5, 3) and c.dtype == np.float64
    assert (c >= 0).all() and (c <= 1).all()
    assert np.allclose(c[2], c[3])  # clipped at vmax
    assert not np.allclose(c[0], c[1])
    assert np.allclose(c[4], 0.5)  # non-finite -> grey
    auto = viz.error_colormap(torch.tensor([0.0, 1.0, 2.0]))
    assert np.allclose(auto[2], viz.error_colormap(np.array([1.0]), vmax=1.0)[0])
    with pytest.raises(ValueError):
        viz.error_colormap(np.zeros((3, 2)))
    with pytest.raises(ValueError):
        viz.error_colormap(np.zeros(3), cmap="not-a-map")


def test_image_grid_sizes():
    imgs = [np.full((32, 40, 3), 10 * i, dtype=np.uint8) for i in range(5)]
    g = viz.image_grid(imgs, ncols=3, pad=4)
    assert g.shape == (2 * 32 + 3 * 4, 3 * 40 + 4 * 4, 3) and g.dtype == np.uint8
    assert np.all(g[4, 4] == imgs[0][0, 0]) and np.all(g[0, 0] == 255)
    # Second row, first column holds image 3.
    assert np.all(g[4 + 32 + 4, 4] == imgs[3][0, 0])

    lab = viz.image_grid(imgs, ncols=3, labels=[f"img {i}" for i in range(5)], pad=4)
    strip = (lab.shape[0] - 2 * 32 - 3 * 4) // 2
    assert lab.shape[1] == g.shape[1] and strip > 6
    assert lab.shape[0] == 2 * (strip + 32) + 3 * 4
    assert (lab[4 : 4 + strip, 4 : 4 + 40] < 128).any()  # text drawn in the strip

    one_row = viz.image_grid(imgs[:2])
    assert one_row.shape == (32 + 8, 2 * 40 + 12, 3)
    mixed = viz.image_grid([np.zeros((10, 10), np.uint8), np.ones((20, 16, 4), np.float32)], ncols=2, pad=0)
    assert mixed.shape == (20, 32, 3)
    with pytest.raises(ValueError):
        viz.image_grid([])
    with pytest.raises(ValueError):
        viz.image_grid(imgs, ncols=0)
    with pytest.raises(ValueError):
        viz.image_grid(imgs, labels=["a"])
    with pytest.raises(ValueError):
        viz.image_grid(imgs, labels=[str(i) for i in range(5)], label_size=0)


def _ink_rows(strip: np.ndarray) -> int:
    """How many pixel rows of a label strip hold dark (text) pixels."""
    return int((strip.min(axis=(1, 2)) < 128).sum())


def test_image_grid_labels_are_readable():
    # A real TrueType font at the requested size: PIL's bitmap default is ~8 px of ink,
    # unreadable once a notebook scales the figure (issue 14).
    imgs = [np.full((160, 160, 3), 255, dtype=np.uint8)] * 2
    g = viz.image_grid(imgs, labels=["Ag front", "Ag profile"], pad=4)
    strip = g.shape[0] - 160 - 2 * 4
    assert strip >= 16 and _ink_rows(g[4 : 4 + strip, 4 : 4 + 160]) >= 12
    big = viz.image_grid(imgs, labels=["Ag", "Ag"], label_size=24)
    assert big.shape[0] - 160 - 8 > strip
    # "\n" gives a second line: the strip grows by one line height for every label.
    two = viz.image_grid(imgs, labels=["first\nsecond", "one line"], pad=4)
    strip2 = two.shape[0] - 160 - 2 * 4
    assert strip2 > strip + 12
    lower = two[4 + strip : 4 + strip2, 4 : 4 + 160]
    assert (lower < 128).any()  # the second line is drawn below the first
    # A line wider than its tile is cut, never drawn into the neighbour.
    long = viz.image_grid([np.full((40, 40, 3), 255, np.uint8)] * 2, labels=["x" * 60, ""], pad=4)
    assert not (long[:, 4 + 40 + 4 :] < 128).any()


# --------------------------------------------------------------------------- saving, show


def test_save_png_roundtrip_and_bad_image(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    out = viz.save_png(tmp_path / "sub" / "a.png", img)
    assert np.array_equal(np.asarray(Image.open(out)), img)
    viz.save_png(tmp_path / "f.png", img.astype(np.float32) / 255.0)
    assert np.abs(np.asarray(Image.open(tmp_path / "f.png")).astype(int) - img).max() <= 1

    before = sorted(p.name for p in tmp_path.iterdir())
    for bad in (np.zeros((4, 4, 2), np.uint8), np.zeros((4,), np.uint8), np.full((4, 4, 3), 2.0), np.zeros((0, 4, 3))):
        with pytest.raises(ValueError):
            viz.save_png(tmp_path / "bad.png", bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no file, no temp left


def test_save_gif_roundtrip_and_bad_frames(tmp_path):
    from PIL import Image

    frames = [np.full((16, 24, 3), (40 * i, 255 - 40 * i, 80), dtype=np.uint8) for i in range(5)]
    out = viz.save_gif(tmp_path / "t.gif", frames, fps=10)
    with Image.open(out) as im:
        assert im.size == (24, 16) and im.n_frames == 5
        assert im.info.get("duration") == 100
        im.seek(2)
        assert np.abs(np.asarray(im.convert("RGB")).astype(int) - frames[2]).max() <= 8
    with pytest.raises(ValueError):
        viz.save_gif(tmp_path / "bad.gif", [frames[0], np.zeros((8, 8, 3), np.uint8)])
    with pytest.raises(ValueError):
        viz.save_gif(tmp_path / "bad.gif", [])
    with pytest.raises(ValueError):
        viz.save_gif(tmp_path / "bad.gif", frames, fps=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.gif"]


def test_show():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ax = viz.show(np.zeros((10, 12, 3), np.uint8), title="x")
    assert ax.get_title() == "x" and not ax.axison
    fig, ax2 = plt.subplots()
    assert viz.show(np.zeros((10, 12), np.uint8), ax=ax2) is ax2
    plt.close("all")


def test_show_keeps_the_image_pixels():
    # One image pixel per figure pixel and axes without margins: a wide grid is not shrunk
    # (the old 8-inch cap and default subplot margins made 10-view rows ~60 px per tile).
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    image = np.zeros((200, 1400, 3), np.uint8)
    ax = viz.show(image)
    fig = ax.figure
    w, h = fig.get_size_inches() * fig.dpi
    assert (round(w), round(h)) == (1400, 200)
    assert ax.get_position().bounds == pytest.approx((0.0, 0.0, 1.0, 1.0), abs=1e-9)
    huge = viz.show(np.zeros((100, 4000, 3), np.uint8), max_px=1600).figure
    assert round(huge.get_size_inches()[0] * huge.dpi) == 1600
    plt.close("all")


def test_show_colorbar():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ax = viz.show(np.zeros((160, 320, 3), np.uint8), colorbar="error (mm)", vmax=8.0)
    fig = ax.figure
    assert len(fig.axes) == 2
    cax = fig.axes[1]
    assert cax.get_ylabel() == "error (mm)" and cax.get_ylim() == pytest.approx((0.0, 8.0), abs=1e-9)
    # The image keeps its 320 x 160 pixels; the bar is added beside it.
    assert round(ax.get_position().width * fig.get_size_inches()[0] * fig.dpi) == 320
    fig2, ax2 = plt.subplots()
    viz.show(np.zeros((16, 16, 3), np.uint8), ax=ax2, colorbar="weight", vmax=1.0, cmap="viridis")
    assert len(fig2.axes) == 2
    with pytest.raises(ValueError):
        viz.show(np.zeros((16, 16, 3), np.uint8), colorbar="mm")  # no vmax
    with pytest.raises(ValueError):
        viz.show(np.zeros((16, 16, 3), np.uint8), colorbar="mm", vmax=1.0, cmap="not-a-map")
    plt.close("all")
