"""lego.mesh: differentiable geometry against trimesh, IO, remeshing, proximity."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from lego import mesh as M
from lego import remesh as R
from lego import sampling as S
from lego.sampling import SurfaceSamples

# -- real meshes ------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2)


@pytest.fixture(scope="module")
def cylinder() -> trimesh.Trimesh:
    # Cap and side triangles differ in area by ~2x: a mesh where area weighting matters.
    return trimesh.creation.cylinder(radius=1.0, height=2.0, sections=24)


def _meshes(sphere, cylinder, surface):
    return [
        (np.asarray(sphere.vertices), np.asarray(sphere.faces)),
        (np.asarray(cylinder.vertices), np.asarray(cylinder.faces)),
        surface,
    ]


def _tm(v, f) -> trimesh.Trimesh:
    return trimesh.Trimesh(v, f, process=False)


def _diag(v: np.ndarray) -> float:
    return float(np.linalg.norm(v.max(0) - v.min(0)))


# -- differentiable geometry ------------------------------------------------


def test_areas_and_normals_match_trimesh(sphere, cylinder, surface):
    for v, f in _meshes(sphere, cylinder, surface):
        tm = _tm(v, f)
        vt, ft = torch.tensor(v), torch.tensor(f)
        np.testing.assert_allclose(M.face_areas(vt, ft).numpy(), tm.area_faces, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(M.face_normals(vt, ft).numpy(), tm.face_normals, atol=1e-10)


def test_vertex_normals_are_area_weighted(sphere, cylinder, surface):
    for v, f in _meshes(sphere, cylinder, surface):
        tm = _tm(v, f)
        expected = np.zeros_like(v)
        weighted = tm.face_normals * tm.area_faces[:, None]
        for k in range(3):
            np.add.at(expected, f[:, k], weighted)
        expected /= np.linalg.norm(expected, axis=1, keepdims=True)
        got = M.vertex_normals(torch.tensor(v), torch.tensor(f)).numpy()
        np.testing.assert_allclose(got, expected, atol=1e-10)
        np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)


def test_sphere_normals_point_outward(sphere):
    n = M.vertex_normals(torch.tensor(sphere.vertices), torch.tensor(sphere.faces)).numpy()
    radial = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    assert (np.sum(n * radial, axis=1) > 0.99).all()


def test_batched_shapes_and_values(surface):
    v, f = surface
    vt = torch.tensor(v, dtype=torch.float32)
    ft = torch.tensor(f)
    batch = torch.stack([vt, 2.0 * vt, vt + 1.0])
    assert M.face_areas(batch, ft).shape == (3, len(f))
    assert M.face_normals(batch, ft).shape == (3, len(f), 3)
    assert M.vertex_normals(batch, ft).shape == (3, len(v), 3)
    for b in range(3):
        torch.testing.assert_close(M.face_areas(batch, ft)[b], M.face_areas(batch[b], ft))
        torch.testing.assert_close(M.vertex_normals(batch, ft)[b], M.vertex_normals(batch[b], ft))
    torch.testing.assert_close(M.face_areas(batch, ft)[1], 4.0 * M.face_areas(vt, ft))
    # Nested batch dimensions work too.
    assert M.vertex_normals(batch[None], ft).shape == (1, 3, len(v), 3)


def test_gradcheck_float64():
    ico = trimesh.creation.icosphere(subdivisions=0)
    rng = np.random.default_rng(0)
    v = torch.tensor(ico.vertices + 0.05 * rng.standard_normal(ico.vertices.shape), requires_grad=True)
    f = torch.tensor(ico.faces)
    assert torch.autograd.gradcheck(lambda x: M.face_areas(x, f), (v,))
    assert torch.autograd.gradcheck(lambda x: M.face_normals(x, f), (v,))
    assert torch.autograd.gradcheck(lambda x: M.vertex_normals(x, f), (v,))
    assert torch.autograd.gradcheck(lambda x: M.face_areas(x, f), (v[None].repeat(2, 1, 1).detach().requires_grad_(),))


def test_degenerate_faces_give_no_nan():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 5, 5]], requires_grad=True)
    f = torch.tensor([[0, 1, 2], [0, 1, 3], [0, 0, 0]])  # collinear and collapsed
    areas = M.face_areas(v, f)
    normals = M.face_normals(v, f)
    vn = M.vertex_normals(v, f)  # vertex 4 is unused
    assert torch.isfinite(areas).all() and torch.isfinite(normals).all() and torch.isfinite(vn).all()
    assert areas[1] == 0 and areas[2] == 0
    assert torch.equal(normals[2], torch.zeros(3))
    (areas.sum() + normals.sum() + vn.sum()).backward()
    assert torch.isfinite(v.grad).all()


# -- validation and the container -------------------------------------------


@pytest.mark.parametrize(
    ("verts", "faces", "kwargs", "match"),
    [
        (np.zeros((0, 3)), None, {}, "empty"),
        (np.zeros((4, 2)), None, {}, "shape"),
        (np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), {}, "non-finite"),
        (np.array([[0, 0, 0], [np.inf, 0, 0], [0, 1, 0]]), None, {}, "non-finite"),
        (np.eye(3), np.array([[0, 1, 3]]), {}, "out of range"),
        (np.eye(3), np.array([[0, -1, 2]]), {}, "negative"),
        (np.eye(3), np.array([[0, 1, 2, 0]]), {}, "faces must have shape"),
        (np.eye(3), np.array([[0.0, 1, 2]]), {}, "integer"),
        (np.eye(3), None, {"require_faces": True}, "no faces where faces are needed"),
        (np.eye(3), np.zeros((0, 3), np.int64), {"require_faces": True}, "no faces"),
    ],
)
def test_validate_mesh_errors(verts, faces, kwargs, match):
    with pytest.raises(ValueError, match=match):
        M.validate_mesh(verts, faces, name="thing", **kwargs)
    with pytest.raises(ValueError, match="thing"):
        M.validate_mesh(verts, faces, name="thing", **kwargs)


def test_validate_mesh_accepts_good_input(sphere):
    M.validate_mesh(sphere.vertices, sphere.faces, require_faces=True)
    M.validate_mesh(torch.tensor(sphere.vertices), torch.tensor(sphere.faces))
    M.validate_mesh(sphere.vertices)  # point cloud


def test_mesh_dataclass(sphere):
    m = M.Mesh(sphere.vertices, torch.tensor(sphere.faces, dtype=torch.int32))
    assert m.verts.dtype == np.float32 and m.faces.dtype == np.int64
    assert (m.n_verts, m.n_faces) == (len(sphere.vertices), len(sphere.faces))
    tm = m.to_trimesh()
    assert isinstance(tm, trimesh.Trimesh) and np.array_equal(tm.faces, sphere.faces)
    pc = M.Mesh(sphere.vertices)
    assert pc.n_faces == 0 and pc.is_point_cloud
    assert isinstance(pc.to_trimesh(), trimesh.PointCloud)


# -- IO ---------------------------------------------------------------------


def _shuffled(sphere):
    """A mesh whose vertex order is not trimesh's, so order preservation is visible."""
    perm = np.random.default_rng(1).permutation(len(sphere.vertices))
    inv = np.argsort(perm)
    return sphere.vertices[perm], inv[sphere.faces]


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_round_trip_keeps_order_and_faces(tmp_path, sphere, suffix):
    v, f = _shuffled(sphere)
    path = M.save_mesh(tmp_path / f"m{suffix}", v, f)
    m = M.load_mesh(path)
    assert m.verts.dtype == np.float32 and m.faces.dtype == np.int64
    np.testing.assert_allclose(m.verts, v, atol=1e-6)
    assert np.array_equal(m.faces, f)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"m{suffix}"]  # no temp files left


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_round_trip_keeps_unreferenced_vertices(tmp_path, suffix):
    # trimesh's OBJ reader drops these unless maintain_order=True.
    v = np.array([[0.0, 0, 0], [9, 9, 9], [1, 0, 0], [0, 1, 0]])
    f = np.array([[0, 2, 3]])
    m = M.load_mesh(M.save_mesh(tmp_path / f"u{suffix}", v, f))
    np.testing.assert_allclose(m.verts, v, atol=1e-6)
    assert np.array_equal(m.faces, f)


def test_round_trip_torch_input(tmp_path, surface):
    v, f = surface
    m = M.load_mesh(M.save_mesh(tmp_path / "head.ply", torch.tensor(v), torch.tensor(f)))
    np.testing.assert_allclose(m.verts, v, atol=1e-6 * _diag(v))
    assert np.array_equal(m.faces, f)


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_point_cloud_round_trip(tmp_path, sphere, suffix):
    v, _ = _shuffled(sphere)
    m = M.load_mesh(M.save_mesh(tmp_path / f"pc{suffix}", v))
    assert m.faces is None and m.n_faces == 0
    np.testing.assert_allclose(m.verts, v, atol=1e-6)


def test_glb_scene_is_concatenated(tmp_path):
    a = trimesh.creation.icosphere(subdivisions=1)
    b = trimesh.creation.box()
    b.apply_translation([3.0, 0, 0])
    trimesh.Scene([a, b]).export(tmp_path / "scene.glb")
    m = M.load_mesh(tmp_path / "scene.glb")
    assert m.n_verts == len(a.vertices) + len(b.vertices)
    assert m.n_faces == len(a.faces) + len(b.faces)
    assert m.verts[:, 0].max() == pytest.approx(3.5, abs=1e-6)  # transform applied


def test_load_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        M.load_mesh(tmp_path / "nope.obj")


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("empty.ply", b"", "empty"),
        ("empty.obj", b"", "empty"),
        ("comments.obj", b"# nothing here\n", "no vertices"),
        ("garbage.obj", bytes(np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8)), "could not parse|no vertices"),  # trimesh decodes garbage when charset_normalizer is installed
        ("garbage.ply", bytes(np.random.default_rng(1).integers(0, 256, 2000, dtype=np.uint8)), "could not parse"),
        ("garbage.glb", bytes(np.random.default_rng(2).integers(0, 256, 2000, dtype=np.uint8)), "could not parse"),
        ("nan.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
        ("mesh.stl", b"solid x\nendsolid x\n", "unsupported"),
    ],
)
def test_load_bad_files(tmp_path, name, content, match):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=match) as info:
        M.load_mesh(path)
    assert name in str(info.value)


@pytest.mark.parametrize(
    ("verts", "faces", "match"),
    [
        (np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), "non-finite"),
        (np.eye(3), np.array([[0, 1, 7]]), "out of range"),
        (np.zeros((0, 3)), None, "empty"),
    ],
)
@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_save_bad_mesh_writes_nothing(tmp_path, verts, faces, match, suffix):
    with pytest.raises(ValueError, match=match):
        M.save_mesh(tmp_path / "sub" / f"bad{suffix}", verts, faces)
    assert not (tmp_path / "sub").exists() or not any((tmp_path / "sub").iterdir())


def test_save_replaces_existing_file(tmp_path, sphere):
    path = tmp_path / "m.ply"
    M.save_mesh(path, sphere.vertices, sphere.faces)
    M.save_mesh(path, sphere.vertices[:3], np.array([[0, 1, 2]]))
    assert M.load_mesh(path).n_verts == 3


def test_save_unsupported_suffix(tmp_path, sphere):
    with pytest.raises(ValueError, match="unsupported"):
        M.save_mesh(tmp_path / "m.xyz", sphere.vertices, sphere.faces)
    assert not any(tmp_path.iterdir())


# -- remeshing --------------------------------------------------------------


def test_loop_counts_closed(sphere):
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    for _ in range(2):
        n_edges = len(_tm(v, f).edges_unique)
        v2, f2 = R.loop_subdivide(v, f, levels=1)
        assert len(v2) == len(v) + n_edges and len(f2) == 4 * len(f)
        v, f = v2, f2
    v3, f3 = R.loop_subdivide(sphere.vertices, sphere.faces, levels=2)
    assert v3.shape == v.shape and len(f3) == 16 * len(sphere.faces)
    assert _tm(v3, f3).is_watertight


def test_loop_counts_open(surface):
    v, f = surface
    assert not _tm(v, f).is_watertight  # the boundary case is what we want to exercise
    n_edges = len(_tm(v, f).edges_unique)
    v1, f1 = R.loop_subdivide(v, f, levels=1)
    assert len(v1) == len(v) + n_edges and len(f1) == 4 * len(f)
    assert R.loop_subdivide(v, f, levels=0)[0].shape == v.shape


def test_decimate_face_count(sphere, surface):
    big = trimesh.creation.icosphere(subdivisions=4)
    for v, f in [(big.vertices, big.faces), surface]:
        target = len(f) // 5
        v2, f2 = R.decimate(v, f, face_count=target)
        assert abs(len(f2) - target) <= 0.1 * target
        M.validate_mesh(v2, f2, require_faces=True)
        assert len(np.unique(f2)) == len(v2)  # no unreferenced vertices


def test_decimate_vertex_count(surface):
    big = trimesh.creation.icosphere(subdivisions=4)
    for v, f in [(big.vertices, big.faces), surface]:
        for target in (len(v) // 4, len(v) // 10):
            v2, _ = R.decimate(v, f, vertex_count=target)
            assert abs(len(v2) - target) <= 0.1 * target, (len(v), target, len(v2))


def test_decimate_bad_targets(sphere):
    v, f = sphere.vertices, sphere.faces
    for kwargs in ({"face_count": len(f)}, {"face_count": 3}, {"vertex_count": len(v)}, {"vertex_count": 2}, {},
                   {"face_count": 10, "vertex_count": 10}):
        with pytest.raises(ValueError, match="decimate"):
            R.decimate(v, f, **kwargs)


def test_crop(sphere):
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    mask = v[:, 2] > 0.2
    v2, f2, kept = R.crop(v, f, mask)
    assert np.array_equal(v2, v[kept]) and mask[kept].all()
    assert np.array_equal(kept, np.sort(kept))  # relative order kept
    M.validate_mesh(v2, f2, require_faces=True)
    assert len(np.unique(f2)) == len(v2)
    # Every kept face maps back to an original face with all corners in the mask.
    original = {tuple(t) for t in f[mask[f].all(axis=1)]}
    assert {tuple(t) for t in kept[f2]} == original
    # An index array means the same as the mask.
    assert np.array_equal(R.crop(v, f, np.flatnonzero(mask))[1], f2)
    v3, f3, kept3 = R.crop_sphere(v, f, center=[0, 0, 1], radius=0.8)
    assert (np.linalg.norm(v3 - [0, 0, 1], axis=1) <= 0.8).all() and len(f3) > 0


def test_sample_point_cloud(surface):
    v, f = surface
    p, fid, bary = S.sample_point_cloud(v, f, 500, seed=3)
    assert p.shape == (500, 3) and fid.shape == (500,) and bary.shape == (500, 3)
    np.testing.assert_allclose(p, np.einsum("pk,pkd->pd", bary, v[f[fid]]), atol=1e-12)
    p2, fid2, _ = S.sample_point_cloud(v, f, 500, seed=3)
    assert np.array_equal(p, p2) and np.array_equal(fid, fid2)
    assert not np.array_equal(S.sample_point_cloud(v, f, 500, seed=4)[1], fid)
    assert R.closest_point(v, f, p)[3].max() < 1e-9 * _diag(v)


# -- proximity --------------------------------------------------------------


def test_closest_point(sphere):
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    rng = np.random.default_rng(0)
    dirs = rng.standard_normal((300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts = dirs * rng.uniform(0.3, 2.0, (300, 1))
    closest, fid, bary, dist = R.closest_point(v, f, pts)
    ref, ref_dist, _ = trimesh.proximity.closest_point(_tm(v, f), pts)
    np.testing.assert_allclose(closest, ref, atol=1e-9)
    np.testing.assert_allclose(dist, ref_dist, atol=1e-9)
    assert (bary >= 0).all()
    np.testing.assert_allclose(bary.sum(1), 1.0)
    np.testing.assert_allclose(closest, np.einsum("pk,pkd->pd", bary, v[f[fid]]), atol=1e-12)
    # A surface point is its own closest point.
    on = v[f[:50]].mean(axis=1)
    _, fid_on, _, d_on = R.closest_point(v, f, on)
    assert d_on.max() < 1e-12 and np.array_equal(fid_on, np.arange(50))


def test_one_ring_closest_point_agrees_with_the_exact_one(surface):
    from lego.remesh import ClosestPointIndex, OneRingClosestPoint

    v, f = surface
    rng = np.random.default_rng(0)
    normals = _tm(v, f).vertex_normals
    # Queries 0-2 mm off the template, along and across the surface: what a fit sees.
    pts = v + normals * rng.uniform(-2e-3, 2e-3, (len(v), 1)) + 5e-4 * rng.standard_normal(v.shape)
    moved = v + 1e-3 * np.sin(v * 40.0)  # the matcher is built once, the vertices may move
    ring = OneRingClosestPoint(f, len(v))
    for surface_verts in (v, moved):
        closest, fid, bary, dist = ring.query(surface_verts, pts)
        _, _, _, exact = ClosestPointIndex(surface_verts, f).query(pts)
        # Measured: 89 % of queries agree to 1e-9 m; the rest differ by at most 22 um, the ring's
        # point being the closer one as often as not (trimesh's candidate search is not exact either).
        gap = np.abs(dist - exact)
        assert gap.mean() < 1e-5 and gap.max() < 2e-4 and np.mean(gap < 1e-9) > 0.8
        np.testing.assert_allclose(closest, np.einsum("pk,pkd->pd", bary, surface_verts[f[fid]]), atol=1e-12)
        np.testing.assert_allclose(dist, np.linalg.norm(pts - closest, axis=1), atol=1e-12)
    with pytest.raises(ValueError, match="verts must be"):
        ring.query(v[:-1], pts)
    with pytest.raises(ValueError, match="NaN"):
        ring.query(v, np.full((2, 3), np.nan))
    assert ring.query(v, np.zeros((0, 3)))[1].shape == (0,)
    with pytest.raises(ValueError, match="faces must be"):
        OneRingClosestPoint(f, len(v) - 5)


def test_project_to_surface_round_trip(surface):
    v, f = surface
    p, _, _ = S.sample_point_cloud(v, f, 300, seed=0)
    fid, bary = R.project_to_surface(v, f, p)
    back = SurfaceSamples(torch.tensor(fid), torch.tensor(bary)).evaluate(torch.tensor(v), torch.tensor(f))
    np.testing.assert_allclose(back.numpy(), p, atol=1e-6 * _diag(v))


@pytest.mark.parametrize("kind", R.REMESH_KINDS)
def test_remesh_template_on_surface(surface, kind):
    v, f = surface
    nv, nf, fid, bary = R.remesh_template(v, f, kind)
    M.validate_mesh(nv, nf, require_faces=True)
    assert fid.shape == (len(nv),) and bary.shape == (len(nv), 3)
    assert (bary >= 0).all()
    np.testing.assert_allclose(bary.sum(1), 1.0)
    # On the original surface...
    assert R.closest_point(v, f, nv)[3].max() < 1e-6 * _diag(v)
    # ...and exactly what evaluating (face_id, bary) on the template gives.
    ev = SurfaceSamples(torch.tensor(fid), torch.tensor(bary)).evaluate(torch.tensor(v), torch.tensor(f))
    np.testing.assert_allclose(nv, ev.numpy(), atol=1e-6 * _diag(v))
    expected_verts = {
        "original": len(v),
        "loop1": len(v) + len(_tm(v, f).edges_unique),
        "loop2": None,
        "simplified": len(v) // 4,
    }[kind]
    if kind == "original":
        assert np.array_equal(nv, v) and np.array_equal(nf, f)
    elif kind == "loop2":
        assert len(nf) == 16 * len(f)
    elif kind == "simplified":
        assert abs(len(nv) - expected_verts) <= 0.1 * expected_verts
    else:
        assert len(nv) == expected_verts


def test_remesh_template_unknown_kind(surface):
    with pytest.raises(ValueError, match="original, loop1, loop2, simplified"):
        R.remesh_template(*surface, "loop3")
