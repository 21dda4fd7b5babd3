"""lego.style_zoo: each family a style (strength 0 is the face, one seed one style on every face), in the
face's own frame, strong enough to see; bad input refused."""

from __future__ import annotations

import pytest
import torch

from lego.assets import load_model
from lego.metrics import held_out_coefficients
from lego.style_zoo import FACE_FRAME_FAMILIES, FAMILIES, zoo_style


@pytest.fixture(scope="module")
def faces(head):
    beta, psi = held_out_coefficients(head, 2, seed=53_000, expression_std=1.0)
    with torch.no_grad():
        return head(beta, psi)


def _rms_mm(a, b) -> float:
    return float((a - b).norm(dim=-1).square().mean().sqrt()) * 1000


@pytest.mark.parametrize("family", list(FAMILIES))
def test_a_family_is_one_style_of_its_seed_and_strength(head, faces, family):
    styled = zoo_style(family, head, faces, seed=3)
    assert styled.shape == faces.shape and torch.isfinite(styled).all()
    assert torch.equal(zoo_style(family, head, faces, strength=0.0, seed=3), faces)  # 0: the face itself
    assert torch.equal(zoo_style(family, head, faces, seed=3), styled)  # the seed is the style
    assert _rms_mm(zoo_style(family, head, faces, seed=4), styled) > 0.1  # another seed, another style
    torch.testing.assert_close(zoo_style(family, head, faces, strength=2.0, seed=3) - faces, 2 * (styled - faces),
                               atol=1e-6, rtol=1e-5)  # the strength is the displacement's gain
    # One face at a time is the same style as the batch: nothing is drawn per face.
    torch.testing.assert_close(zoo_style(family, head, faces[1], seed=3), styled[1], atol=1e-6, rtol=0)
    assert _rms_mm(styled, faces) > 1.0  # visible (measured 3.2-20.8 mm on the tiny head)


@pytest.mark.parametrize("family", FACE_FRAME_FAMILIES)
def test_a_face_frame_style_moves_and_scales_with_the_face(head, faces, family):
    shift, scale = torch.tensor([0.03, -0.02, 0.05]), 1.3
    moved = zoo_style(family, head, faces * scale + shift, seed=3)
    torch.testing.assert_close(moved, zoo_style(family, head, faces, seed=3) * scale + shift, atol=2e-6, rtol=0)


def test_the_zoo_has_strong_styles_on_a_real_face():
    ict = load_model("ict")
    beta, psi = held_out_coefficients(ict, 2, seed=53_000, expression_std=1.0)
    with torch.no_grad():
        v = ict(beta, psi)
    sizes = {f: _rms_mm(zoo_style(f, ict, v, seed=1), v) for f in FAMILIES}
    assert all(size > 2.0 for size in sizes.values()), sizes  # measured 2.9-16.6 mm at strength 1
    assert sizes["affine"] > 8.0 and sizes["waves"] > 8.0, sizes  # strong ones (16.6 and 9.5 mm)


def test_bad_zoo_input_is_refused(head, faces):
    with pytest.raises(ValueError, match="unknown zoo family 'cubism'; choose from lattice"):
        zoo_style("cubism", head, faces)
    with pytest.raises(ValueError, match="strength must be a finite number"):
        zoo_style("waves", head, faces, strength=float("inf"))
    with pytest.raises(ValueError, match="zoo styles take meshes in the model's topology"):
        zoo_style("waves", head, faces[:, :100])
