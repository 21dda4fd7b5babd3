"""Baselines: the copied offset and Deformation Transfer (exactness cases, procedural styles, bad input)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import lego.metrics
import lego.transfers
from lego.assets import load_exemplar
from lego.exemplar import second_exemplar, validation_exemplars
from lego.metrics import random_warp
from lego.styles import STYLES, Anchors, apply_style, gaussian_bumps, radial_scaling
from lego.transfers import (
    CopyTransfer,
    DeformationTransfer,
    HybridTransfer,
    LandmarkField,
    TransferNetwork,
    choose_prior,
    settings_label,
)


def rotation(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: ``(3,) -> (3, 3)``."""
    angle = np.linalg.norm(axis_angle)
    k = np.cross(np.eye(3), axis_angle / angle)  # the cross-product matrix of the unit axis
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.fixture(scope="module")
def pair():
    ex = load_exemplar("goblin")
    return ex.source.double().numpy(), ex.target.double().numpy()


@pytest.fixture(scope="module")
def faces_unseen(head):
    """Three unseen identities with expressions, ``(3, N, 3)`` float64 meters."""
    beta, psi = head.sample_coefficients(3, generator=torch.Generator().manual_seed(99))
    with torch.no_grad():
        return head(beta, psi).double().numpy()


@pytest.fixture(scope="module")
def ds_faces(head, shipped_ds):
    """Two unseen faces through the shipped D_S: their latents ``(2, Z)`` and ``D_S(z)`` ``(2, N, 3)``."""
    beta, psi = head.sample_coefficients(2, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        z = shipped_ds.encode(beta, psi)
        return z, shipped_ds.deform_template(head, z)


@pytest.mark.parametrize("weighting", ["uniform", "area"])
def test_transfer_onto_the_source_gives_the_target(head, pair, weighting):
    source, target = pair
    dt = DeformationTransfer(source, target, head.faces, weighting=weighting)
    assert np.abs(dt.transfer(source) - target).max() < 1e-9
    out = dt.transfer(torch.as_tensor(source))  # torch in, torch out, same dtype
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    assert float((out - torch.as_tensor(target)).abs().max()) < 1e-9


def test_neutral_pair_changes_nothing(head, pair, faces_unseen):
    source, _ = pair
    dt = DeformationTransfer(source, source, head.faces)
    assert np.abs(dt.gradients - np.eye(3)).max() < 1e-9
    assert np.abs(dt.transfer(faces_unseen) - faces_unseen).max() < 1e-9
    f32 = torch.as_tensor(faces_unseen, dtype=torch.float32)
    out = dt.transfer(f32)
    assert out.dtype == torch.float32 and out.shape == f32.shape
    assert float((out - f32).abs().max()) < 1e-6


def test_similarity_pair_transfers_exactly_that_similarity(head, pair, faces_unseen):
    source, _ = pair
    r, s, t = rotation(np.array([0.3, -0.2, 0.5])), 1.3, np.array([0.01, -0.02, 0.03])
    target = s * source @ r.T + t
    dt = DeformationTransfer(source, target, head.faces)
    assert np.abs(dt.gradients - s * r).max() < 1e-9  # the fourth vertex scales like an edge
    face = faces_unseen[0]
    centre = face.mean(0)
    # Translation convention: the centroid moves by the exemplar's mean displacement.
    expected = s * (face - centre) @ r.T + centre + (target - source).mean(0)
    assert np.abs(dt.transfer(face) - expected).max() < 1e-9


def test_procedural_styles_transfer_sanely_onto_unseen_faces(head):
    beta, psi = head.sample_coefficients(6, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        faces = head(beta, psi)

    def rms(d: torch.Tensor) -> torch.Tensor:  # (B, N, 3) -> (B,) per face
        return d.double().square().sum(-1).mean(-1).sqrt()

    for style in STYLES:
        ex = load_exemplar(style)
        out = DeformationTransfer(ex.source, ex.target, head.faces).transfer(faces)
        truth = apply_style(style, head, faces)
        assert torch.isfinite(out).all()
        err, size = rms(out - truth), rms(truth - faces)
        # Measured: 0.13 (alien) to 0.31 (ogre) pooled, at most 0.42 on one face.
        assert float(err.square().mean().sqrt() / size.square().mean().sqrt()) < 0.5, style
        assert bool((err < size).all()), style  # better than doing nothing on every face


def test_components_and_unused_vertices_each_keep_their_own_translation():
    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    faces = np.concatenate([tet, tet + 4])  # two tetrahedra; vertex 8 is in no triangle
    rng = np.random.default_rng(0)
    source = rng.normal(size=(9, 3))
    shift = np.array([[1.0, 0, 0]] * 4 + [[0, 2.0, 0]] * 4 + [[0, 0, 3.0]])
    dt = DeformationTransfer(source, source + shift, faces)
    assert dt.n_components == 3
    face = source + 0.1 * rng.normal(size=(9, 3))
    assert np.abs(dt.transfer(face) - (face + shift)).max() < 1e-9


def test_factorization_is_cached_per_face(head, pair, faces_unseen):
    source, target = pair
    dt = DeformationTransfer(source, target, head.faces, cache_size=1)
    first = dt.transfer(faces_unseen[0])
    lu = next(iter(dt._cache.values()))[0]
    assert np.array_equal(dt.transfer(faces_unseen[0]), first) and next(iter(dt._cache.values()))[0] is lu
    dt.transfer(faces_unseen[1])
    assert len(dt._cache) == 1 and next(iter(dt._cache.values()))[0] is not lu
    uncached = DeformationTransfer(source, target, head.faces, cache_size=0)
    assert np.abs(uncached.transfer(faces_unseen[0]) - first).max() < 1e-12 and not uncached._cache


def test_bad_input_is_refused(head, pair):
    source, target = pair
    faces = head.faces.numpy()
    with pytest.raises(ValueError, match="2289 vs 2288 vertices"):
        DeformationTransfer(source, target[:-1], faces)
    with pytest.raises(ValueError, match="outside"):
        DeformationTransfer(source, target, np.concatenate([faces, [[0, 1, len(source)]]]))
    with pytest.raises(ValueError, match="outside"):
        DeformationTransfer(source, target, np.concatenate([faces, [[0, 1, -1]]]))
    with pytest.raises(ValueError, match="integer"):
        DeformationTransfer(source, target, faces.astype(np.float32))
    collapsed = faces.copy()
    collapsed[[7, 40]] = collapsed[[7, 40], :1]  # two triangles on one vertex: zero area
    with pytest.raises(ValueError, match="2 degenerate .* face 7"):
        DeformationTransfer(source, target, collapsed)
    nan = source.copy()
    nan[5, 1] = np.nan
    with pytest.raises(ValueError, match=r"source has 1 NaN or infinite coordinates, the first at index \(5, 1\)"):
        DeformationTransfer(nan, target, faces)
    dt = DeformationTransfer(source, target, faces)
    with pytest.raises(ValueError, match="NaN"):
        dt.transfer(nan)
    with pytest.raises(ValueError, match="topology"):
        dt.transfer(source[:-1])
    flat = source.copy()
    flat[faces[3]] = flat[faces[3, 0]]  # a face with all three corners at one point
    with pytest.raises(ValueError, match=r"face_verts\[1\] has \d+ degenerate"):
        dt.transfer(np.stack([source, flat]))


def test_network_baselines(head, shipped_ds, ds_faces):
    ds, (z, base) = shipped_ds, ds_faces
    ex = load_exemplar("elf")
    with torch.no_grad():
        copy = TransferNetwork(ds, CopyTransfer.of(ex)).deform_template(head, z)
        dt = TransferNetwork(ds, DeformationTransfer.of(ex, head.faces)).deform_template(head, z)
    assert torch.allclose(copy, base + ex.target - ex.source)
    assert dt.shape == base.shape and dt.dtype == base.dtype and torch.isfinite(dt).all()
    expected = DeformationTransfer(ex.source, ex.target, head.faces).transfer(base)
    assert torch.equal(dt, expected)


def test_copy_refuses_a_pair_of_two_topologies(shipped_ds):
    from types import SimpleNamespace

    ex = load_exemplar("elf")
    with pytest.raises(ValueError, match="one topology"):
        TransferNetwork(shipped_ds, CopyTransfer.of(SimpleNamespace(source=ex.source, target=ex.target[:-1])))
    bad = ex.target.clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        TransferNetwork(shipped_ds, CopyTransfer.of(SimpleNamespace(source=ex.source, target=bad)))


# -- the landmark field ----------------------------------------------------------------------------


def test_landmark_field_onto_the_source_gives_the_target(head, pair):
    source, target = pair
    field = LandmarkField(head, source, target)
    np.testing.assert_allclose(source + field.displacement(source), target, rtol=0, atol=1e-9)
    assert 0.0 < field.explained < 1.0  # part refitted as the field, the rest copied


def test_a_finer_landmark_field_is_the_same_ridge_regression_solved_on_the_vertices(head, pair, faces_unseen):
    """5x5x5 centres a landmark give more terms (4500) than the head has vertices (2289): the field
    solves the (N, N) system instead, which must give the normal equations' weights; it still gives M_T
    on M_S, and the design choose_prior shares between ridges gives the weights a fresh one gives."""
    source, target = pair
    fine = LandmarkField(head, source, target, grid=0.75, grid_points=5, ridge=3e-3)
    assert fine.weights.shape == (9 * 125 * 4, 3)
    np.testing.assert_allclose(source + fine.displacement(source), target, rtol=0, atol=1e-9)
    landmarks, unit = lego.transfers.field._landmarks(head, torch.as_tensor(source))
    design = fine._design(source, landmarks, unit)
    normal = design.T @ design + 3e-3 * len(source) * np.eye(design.shape[1])
    primal = np.linalg.solve(normal, design.T @ ((target - source) / unit))
    scale = np.abs(primal).max()
    np.testing.assert_allclose(fine.weights, primal, rtol=0, atol=1e-6 * scale)
    with lego.transfers.field.sharing_designs():  # as choose_prior builds them: the second reuses the first's design
        first = LandmarkField(head, source, target, grid=0.75, grid_points=5, ridge=3e-3)
        cached = LandmarkField(head, source, target, grid=0.75, grid_points=5, ridge=3e-3)
        other = LandmarkField(head, source, target, grid=0.75, grid_points=5, ridge=1e-2)
    assert lego.transfers.field._GRAM_CACHE is None  # nothing held once choose_prior is done
    np.testing.assert_allclose(first.weights, fine.weights, rtol=0, atol=1e-9 * scale)
    assert np.array_equal(cached.weights, first.weights)  # exact by construction: the very same design and Gram
    alone = LandmarkField(head, source, target, grid=0.75, grid_points=5, ridge=1e-2)
    np.testing.assert_allclose(other.weights, alone.weights, rtol=0, atol=1e-9 * scale)
    # the 3x3x3 default is the old field: linspace's three points are exactly -grid, 0, grid
    assert LandmarkField(head, source, target)._offsets.tolist() == [
        [x, y, z] for x in (-0.5, 0.0, 0.5) for y in (-0.5, 0.0, 0.5) for z in (-0.5, 0.0, 0.5)]
    for bad in (0, 4, -1, True, 5.0):
        with pytest.raises(ValueError, match="grid_points must be an odd integer"):
            LandmarkField(head, source, target, grid_points=bad)


def test_landmark_field_of_a_neutral_pair_moves_nothing(head, pair, faces_unseen):
    source, _ = pair
    field = LandmarkField(head, source, source)
    # Exact by construction: zero displacement gives zero weights and a zero residual.
    assert np.array_equal(field.displacement(faces_unseen), np.zeros_like(faces_unseen))


def test_landmark_field_with_an_infinite_ridge_is_the_copy(head, pair, faces_unseen):
    source, target = pair
    field = LandmarkField(head, source, target, ridge=1e6)
    np.testing.assert_allclose(field.displacement(faces_unseen[0]), target - source, rtol=0, atol=1e-8)


def test_each_prior_wins_on_the_warps_built_its_way(head, pair, faces_unseen):
    """A scaling around the nose, its radius in eye distances, follows the landmarks: the field
    transfers it better than the copy. A bump centred on one vertex rides on the surface: the copy
    transfers it better. Measured: copy 0.35 / 0.86 / 0.38 against the field's 0.17 / 0.27 / 0.12 for
    the scaling; 0.25 / 0.11 / 0.11 against 0.38 / 0.38 / 0.23 for the bump."""
    source = torch.as_tensor(pair[0])
    faces = torch.as_tensor(faces_unseen)
    up = torch.tensor([[[0.0, 0.0, 1.0]]], dtype=torch.float64)

    def scaling(v):
        a = Anchors.of(head, v.float())
        return v + radial_scaling(v, a.nose.double(), 0.4 * a.unit.double(), 0.6)

    def bump(v):
        width, height = torch.tensor([[0.02]], dtype=v.dtype), torch.tensor([[0.01]], dtype=v.dtype)
        return v + gaussian_bumps(v[None], v[None, [1000]], width, height, up)[0]

    def fraction(out, truth, x):
        return float((out - truth).square().sum(-1).mean().sqrt() / (truth - x).square().sum(-1).mean().sqrt())

    for warp, field_wins in ((scaling, True), (bump, False)):
        target = warp(source)
        field = LandmarkField(head, source, target)
        for x in faces:
            copy_error = fraction(x + (target - source), warp(x), x)
            field_error = fraction(x + field.displacement(x), warp(x), x)
            assert (field_error < copy_error) == field_wins, (warp.__name__, copy_error, field_error)


def test_landmark_field_network_and_bad_input(head, pair, shipped_ds, ds_faces):
    source, target = pair
    ex = load_exemplar("goblin")
    z, base = ds_faces
    with torch.no_grad():
        out = TransferNetwork(shipped_ds, LandmarkField.of(head, ex)).deform_template(head, z)
    expected = base + LandmarkField(head, ex.source, ex.target).displacement(base)
    assert out.dtype == base.dtype and torch.allclose(out, expected)
    with pytest.raises(ValueError, match="template topology"):
        LandmarkField(head, source[:-1], target[:-1])
    with pytest.raises(ValueError, match="NaN"):
        LandmarkField(head, source, np.where(np.arange(len(target))[:, None] == 3, np.nan, target))
    with pytest.raises(ValueError, match="width and ridge"):
        LandmarkField(head, source, target, width=0.0)
    with pytest.raises(ValueError, match="topology"):
        LandmarkField(head, source, target).displacement(source[:-1])


# -- the hybrid: the field blended with Deformation Transfer ---------------------------------------


def test_hybrid_onto_the_source_gives_the_target_and_a_neutral_pair_moves_nothing(head, pair, faces_unseen):
    source, target = pair
    hybrid = HybridTransfer(head, source, target)
    np.testing.assert_allclose(hybrid.transfer(source), target, rtol=0, atol=1e-9)
    assert hybrid.weight.shape == (len(source), 1) and 0.0 <= hybrid.weight.min() < hybrid.weight.max() <= 1.0
    # DT's solve gives the face back to rounding (1e-14 m), the field's part is exactly zero.
    neutral = HybridTransfer(head, source, source)
    np.testing.assert_allclose(neutral.transfer(faces_unseen), faces_unseen, rtol=0, atol=1e-10)


def test_hybrid_leaves_the_cranium_to_deformation_transfer(head):
    """The alien's cranium term is far from every landmark: the field's Gaussians hardly fit it, so
    there the hybrid is mostly DT's; on the face, which the field fits, mostly the field's."""
    ex = load_exemplar("alien")
    hybrid = HybridTransfer(head, ex.source, ex.target)
    height = ex.source[:, 1].numpy()
    crown = height > np.quantile(height, 0.9)
    face = np.asarray(head.regions["face"])
    # Measured: the field's share is 0.27 on the crown (the top tenth of the head), 0.72 on the face.
    assert hybrid.weight[crown].mean() < 0.35 < 0.6 < hybrid.weight[face].mean()


def test_hybrid_beats_the_copy_and_deformation_transfer_on_every_named_style(head):
    """On the true held-out faces of ``stylization_errors`` (the first 4, neutral and with
    expressions), as a fraction of the style. Measured, neutral, hybrid / copy / DT: cartoon
    0.144 / 0.207 / 0.197, goblin 0.174 / 0.234 / 0.238, ogre 0.172 / 0.235 / 0.249, elf
    0.181 / 0.240 / 0.247, and the alien, where DT is close, 0.099 / 0.110 / 0.100."""
    from lego.metrics import HELD_OUT_SEED, held_out_coefficients

    rms = lambda d: np.sqrt(np.square(d).sum(-1).mean(-1))  # noqa: E731
    for std in (0.0, 1.0):
        with torch.no_grad():
            faces = head(*held_out_coefficients(head, 4, seed=HELD_OUT_SEED + 1, expression_std=std)).double()
        for style in STYLES:
            ex = load_exemplar(style)
            source, target = ex.source.double().numpy(), ex.target.double().numpy()
            truth = apply_style(style, head, faces).numpy()
            x = faces.numpy()
            hybrid = HybridTransfer(head, source, target)
            frac = lambda out: float(np.mean(rms(out - truth) / rms(truth - x)))  # noqa: E731
            ours, copy, dt = frac(hybrid.transfer(x)), frac(x + (target - source)), frac(hybrid.dt.transfer(x))
            assert ours < min(copy, dt), (style, std, ours, copy, dt)


def test_hybrid_network_and_bad_input(head, pair, shipped_ds, ds_faces):
    source, target = pair
    ex = load_exemplar("goblin")
    z, base = ds_faces
    with torch.no_grad():
        out = TransferNetwork(shipped_ds, HybridTransfer.of(head, ex)).deform_template(head, z)
    expected = HybridTransfer(head, ex.source, ex.target).transfer(base)
    assert out.dtype == base.dtype and torch.allclose(out, expected)
    assert torch.allclose(HybridTransfer(head, ex.source, ex.target).displacement(base), expected - base)
    with pytest.raises(ValueError, match="smoothing"):
        HybridTransfer(head, source, target, smoothing=-1)
    with pytest.raises(ValueError, match="width and ridge"):
        HybridTransfer(head, source, target, ridge=0.0)
    with pytest.raises(ValueError, match="template topology"):
        HybridTransfer(head, source[:-1], target[:-1])
    with pytest.raises(ValueError, match="topology"):
        HybridTransfer(head, source, target).transfer(source[:-1])


def test_random_warp_errors_report_every_transfer_per_warp(head):
    from lego.metrics import random_warp_errors

    errors = random_warp_errors(head, n_warps=2, n_faces=2)
    assert set(errors) == {"copy M_T - M_S", "Deformation Transfer", "landmark field", "field + DT hybrid"}
    assert all(len(v) == 2 and all(0.0 < f < 1.0 for f in v) for v in errors.values()), errors
    with pytest.raises(ValueError, match="n_warps"):
        random_warp_errors(head, n_warps=0)


def _validation(head, style, warp=None):
    """The first pair and the stacked validation pairs of a style (or of a warp on the same identities)."""
    first, pairs = load_exemplar(style), validation_exemplars(head, style)
    if warp is None:
        return first.source, first.target, torch.stack([p.source for p in pairs]), torch.stack([p.target for p in pairs])
    sources = torch.stack([p.source for p in pairs])
    return first.source, warp(first.source), sources, torch.stack([warp(v) for v in sources])


def test_validation_pairs_tell_the_priors_apart_and_choose_the_settings(head, named_style_choices):
    """Every candidate reproduces the first pair; carried onto other identities they differ. The named
    styles are made around landmarks (measured on the three validation identities: the chosen hybrid
    leaves 0.07-0.12 of their style, the copy 0.11-0.20); a random warp is mostly bumps riding on
    vertices (the copy wins)."""
    for style in STYLES:
        choice = named_style_choices[style]  # choose_prior(head, *_validation(head, style))
        assert choice.preset == "hybrid" and choice.settings in lego.transfers.HYBRID_SETTINGS, (style, choice)
        assert set(choice.errors) == {"copy"} | {settings_label("hybrid", s) for s in lego.transfers.HYBRID_SETTINGS}
        assert choice.errors[choice.label] == min(choice.errors.values()) < choice.errors["copy"] < 0.3, choice
    choice = choose_prior(head, *_validation(head, "goblin", warp=random_warp(head, 0)))
    assert choice.preset == "copy" and choice.settings == {} and choice.label == "copy", choice
    assert choice.errors["copy"] == min(choice.errors.values())
    # One validation pair, the field's defaults only: the hybrid of last session's choice.
    first, second = load_exemplar("elf"), second_exemplar(head, "elf")
    one = choose_prior(head, first.source, first.target, second.source, second.target, settings=({},))
    assert one.preset == "hybrid" and one.settings == {} and set(one.errors) == {"copy", "hybrid"}
    single = HybridTransfer(head, first.source, first.target).transfer(second.source)
    rms = lambda d: float(d.square().sum(-1).mean().sqrt())  # noqa: E731
    assert one.errors["hybrid"] == pytest.approx(rms(single - second.target) / rms(second.target - second.source))


def test_settings_chosen_on_validation_pairs_carry_to_unseen_faces(head, named_style_choices):
    """What the choice is for: on 4 unseen faces the chosen settings leave less of the style than the
    field's defaults, averaged over the five styles (measured on these faces: 0.122 against 0.154; it is
    better on every style, by 0.005 on the alien and 0.07 on the goblin)."""
    from lego.metrics import HELD_OUT_SEED, held_out_coefficients

    faces = head(*held_out_coefficients(head, 4, seed=HELD_OUT_SEED + 1, expression_std=0.0)).detach()
    rms = lambda d: d.square().sum(-1).mean(-1).sqrt()  # noqa: E731
    chosen, default = [], []
    for style in STYLES:
        source, target, *_ = _validation(head, style)
        choice = named_style_choices[style]
        truth = apply_style(style, head, faces)
        shown = rms(truth - faces)
        hybrid = HybridTransfer(head, source, target)
        tuned = HybridTransfer(head, source, target, dt=hybrid.dt, **choice.settings)
        chosen.append(float((rms(tuned.transfer(faces) - truth) / shown).mean()))
        default.append(float((rms(hybrid.transfer(faces) - truth) / shown).mean()))
    assert np.mean(chosen) < np.mean(default) - 0.01, (chosen, default)


def test_choose_prior_refuses_a_second_pair_that_cannot_decide(head, pair):
    source, target = pair
    other = second_exemplar(head, "goblin")
    with pytest.raises(ValueError, match="other identities"):
        choose_prior(head, source, target, source, target)
    with pytest.raises(ValueError, match="other identities"):  # one of several on the first identity
        o_source, o_target = other.source.double().numpy(), other.target.double().numpy()
        choose_prior(head, source, target, np.stack([o_source, source]), np.stack([o_target, target]))
    with pytest.raises(ValueError, match="no style"):
        choose_prior(head, source, target, other.source, other.source)
    with pytest.raises(ValueError, match="template topology"):
        choose_prior(head, source, target, other.source[:-1], other.target[:-1])
    with pytest.raises(ValueError, match="as many sources as targets"):
        choose_prior(head, source, target, torch.stack([other.source] * 2), other.target[None])
    with pytest.raises(ValueError, match="at least one setting"):
        choose_prior(head, source, target, other.source, other.target, settings=())
    with pytest.raises(ValueError, match="a hybrid setting has only .*, got \\['smoothing'\\]"):
        choose_prior(head, source, target, other.source, other.target, settings=({"smoothing": 2},))
    with pytest.raises(ValueError, match="width and ridge"):
        choose_prior(head, source, target, other.source, other.target, settings=({"ridge": -1.0},))
    hybrid = HybridTransfer(head, source, target)
    with pytest.raises(ValueError, match="DeformationTransfer of this same pair"):
        HybridTransfer(head, source, other.target, dt=hybrid.dt)
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        validation_exemplars(head, "goblin", n=0)


def test_validation_identities_are_new_faces(head):
    """Three distinct identities, the first second_exemplar's, none the exemplar's; each pair is the style."""
    pairs = validation_exemplars(head, "elf")
    sources = torch.stack([p.source for p in pairs] + [load_exemplar("elf").source])
    gaps = (sources[:, None] - sources[None]).norm(dim=-1).mean(-1)  # (4, 4) mean vertex distance, m
    assert len(pairs) == 3 and float(gaps[~torch.eye(4, dtype=torch.bool)].min()) > 1e-3
    # Exact by construction: both are the same model evaluation of the same seed's coefficients.
    assert torch.equal(pairs[0].source, second_exemplar(head, "elf").source)
    for p in pairs:
        torch.testing.assert_close(p.target, apply_style("elf", head, p.source))