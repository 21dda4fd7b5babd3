"""The evaluation of the fidelity issue: errors against style(D_S(z)), error maps, CLIP-SP / CLIP-IP,
and the warm start of D_T from the exemplar's offset."""

from __future__ import annotations

import pytest
import torch

from lego.baselines import ExemplarOffset
from lego.encoders import load_tiny_encoder
from lego.exemplar import load_exemplar
from lego.finetune import FinetuneConfig, finetune
from lego.metrics import (
    clip_scores,
    stylization_error_maps,
    stylization_errors,
    stylization_scores,
)
from lego.render import HierarchicalRig
from lego.styles import apply_style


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
    copy = stylization_errors(ExemplarOffset(shipped_ds, load_exemplar("elf")), head, "elf", n=4, ds=shipped_ds)
    assert 0 < copy["neutral_vs_ds_frac"] < copy["neutral_frac"] < 1
    plain = stylization_errors(shipped_ds, head, "elf", n=4)
    assert "neutral_vs_ds_frac" not in plain  # only asked for with ds=


def test_error_maps_agree_with_the_mean_errors(head, shipped_ds):
    net = ExemplarOffset(shipped_ds, load_exemplar("goblin"))
    maps = stylization_error_maps(net, head, "goblin", n=4)
    errors = stylization_errors(net, head, "goblin", n=4)
    n_verts = head.v_template.shape[0]
    assert maps["neutral"].shape == maps["expressive"].shape == (4, n_verts)
    assert float(maps["neutral"].square().mean().sqrt()) * 1000 == pytest.approx(errors["neutral_mm"], rel=1e-5)
    assert float(maps["expressive"].square().mean().sqrt()) * 1000 == pytest.approx(errors["expressive_mm"],
                                                                                      rel=1e-5)


def test_clip_scores_are_cosines_of_renders(head, small_rig):
    encoder = load_tiny_encoder()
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
    encoder, ex = load_tiny_encoder(), load_exemplar("cartoon")
    nothing = stylization_scores(shipped_ds, head, ex, encoder, small_rig, n=3)
    copy = stylization_scores(ExemplarOffset(shipped_ds, ex), head, ex, encoder, small_rig, n=3)
    assert nothing["clip_mean"] == pytest.approx((nothing["clip_sp"] + nothing["clip_ip"]) / 2)
    assert nothing["clip_ip"] > copy["clip_ip"] and copy["clip_sp"] > nothing["clip_sp"]


def test_warm_start_from_offset_approaches_the_copy(head, shipped_ds):
    ex = load_exemplar("goblin")
    config = FinetuneConfig(init="copy", init_steps=40, init_lr=1e-4, steps=0, train="hyper", samples_per_step=2)
    dt, history = finetune(shipped_ds, ex, None, None, config, model=head, progress=False)
    losses = history["warm_start"]
    assert len(losses) == 40 and losses[-1] < losses[0] / 3
    copy = ExemplarOffset(shipped_ds, ex)
    z = shipped_ds.encode(*head.sample_coefficients(3, generator=torch.Generator().manual_seed(5)))
    with torch.no_grad():
        # RMS: the style is local (ears, nose), so a mean distance would weigh the untouched skin
        gap_before = (shipped_ds.deform_template(head, z) - copy.deform_template(head, z)).square().mean().sqrt()
        gap_after = (dt.deform_template(head, z) - copy.deform_template(head, z)).square().mean().sqrt()
    assert gap_after < gap_before / 2


def test_warm_start_from_the_landmark_field_approaches_it(head, shipped_ds):
    from lego.priors import LandmarkFieldNetwork

    ex = load_exemplar("goblin")
    config = FinetuneConfig(init="field", init_steps=40, init_lr=1e-4, steps=0, train="hyper", samples_per_step=2)
    dt, history = finetune(shipped_ds, ex, None, None, config, model=head, progress=False)
    assert len(history["warm_start"]) == 40 and history["warm_start"][-1] < history["warm_start"][0] / 3
    field = LandmarkFieldNetwork(shipped_ds, head, ex)
    z = shipped_ds.encode(*head.sample_coefficients(3, generator=torch.Generator().manual_seed(5)))
    with torch.no_grad():
        gap_before = (shipped_ds.deform_template(head, z) - field.deform_template(head, z)).square().mean().sqrt()
        gap_after = (dt.deform_template(head, z) - field.deform_template(head, z)).square().mean().sqrt()
    assert gap_after < gap_before / 2


def test_bad_init_options_are_refused():
    with pytest.raises(ValueError, match="init must be one of"):
        FinetuneConfig(init="offset")
    with pytest.raises(ValueError, match="init_steps"):
        FinetuneConfig(init="copy", init_steps=0)
    with pytest.raises(ValueError, match="init_steps"):
        FinetuneConfig(init="field", init_lr=0.0)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        FinetuneConfig(steps=0)
    with pytest.raises(ValueError, match="init_faces must be one of"):
        FinetuneConfig(init_faces="true")
    for pool in (-1, 2.5):
        with pytest.raises(ValueError, match="init_pool must be an integer >= 0"):
            FinetuneConfig(init_pool=pool)
    for points in (0, 4, True, 5.0):
        with pytest.raises(ValueError, match="field_grid_points must be an odd integer"):
            FinetuneConfig(field_grid_points=points)
    with pytest.raises(ValueError, match="field_grid >= 0"):
        FinetuneConfig(field_grid=-0.5)
    # a checkpoint written before the grid settings existed loads with the old 3x3x3 field
    old = {k: v for k, v in FinetuneConfig().to_dict().items() if k not in ("field_grid", "field_grid_points")}
    assert FinetuneConfig.from_dict(old).field_settings == dict(ridge=1e-2, width=0.3, grid=0.5, grid_points=3)


def _warm_start_spy(head, shipped_ds, config):
    """Run ``warm_start_from_transfer`` with a displacement that records the faces it is given."""
    import copy

    from lego.finetune import reference_latent, trainable_parameters, warm_start_from_transfer

    ex = load_exemplar("goblin")
    seen = []

    def displacement(faces):
        seen.append(faces.clone())
        return (ex.target - ex.source)[None].expand_as(faces)

    dt = copy.deepcopy(shipped_ds)
    params = trainable_parameters(dt, config.train)
    for p in params:
        p.requires_grad_(True)
    z_ref = reference_latent(shipped_ds, head, ex)
    losses = warm_start_from_transfer(dt, shipped_ds, head, ex.target, z_ref, params, config, displacement)
    return losses, seen


def test_warm_start_pool_transfers_the_models_faces_once(head, shipped_ds):
    """With ``init_pool`` the transfer runs once, before the first step, on at most the faces the steps
    draw in all; ``init_faces="model"`` hands it the morphable model's faces, not D_S's reconstructions."""
    from lego.finetune import warm_start_pool_coefficients
    from lego.utils import step_generator

    config = FinetuneConfig(init="copy", init_steps=12, init_lr=1e-4, steps=0, train="hyper", samples_per_step=2,
                            init_pool=5, init_faces="model")
    losses, seen = _warm_start_spy(head, shipped_ds, config)
    assert len(losses) == 12 and len(seen) == 1 and seen[0].shape == (5, *head.v_template.shape)
    beta, psi = warm_start_pool_coefficients(head, config)
    torch.testing.assert_close(seen[0], head(beta, psi))
    with torch.no_grad():
        reconstructed = shipped_ds.deform_template(head, shipped_ds.encode(beta, psi))
    assert (seen[0] - reconstructed).norm(dim=-1).mean() > 1e-5  # D_S's own error, about 0.2 mm

    capped = FinetuneConfig(init="copy", init_steps=3, init_lr=1e-4, steps=0, train="hyper", samples_per_step=2,
                            init_pool=100)
    _, seen = _warm_start_spy(head, shipped_ds, capped)
    assert len(seen) == 1 and len(seen[0]) == 6  # never more than 3 steps x 2 faces

    fresh = FinetuneConfig(init="copy", init_steps=3, init_lr=1e-4, steps=0, train="hyper", samples_per_step=2)
    _, seen = _warm_start_spy(head, shipped_ds, fresh)
    assert [len(s) for s in seen] == [2, 2, 2]  # the default: fresh D_S faces every step
    with torch.no_grad():
        beta, psi = head.sample_coefficients(2, generator=step_generator(fresh.seed + 7919, 1))
        torch.testing.assert_close(seen[0], shipped_ds.deform_template(head, shipped_ds.encode(beta, psi)))


def test_warm_start_from_a_pool_of_model_faces_approaches_the_copy_of_them(head, shipped_ds):
    ex = load_exemplar("goblin")
    config = FinetuneConfig(init="copy", init_steps=40, init_lr=1e-4, steps=0, train="hyper", samples_per_step=2,
                            init_pool=20, init_faces="model")
    dt, history = finetune(shipped_ds, ex, None, None, config, model=head, progress=False)
    assert len(history["warm_start"]) == 40 and history["warm_start"][-1] < history["warm_start"][0] / 3
    beta, psi = head.sample_coefficients(3, generator=torch.Generator().manual_seed(5))
    z = shipped_ds.encode(beta, psi)
    with torch.no_grad():
        want = head(beta, psi) + (ex.target - ex.source)
        gap_before = (shipped_ds.deform_template(head, z) - want).square().mean().sqrt()
        gap_after = (dt.deform_template(head, z) - want).square().mean().sqrt()
    assert gap_after < gap_before / 2
