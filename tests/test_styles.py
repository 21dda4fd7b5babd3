"""Procedural styles: ground truth for any face, beyond the 3DMM, no folds; the Gaussian-falloff toolkit
they and the random warps share; exemplar pairs and their IO."""

from __future__ import annotations

import pytest
import torch
from conftest import DATA_ATOL

from lego.assets import load_exemplar
from lego.exemplar import load_exemplar_pair, make_exemplar, read_exemplar
from lego.mesh import face_normals, save_mesh
from lego.styles import (
    STYLES,
    WarpConfig,
    apply_style,
    gaussian_bumps,
    gaussian_falloff,
    linear_fit_residual,
    radial_scaling,
    random_style_warp,
)


def test_at_least_five_named_styles():
    assert len(STYLES) >= 5 and all(s.description for s in STYLES.values())


@pytest.mark.parametrize("style", sorted(STYLES))
def test_style_is_beyond_the_3dmm_on_any_identity(head, style):
    g = torch.Generator().manual_seed(11)
    beta, psi = head.sample_coefficients(4, generator=g)
    faces = torch.cat([make_exemplar(head, style).source[None], head(beta, psi * 0.5)])
    for source in faces:
        stylized = apply_style(style, head, source)
        moved = (stylized - source).norm(dim=-1)
        assert moved.square().mean().sqrt() > 0.002  # a visible style: > 2 mm RMS
        assert linear_fit_residual(head, source, stylized) >= 0.5
        flipped = ((face_normals(source, head.faces) * face_normals(stylized, head.faces)).sum(-1) < 0).sum()
        assert flipped == 0  # a smooth warp: no folded triangle


def test_style_follows_the_identity_and_batches(head):
    g = torch.Generator().manual_seed(3)
    beta, _ = head.sample_coefficients(2, generator=g)
    faces = head(beta * 2)
    batch = apply_style("goblin", head, faces)
    assert torch.allclose(batch[1], apply_style("goblin", head, faces[1]), atol=1e-6)
    tip = head.landmarks["nose_tip"]
    # The nose grows from each face's own nose: the displacement is anchored, not fixed in space.
    assert (batch[:, tip] - faces[:, tip]).norm(dim=-1).min() > 0.01
    with pytest.raises(ValueError, match="unknown style"):
        apply_style("gargoyle", head, faces)
    with pytest.raises(ValueError, match="template topology"):
        apply_style("elf", head, faces[:, :100])


def test_shipped_exemplars_match_the_procedure(head):
    for style in STYLES:
        shipped, made = load_exemplar(style), make_exemplar(head, style)
        # To a micrometre: the procedure's last bits depend on the CPU's vector width.
        assert shipped.style == style and torch.allclose(shipped.target, made.target, rtol=0, atol=DATA_ATOL)
        assert torch.allclose(shipped.shape, made.shape, rtol=0, atol=DATA_ATOL)


def test_user_pair_loads_and_bad_pairs_are_rejected(head, tmp_path):
    ex = make_exemplar(head, "ogre")
    faces = head.faces.numpy()
    save_mesh(tmp_path / "me.obj", ex.source.numpy(), faces)
    save_mesh(tmp_path / "me_ogre.obj", ex.target.numpy(), faces)
    pair = load_exemplar_pair(head, tmp_path / "me.obj", tmp_path / "me_ogre.obj")
    assert pair.shape is None and pair.style == "me_ogre"
    assert torch.allclose(pair.target, ex.target, atol=1e-6)
    save_mesh(tmp_path / "small.obj", ex.source.numpy()[:500], faces[(faces < 500).all(1)])
    with pytest.raises(ValueError, match="vertices"):
        load_exemplar_pair(head, tmp_path / "small.obj", tmp_path / "me_ogre.obj")
    save_mesh(tmp_path / "flipped.obj", ex.target.numpy(), faces[:, ::-1].copy())
    with pytest.raises(ValueError, match="faces differ"):
        load_exemplar_pair(head, tmp_path / "me.obj", tmp_path / "flipped.obj")
    with pytest.raises(ValueError, match="unknown style 'gargoyle'"):
        load_exemplar("gargoyle")
    with pytest.raises(FileNotFoundError, match="gargoyle.npz is missing"):
        read_exemplar(tmp_path / "gargoyle.npz")


# -- the Gaussian-falloff toolkit ------------------------------------------------------------------


def test_gaussian_falloff_and_radial_scaling():
    p = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.02, 0.0]])
    w = gaussian_falloff(p, torch.zeros(1, 3), 0.01)
    assert w.shape == (3, 1)
    assert torch.allclose(w[:, 0], torch.tensor([1.0, float(torch.tensor(-0.5).exp()), float(torch.tensor(-2.0).exp())]))
    d = radial_scaling(p, torch.zeros(1, 3), 0.01, 0.5)
    assert torch.equal(d[0], torch.zeros(3))  # the centre stays
    assert torch.allclose(d[1], 0.5 * w[1] * p[1])  # scaled by 1 + gain near the centre, fading out


def test_gaussian_bumps_sum_the_falloffs():
    g = torch.Generator().manual_seed(0)
    p, centres = torch.randn(2, 50, 3, generator=g) * 0.05, torch.randn(2, 3, 3, generator=g) * 0.05
    sigma, amp = 0.02 + 0.01 * torch.rand(2, 3, generator=g), 0.01 * torch.randn(2, 3, generator=g)
    dirs = torch.nn.functional.normalize(torch.randn(2, 3, 3, generator=g), dim=-1)
    expect = sum(gaussian_falloff(p, centres[:, k, None], sigma[:, k, None, None]) * amp[:, k, None, None]
                 * dirs[:, k, None] for k in range(3))
    assert torch.allclose(gaussian_bumps(p, centres, sigma, amp, dirs), expect, atol=1e-9)
    assert torch.equal(gaussian_bumps(p, centres, sigma, torch.zeros(2, 3), dirs), torch.zeros(2, 50, 3))


def test_random_warps_do_not_fold(head):
    verts = head.v_template[None].repeat(3, 1, 1)
    warped = random_style_warp(head, verts, torch.Generator().manual_seed(1), WarpConfig(bumps=(4, 4), scale_prob=1.0))
    flipped = ((face_normals(verts, head.faces) * face_normals(warped, head.faces)).sum(-1) < 0).sum()
    assert flipped == 0
    with pytest.raises(ValueError, match="verts must be"):
        random_style_warp(head, verts[:, :10], torch.Generator())
