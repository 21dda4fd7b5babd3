"""lego.sampling: SIMS area uniformity, barycentric evaluation, vertex and hybrid samplers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
import torch
import trimesh

from lego.sampling import (
    SAMPLERS,
    SurfaceSamples,
    band_fractions,
    equal_area_bands,
    hybrid,
    make_sampler,
    sims,
    vertex_samples,
)

# -- real meshes (same fallback logic as test_mesh) ---------------------------


@pytest.fixture(scope="module")
def cylinder() -> tuple[np.ndarray, np.ndarray]:
    # Cap and side triangles differ in area by ~2x, so area weighting is visible.
    c = trimesh.creation.cylinder(radius=1.0, height=2.0, sections=24)
    return np.asarray(c.vertices), np.asarray(c.faces, dtype=np.int64)


# -- area uniformity (the point of SIMS) ------------------------------------


def _area_bin_pvalue(face_id: np.ndarray, areas: np.ndarray, k: int = 8) -> float:
    """Chi-square p-value that samples fall in face-area bins in proportion to bin area.

    Faces are sorted by area and split into ``k`` groups of equal face count, so
    the groups' area fractions differ whenever face areas do: a sampler that
    picks faces uniformly instead of by area puts ~1/k of the samples in each.
    """
    bins = np.empty(len(areas), dtype=np.int64)
    bins[np.argsort(areas, kind="stable")] = np.arange(len(areas)) * k // len(areas)
    observed = np.bincount(bins[face_id], minlength=k)
    expected = np.bincount(bins, weights=areas, minlength=k) / areas.sum() * len(face_id)
    return float(scipy.stats.chisquare(observed, expected).pvalue)


@pytest.mark.parametrize("which", ["cylinder", "surface"])
def test_sims_is_area_uniform(which, cylinder, surface):
    v, f = cylinder if which == "cylinder" else surface
    areas = trimesh.Trimesh(v, f, process=False).area_faces
    s = sims(v, f, 20_000, generator=0)
    assert _area_bin_pvalue(s.face_id.numpy(), areas) > 1e-3


def test_uniform_over_faces_fails_the_same_test(cylinder):
    """Negative control: the chi-square test really detects ignoring face areas."""
    v, f = cylinder
    areas = trimesh.Trimesh(v, f, process=False).area_faces
    assert areas.max() / areas.min() > 1.5
    wrong = torch.randint(0, len(f), (20_000,), generator=torch.Generator().manual_seed(0)).numpy()
    assert _area_bin_pvalue(wrong, areas) < 1e-3


def test_sims_bary_inside_and_uniform_on_triangle(surface):
    v, f = surface
    s = sims(v, f, 20_000, generator=1)
    bary = s.bary.double().numpy()
    assert s.bary.dtype == torch.float32 and s.face_id.dtype == torch.int64
    assert (bary >= 0).all() and (bary <= 1).all()
    np.testing.assert_allclose(bary.sum(1), 1.0, atol=1e-6)
    # Uniform on a triangle: every coordinate b has P(b <= t) = 1 - (1 - t)^2.
    for k in range(3):
        assert scipy.stats.kstest(bary[:, k], lambda t: 1 - (1 - t) ** 2).pvalue > 1e-3
    # Negative control: normalising two uniforms is not uniform on the triangle.
    r = np.random.default_rng(0).random((20_000, 3))
    naive = r / r.sum(1, keepdims=True)
    assert scipy.stats.kstest(naive[:, 0], lambda t: 1 - (1 - t) ** 2).pvalue < 1e-3


def test_sims_counts_and_types(surface):
    v, f = surface
    s = sims(v, f)
    assert len(s) == 4 * len(v) and s.kind == "sims"
    assert len(sims(v, f, 123)) == 123
    assert (s.face_id >= 0).all() and (s.face_id < len(f)).all()
    with pytest.raises(ValueError, match="positive"):
        sims(v, f, 0)


def test_samplers_are_reproducible(surface):
    v, f = surface
    for sampler in (sims, hybrid):
        a, b = sampler(v, f, generator=7), sampler(v, f, generator=torch.Generator().manual_seed(7))
        assert torch.equal(a.face_id, b.face_id) and torch.equal(a.bary, b.bary)
        c = sampler(v, f, generator=8)
        assert not torch.equal(a.bary, c.bary)
    with pytest.raises(TypeError, match="generator"):
        sims(v, f, generator="seven")


def test_zero_area_mesh_is_an_error():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    with pytest.raises(ValueError, match="area"):
        sims(v, np.array([[0, 1, 2]]))


# -- evaluate -----------------------------------------------------------------


def test_evaluate_batch_equals_manual(surface):
    v, f = surface
    s = sims(v, f, 500, generator=2)
    vt = torch.tensor(v, dtype=torch.float32)
    ft = torch.tensor(f)
    batch = torch.stack([vt, vt * 1.5, vt + torch.tensor([0.1, 0.0, -0.2])])
    out = s.evaluate(batch, ft)
    assert out.shape == (3, 500, 3) and out.dtype == torch.float32
    for b in range(3):
        manual = torch.zeros(500, 3)
        for k in range(3):
            manual += s.bary[:, k : k + 1] * batch[b][ft[s.face_id, k]]
        torch.testing.assert_close(out[b], manual)
        torch.testing.assert_close(s.evaluate(batch[b], ft), out[b])


def test_evaluate_is_differentiable(surface):
    v, f = surface
    s = sims(v, f, 300, generator=3)
    vt = torch.tensor(v, requires_grad=True)
    s.evaluate(vt, torch.tensor(f))[:, 0].sum().backward()
    # d(sum of x)/d(vertex x) is the total weight each vertex gets from the samples.
    weight = torch.zeros(len(v), dtype=torch.float64)
    weight.index_add_(0, torch.tensor(f)[s.face_id].reshape(-1), s.bary.double().reshape(-1))
    torch.testing.assert_close(vt.grad[:, 0], weight, rtol=1e-6, atol=1e-6)
    assert (vt.grad[:, 1:] == 0).all()


def test_evaluate_rejects_faces_from_another_mesh(surface):
    v, f = surface
    s = sims(v, f, 100, generator=4)
    with pytest.raises(ValueError, match="faces"):
        s.evaluate(torch.tensor(v), torch.tensor(f[: int(s.face_id.max())]))


def test_surface_samples_validation_and_device():
    with pytest.raises(ValueError, match="bary"):
        SurfaceSamples(torch.zeros(4, dtype=torch.long), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="face_id"):
        SurfaceSamples(torch.zeros(4, 1, dtype=torch.long), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="integer"):
        SurfaceSamples(torch.zeros(4), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="negative"):
        SurfaceSamples(torch.tensor([0, -1]), torch.zeros(2, 3))
    s = SurfaceSamples(np.array([0, 2]), np.full((2, 3), 1 / 3), "custom")
    assert len(s) == 2 and s.face_id.dtype == torch.int64 and s.bary.dtype == torch.float32
    moved = s.to("cpu")
    assert moved.device.type == "cpu" and moved.kind == "custom" and moved.max_face_id == 2
    assert len(SurfaceSamples(torch.zeros(0, dtype=torch.long), torch.zeros(0, 3))) == 0


# -- vertex and hybrid samplers ---------------------------------------------


def test_vertex_samples_reproduce_vertices_exactly(surface):
    v, f = surface
    for vt in (torch.tensor(v), torch.tensor(v, dtype=torch.float32)):
        s = vertex_samples(vt, torch.tensor(f))
        assert len(s) == len(v) and s.kind == "vertex"
        assert torch.equal(s.evaluate(vt, torch.tensor(f)), vt)
        # The chosen face really contains the vertex.
        corners = torch.tensor(f)[s.face_id]
        assert torch.equal(corners[torch.arange(len(v)), s.bary.argmax(1)], torch.arange(len(v)))


def test_vertex_samples_unreferenced_vertex():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 3, 3]])
    with pytest.raises(ValueError, match="referenced by no face"):
        vertex_samples(v, np.array([[0, 1, 2]]))


def test_hybrid(surface):
    v, f = surface
    s = hybrid(v, f, generator=5)
    assert s.kind == "hybrid"
    assert len(s) == len(v) + round(0.1 * len(v))
    assert abs(len(s) / len(v) - 1.1) < 0.01
    vt, ft = torch.tensor(v), torch.tensor(f)
    assert torch.equal(s.evaluate(vt, ft)[: len(v)], vt)  # the vertices come first
    assert len(hybrid(v, f, 0)) == len(v)
    assert len(hybrid(v, f, 17, generator=1)) == len(v) + 17


def test_numpy_in_torch_out(surface):
    v, f = surface
    for name in SAMPLERS:
        s = make_sampler(name)(v, f, generator=0)
        assert isinstance(s.face_id, torch.Tensor) and isinstance(s.bary, torch.Tensor)
        assert s.kind == name


def test_make_sampler():
    assert make_sampler("sims") is sims
    assert make_sampler("hybrid") is hybrid
    assert make_sampler("vertex") is vertex_samples
    with pytest.raises(ValueError, match="sims, hybrid, vertex"):
        make_sampler("poisson")


def test_sampling_rejects_point_clouds(surface):
    v, _ = surface
    with pytest.raises(ValueError, match="no faces"):
        sims(v, np.zeros((0, 3), np.int64))


def test_equal_area_bands_and_fractions(cylinder):
    v, f = cylinder
    bands = equal_area_bands(v, f, 4)
    areas = trimesh.Trimesh(v, f, process=False).area_faces
    assert bands.shape == (len(f),) and bands.min() == 0 and bands.max() == 3
    assert np.all(np.diff(bands) >= 0)  # consecutive faces
    # Each band holds 1/4 of the area up to the one face that straddles a boundary.
    per_band = np.bincount(bands, weights=areas) / areas.sum()
    assert np.abs(per_band - 0.25).max() <= areas.max() / areas.sum()
    frac = band_fractions(sims(v, f, 40_000, generator=0), bands)
    assert frac.shape == (4,) and abs(frac.sum() - 1) < 1e-12
    assert np.abs(frac - per_band).max() < 0.02
    with pytest.raises(ValueError):
        equal_area_bands(v, f, 0)
    with pytest.raises(ValueError):
        band_fractions(sims(v, f, 10, generator=0), bands[:2])
