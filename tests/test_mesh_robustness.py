"""lego.mesh on bad input: degenerate and oversized meshes, broken files, bad indices."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from lego import mesh as M
from lego import remesh as R
from lego import remesh as RM
from lego import sampling as S

# -- fixtures ---------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere() -> tuple[np.ndarray, np.ndarray]:
    ico = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(ico.vertices), np.asarray(ico.faces)


def _with_extra_vertex(v: np.ndarray, f: np.ndarray, at: int, pos) -> tuple[np.ndarray, np.ndarray]:
    """``(v, f)`` with an unreferenced vertex inserted at index ``at``."""
    return np.insert(v, at, pos, axis=0), np.where(f >= at, f + 1, f)


# -- 1. degenerate and oversized meshes --------------------------------------


def test_validate_require_surface_rejects_collapsed_and_zero_area(surface):
    v, f = surface
    with pytest.raises(ValueError, match=f"template: degenerate mesh: all {len(v)} vertices are at one point"):
        M.validate_mesh(0 * v, f, name="template", require_surface=True)
    # Collapsed far from the origin too: the test is relative to the coordinates.
    with pytest.raises(ValueError, match="at one point"):
        M.validate_mesh(0 * v + [3.0, -2.0, 1e4], f, require_surface=True)
    # Spread out but flat in two axes: every face is a segment.
    line = np.c_[np.linspace(0, 1, len(v)), np.zeros(len(v)), np.zeros(len(v))]
    with pytest.raises(ValueError, match=f"total area 0; all {len(f)} faces are collinear or collapsed"):
        M.validate_mesh(line, f, require_surface=True)
    with pytest.raises(ValueError, match="got a point cloud"):
        M.validate_mesh(v, None, require_surface=True)
    # Opt-in: without it a degenerate mesh is still a valid array pair (load/save keep working).
    M.validate_mesh(0 * v, f)


def test_validate_require_surface_is_scale_invariant(surface):
    v, f = surface
    for scale, offset in ((1.0, 0.0), (1e-7, 0.0), (1e5, 0.0), (1.0, 50.0)):
        M.validate_mesh(v * scale + offset, f, require_surface=True)
    M.validate_mesh(v.astype(np.float32), f, require_surface=True)


@pytest.mark.parametrize(
    "call",
    [
        lambda v, f: R.loop_subdivide(v, f, levels=1),
        lambda v, f: R.decimate(v, f, face_count=len(f) // 2),
        lambda v, f: R.remesh_template(v, f, "loop1"),
        lambda v, f: R.remesh_template(v, f, "simplified"),
        lambda v, f: R.closest_point(v, f, np.ones((5, 3))),
        lambda v, f: R.project_to_surface(v, f, np.ones((5, 3))),
        lambda v, f: S.sample_point_cloud(v, f, 10),
    ],
    ids=["loop_subdivide", "decimate", "remesh_loop1", "remesh_simplified", "closest_point",
         "project_to_surface", "sample_point_cloud"],
)
def test_surface_functions_refuse_all_zero_mesh(surface, call):
    # Used to take 16 GB and 49 s in remesh_template("loop1").
    v, f = surface
    with pytest.raises(ValueError, match="degenerate mesh: all .* vertices are at one point"):
        call(np.zeros_like(v), f)


def test_crop_keeps_working_on_a_degenerate_mesh(surface):
    # crop only indexes, so a collapsed mesh is no danger there.
    v, f = surface
    v2, f2, kept = R.crop(np.zeros_like(v), f, np.ones(len(v), bool))
    assert len(f2) == len(f) and not v2.any() and np.array_equal(kept, np.arange(len(v)))


def test_loop_subdivide_size_guard(surface, monkeypatch):
    v, f = surface
    v2, f2 = R.loop_subdivide(v, f, levels=2)
    assert len(f2) == 16 * len(f)
    # The estimate is exact: a limit one below the real output refuses, the real output passes.
    monkeypatch.setattr(RM, "MAX_SUBDIVIDED_VERTS", len(v2))
    assert R.loop_subdivide(v, f, levels=2)[0].shape == v2.shape
    monkeypatch.setattr(RM, "MAX_SUBDIVIDED_VERTS", len(v2) - 1)
    msg = f"loop2 of {len(v):,} vertices would make {len(v2):,} vertices; lego supports at most {len(v2) - 1:,}"
    with pytest.raises(ValueError, match=msg) as info:
        R.loop_subdivide(v, f, levels=2)
    assert "decimate first" in str(info.value)
    with pytest.raises(ValueError, match="loop2 of"):
        R.remesh_template(v, f, "loop2")
    assert len(R.remesh_template(v, f, "loop1")[1]) == 4 * len(f)  # loop1 is under the limit


def test_loop2_of_a_flame_sized_mesh_is_supported():
    # FLAME has 5,023 vertices and 9,976 faces, open at the neck; this half sphere is a bit larger.
    ico = trimesh.creation.icosphere(subdivisions=5)
    v, f, _ = R.crop(ico.vertices, ico.faces, ico.vertices[:, 2] > -0.05)
    assert len(v) > 5023 and len(f) > 9976
    v2, f2 = R.loop_subdivide(v, f, levels=2)
    assert len(f2) == 16 * len(f) and len(v2) < R.MAX_SUBDIVIDED_VERTS / 4


def test_closest_point_chunks_bound_candidate_memory(sphere, monkeypatch):
    v, f = sphere
    rng = np.random.default_rng(0)
    dirs = rng.standard_normal((400, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # Near queries have a handful of candidate faces, far ones (10x the radius) all of them.
    pts = dirs * np.where(np.arange(400) % 4 == 0, 10.0, rng.uniform(0.95, 1.05, 400))[:, None]
    ref_close, ref_dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), pts)

    budget = 4 * len(f)
    monkeypatch.setattr(RM, "MAX_CLOSEST_POINT_PAIRS", budget)
    real = trimesh.proximity.closest_point
    pairs = []

    def spy(mesh, query):
        pairs.append(sum(map(len, trimesh.proximity.nearby_faces(mesh, query))))
        return real(mesh, query)

    monkeypatch.setattr(trimesh.proximity, "closest_point", spy)
    closest, fid, bary, dist = R.closest_point(v, f, pts)
    assert len(pairs) > 1 and max(pairs) <= budget
    np.testing.assert_allclose(closest, ref_close, atol=1e-9)
    np.testing.assert_allclose(dist, ref_dist, atol=1e-9)
    np.testing.assert_allclose(closest, np.einsum("pk,pkd->pd", bary, v[f[fid]]), atol=1e-12)


def test_closest_point_refuses_non_finite_queries(sphere):
    pts = np.zeros((4, 3))
    pts[2, 1] = np.nan
    with pytest.raises(ValueError, match="1 query points are NaN/inf"):
        R.closest_point(*sphere, pts)


# -- 2. coordinates beyond float32 ------------------------------------------


def test_load_refuses_coordinates_beyond_float32(tmp_path):
    obj = tmp_path / "huge.obj"
    obj.write_text("v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="huge.obj: 1 vertices have coordinates beyond the float32 range"):
        M.load_mesh(obj)
    ply = tmp_path / "huge.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
                   "property double z\nend_header\n0 0 0\n0 -2e40 0\n0 1 0\n")
    with pytest.raises(ValueError, match="float32 range"):
        M.load_mesh(ply)
    # Large but representable is fine.
    obj.write_text("v 0 0 0\nv 3e38 0 0\nv 0 1 0\nf 1 2 3\n")
    assert M.load_mesh(obj).verts[1, 0] == np.float32(3e38)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_save_refuses_coordinates_beyond_float32(tmp_path, sphere, suffix):
    v, f = sphere
    v = v.copy()
    v[7] = [0.0, 1e39, 0.0]
    with pytest.raises(ValueError, match="first at index 7; rescale the mesh"):
        M.save_mesh(tmp_path / f"huge{suffix}", v, f)
    assert not any(tmp_path.iterdir())


# -- 3. OBJ face indices ----------------------------------------------------

_QUAD = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"


@pytest.mark.parametrize(
    ("faces", "line"),
    [("f 0 1 2\n", 5), ("f 1 2 3\nf 1 0 2\n", 6), ("f 1/1 2/2 3/3\nf 2/1 0/2 4/3\n", 6), ("f 1 2 3\nf 0//1 2//1 3//1\n", 6)],
)
def test_obj_face_index_zero_is_refused(tmp_path, faces, line):
    path = tmp_path / "zero.obj"
    path.write_text(_QUAD + faces)
    with pytest.raises(ValueError, match=f"zero.obj: line {line}: face index 0 is illegal in OBJ"):
        M.load_mesh(path)


def test_obj_negative_and_multi_digit_indices_still_load(tmp_path):
    path = tmp_path / "ok.obj"
    # -1 is the last vertex so far; 10 and 20 contain zeros; a commented-out face is no face.
    verts = "".join(f"v {i} {i * i % 7} {i % 3}\n" for i in range(20))
    path.write_text(verts + "f -3 -2 -1\n# f 0 1 2\nf 10 20 1\nf 1/10 2/20 3/30\n")
    m = M.load_mesh(path)
    assert m.faces.tolist() == [[17, 18, 19], [9, 19, 0], [0, 1, 2]]


# -- 4. truncated PLY -------------------------------------------------------


def test_truncated_ascii_ply_is_refused(tmp_path, sphere):
    v, f = sphere
    text = trimesh.exchange.ply.export_ply(trimesh.Trimesh(v, f, process=False), encoding="ascii").decode()
    header, body = text.split("end_header\n")
    rows = body.splitlines()
    cases = {
        "few_verts.ply": (rows[: len(v) - 10], f"header declares {len(v)} vertices, file holds {len(v) - 10}"),
        "few_faces.ply": (rows[: len(v) + 5], f"header declares {len(f)} faces, file holds 5"),
    }
    for name, (kept, msg) in cases.items():
        (tmp_path / name).write_text(header + "end_header\n" + "\n".join(kept) + "\n")
        with pytest.raises(ValueError, match=f"{name}: {msg}"):
            M.load_mesh(tmp_path / name)
    # A point cloud body that stops early, too.
    (tmp_path / "cloud.ply").write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n")
    with pytest.raises(ValueError, match="header declares 4 vertices, file holds 2"):
        M.load_mesh(tmp_path / "cloud.ply")


def test_ply_polygons_are_not_mistaken_for_missing_faces(tmp_path):
    # One declared quad becomes two triangles: more faces than declared is fine.
    path = tmp_path / "quad.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    m = M.load_mesh(path)
    assert m.n_verts == 4 and m.n_faces == 2


# -- 5. torch face indices ----------------------------------------------------


@pytest.mark.parametrize("fn", [M.face_areas, M.face_normals, M.vertex_normals])
def test_torch_geometry_rejects_bad_face_indices(sphere, fn):
    v, f = torch.tensor(sphere[0]), torch.tensor(sphere[1])
    bad = f.clone()
    bad[3, 1] = -1  # would silently wrap to the last vertex
    with pytest.raises(ValueError, match="negative vertex index -1"):
        fn(v, bad)
    bad[3, 1] = len(v)
    with pytest.raises(ValueError, match=f"face index {len(v)} out of range for {len(v)} vertices"):
        fn(v[None].repeat(2, 1, 1), bad)
    assert fn(v, f).shape[0] in (len(f), len(v))


# -- 6. unreferenced vertices in loop subdivision --------------------------


@pytest.mark.parametrize("levels", [1, 2])
def test_loop_subdivide_keeps_unreferenced_vertex(sphere, levels):
    v, f = sphere
    ref_v, ref_f = R.loop_subdivide(v, f, levels=levels)
    at, pos = 10, [7.0, 8.0, 9.0]
    v2, f2 = R.loop_subdivide(*_with_extra_vertex(v, f, at, pos), levels=levels)
    assert len(v2) == len(ref_v) + 1
    np.testing.assert_array_equal(v2[at], pos)  # untouched, at its index
    np.testing.assert_allclose(np.delete(v2, at, axis=0), ref_v, atol=1e-12)
    assert at not in f2
    np.testing.assert_array_equal(np.where(f2 > at, f2 - 1, f2), ref_f)


def test_remesh_template_loop1_with_unreferenced_vertex(surface):
    v, f = _with_extra_vertex(*surface, len(surface[0]), [0.0, 0.0, 5.0])
    nv, nf, fid, bary = R.remesh_template(v, f, "loop1")
    assert len(nf) == 4 * len(f) and len(nv) == len(v) + len(trimesh.Trimesh(v, f, process=False).edges_unique)
    np.testing.assert_allclose(nv, np.einsum("pk,pkd->pd", bary, v[f[fid]]), atol=1e-12)


# -- 7. decimation that keeps no surface --------------------------------------


def test_decimate_refuses_all_degenerate_result():
    box = trimesh.creation.box()
    # A real box plus a cluster of 24 faces collapsed to one point: the decimator
    # removes the box first and keeps only zero-area faces.
    v = np.r_[box.vertices, np.full((72, 3), 5.0)]
    f = np.r_[box.faces, len(box.vertices) + np.arange(72).reshape(-1, 3)]
    M.validate_mesh(v, f, require_surface=True)  # the input itself has area
    with pytest.raises(ValueError, match=r"decimate: face_count=4 gave \d+ faces, all of zero area"):
        R.decimate(v, f, face_count=4)
    # A result that keeps some area is still returned.
    v2, f2 = R.decimate(v, f, face_count=30)
    assert trimesh.triangles.area(v2[f2]).sum() > 1.0


# -- 8. point clouds where faces are needed ---------------------------------


def test_face_functions_refuse_point_clouds(sphere):
    v, _ = sphere
    with pytest.raises(ValueError, match="crop input: no faces where faces are needed; got a point cloud"):
        R.crop(v, None, np.ones(len(v), bool))
    with pytest.raises(ValueError, match="got a point cloud"):
        R.crop_sphere(v, None, [0, 0, 0], 1.0)
    with pytest.raises(ValueError, match="vertex_face_barycentrics needs faces; got a point cloud"):
        R.vertex_face_barycentrics(None, len(v))
    with pytest.raises(ValueError, match="got 0 faces"):
        R.crop(v, np.zeros((0, 3), np.int64), np.ones(len(v), bool))
