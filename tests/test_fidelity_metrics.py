"""The evaluation of the fidelity issue: errors against style(D_S(z)), error maps, CLIP-SP / CLIP-IP."""

from __future__ import annotations

import pytest
import torch

from lego.assets import load_encoder, load_exemplar
from lego.metrics import stylization_error_maps, stylization_errors
from lego.render import HierarchicalRig
from lego.scores import clip_scores, stylization_scores
from lego.styles import apply_style
from lego.transfers import CopyTransfer, TransferNetwork


class StyledDS(torch.nn.Module):
    """The perfect transfer on a given D_S: style(D_S(z)), computed by the procedural style itself."""

    def __init__(self, ds, style):
        super().__init__()
        self.ds, self.style = ds, style

    def encode(self, shape, expression):
        return self.ds.encode(shape, expression)

    def deform_template(self, model, z):
        return apply_style(self.style, model, self.ds.deform_template(model, z))


@pytest.fixture(scope="module")
def small_rig(head):
    return HierarchicalRig.default(head, image_size=32, jitter=None)


def test_errors_against_styled_ds_remove_the_ds_floor(head, shipped_ds):
    perfect = stylization_errors(StyledDS(shipped_ds, "elf"), head, "elf", n=4, ds=shipped_ds)
    assert perfect["neutral_vs_ds_mm"] < 1e-6 and perfect["expressive_vs_ds_mm"] < 1e-6
    assert perfect["neutral_frac"] == pytest.approx(perfect["floor_neutral_frac"], rel=1e-5)
    assert 0 < perfect["floor_neutral_frac"] < 0.5  # D_S's own reconstruction error, not zero
    copy = stylization_errors(TransferNetwork(shipped_ds, CopyTransfer.of(load_exemplar("elf"))), head, "elf", n=4, ds=shipped_ds)
    assert 0 < copy["neutral_vs_ds_frac"] < copy["neutral_frac"] < 1
    plain = stylization_errors(shipped_ds, head, "elf", n=4)
    assert "neutral_vs_ds_frac" not in plain  # only asked for with ds=


def test_error_maps_agree_with_the_mean_errors(head, shipped_ds):
    net = TransferNetwork(shipped_ds, CopyTransfer.of(load_exemplar("goblin")))
    maps = stylization_error_maps(net, head, "goblin", n=4)
    errors = stylization_errors(net, head, "goblin", n=4)
    n_verts = head.v_template.shape[0]
    assert maps["neutral"].shape == maps["expressive"].shape == (4, n_verts)
    assert float(maps["neutral"].square().mean().sqrt()) * 1000 == pytest.approx(errors["neutral_mm"], rel=1e-5)
    assert float(maps["expressive"].square().mean().sqrt()) * 1000 == pytest.approx(errors["expressive_mm"],
                                                                                      rel=1e-5)


def test_clip_scores_are_cosines_of_renders(head, small_rig):
    encoder = load_encoder()
    ex = load_exemplar("ogre")
    faces = head(*head.sample_coefficients(2, generator=torch.Generator().manual_seed(3)))
    same = clip_scores(encoder, small_rig, head.faces, ex.target[None].expand(2, -1, -1), ex.target, faces)
    assert torch.allclose(same["clip_sp"], torch.ones(2), atol=1e-5)  # the exemplar itself: SP = 1
    own = clip_scores(encoder, small_rig, head.faces, faces, ex.target, faces)
    assert torch.allclose(own["clip_ip"], torch.ones(2), atol=1e-5)  # no change at all: IP = 1
    assert (own["clip_sp"] < 0.999).all() and (own["clip_sp"] > -1).all()
    with pytest.raises(ValueError, match="one topology"):
        clip_scores(encoder, small_rig, head.faces, faces, ex.target[:-1], faces)


def test_stylization_scores_rank_doing_nothing_as_identity_preserving(head, shipped_ds, small_rig):
    encoder, ex = load_encoder(), load_exemplar("cartoon")
    nothing = stylization_scores(shipped_ds, head, ex, encoder, small_rig, n=3)
    copy = stylization_scores(TransferNetwork(shipped_ds, CopyTransfer.of(ex)), head, ex, encoder, small_rig, n=3)
    assert nothing["clip_mean"] == pytest.approx((nothing["clip_sp"] + nothing["clip_ip"]) / 2)
    assert nothing["clip_ip"] > copy["clip_ip"] and copy["clip_sp"] > nothing["clip_sp"]
