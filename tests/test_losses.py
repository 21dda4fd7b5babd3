"""The five fine-tuning losses: zero when both sides coincide, positive otherwise; gradients reach D_T only."""

from __future__ import annotations

import copy

import pytest
import torch

from lego.assets import head_files
from lego.checkpoints import load_network
from lego.encoders import TinyImageEncoder
from lego.exemplar import make_exemplar
from lego.finetune import compute_losses
from lego.losses import LossWeights, style_loss
from lego.render import HierarchicalRig

NAMES = ("vert", "clip", "within", "across", "style")


@pytest.fixture(scope="module")
def setup(head):
    ds, _ = load_network(head_files("tiny").ds_path())
    rig = HierarchicalRig.default(head, image_size=48, jitter=None)
    encoder = TinyImageEncoder(seed=0).eval()
    ex = make_exemplar(head, "goblin")
    with torch.no_grad():
        z_ref = ds.encode(ex.shape, ex.expression)
        z_samp = ds.encode(*head.sample_coefficients(2, generator=torch.Generator().manual_seed(5)))
    return ds, rig, encoder, ex, z_ref, z_samp


def _losses(head, ds, dt, z_ref, z_samp, source, target, rig, encoder, **kw):
    return compute_losses(ds, dt, z_ref, z_samp, source, target, head, rig, encoder, LossWeights(), **kw)


def test_all_losses_vanish_when_the_two_sides_coincide(head, setup):
    ds, rig, encoder, ex, z_ref, z_samp = setup
    # D_T = D_S and M_T = D_S(z_ref) = M_S: every pair of sides is the same mesh.
    with torch.no_grad():
        m = ds.deform_template(head, z_ref)[0]
    out = _losses(head, ds, copy.deepcopy(ds), z_ref, z_samp, m, m, rig, encoder, style_mode="direct")
    for name in ("vert", "clip", "within", "across"):
        assert float(out[f"raw_{name}"].detach()) < 1e-10, name
    # L_style compares M_T with D_T(z^samp): zero only when they share their normals.
    assert float(style_loss(m, m, head.faces)) < 1e-7


def test_losses_are_positive_on_a_real_exemplar(head, setup):
    ds, rig, encoder, ex, z_ref, z_samp = setup
    out = _losses(head, ds, copy.deepcopy(ds), z_ref, z_samp, ex.source, ex.target, rig, encoder)
    for name in NAMES:
        assert float(out[f"raw_{name}"].detach()) > 0, name
    assert torch.isclose(out["total"], sum(out[n] for n in NAMES))


def test_gradients_reach_dt_and_not_ds(head, setup):
    ds, rig, encoder, ex, z_ref, z_samp = setup
    dt = copy.deepcopy(ds)
    # Move D_T off D_S so that no term sits at a stationary point.
    with torch.no_grad():
        for p in dt.deform.parameters():
            p.add_(1e-3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    for name in NAMES:
        dt.zero_grad(set_to_none=True)
        ds.zero_grad(set_to_none=True)
        out = _losses(head, ds, dt, z_ref, z_samp, ex.source, ex.target, rig, encoder)
        out[f"raw_{name}"].backward()
        grad = sum(float(p.grad.abs().sum()) for p in dt.deform.parameters() if p.grad is not None)
        assert grad > 0, name
        assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for p in ds.parameters()), name


def test_style_modes(head, setup):
    ds, rig, encoder, ex, z_ref, z_samp = setup
    dt = copy.deepcopy(ds)
    none = _losses(head, ds, dt, z_ref, z_samp, ex.source, ex.target, rig, encoder, style_mode="none")
    assert float(none["raw_style"].detach()) == 0
    with pytest.raises(ValueError, match="style_mode"):
        _losses(head, ds, dt, z_ref, z_samp, ex.source, ex.target, rig, encoder, style_mode="sideways")
    with pytest.raises(ValueError, match="template topology"):
        _losses(head, ds, dt, z_ref, z_samp, ex.source[:10], ex.target, rig, encoder)


def test_within_and_across_coincide_in_the_squared_l2_form(head, setup):
    ds, rig, encoder, ex, z_ref, z_samp = setup
    out = _losses(head, ds, copy.deepcopy(ds), z_ref, z_samp, ex.source, ex.target, rig, encoder)
    assert torch.isclose(out["raw_within"], out["raw_across"], rtol=1e-5)


def test_the_losses_are_pure_functions_of_embeddings_and_vertices(head):
    from lego.losses import across_loss, clip_loss, image_losses, vert_loss, weigh, within_loss

    g = torch.Generator().manual_seed(0)
    k, v, d = 2, 3, 8
    emb = torch.nn.functional.normalize(torch.randn(3 + 2 * k, v, d, generator=g), dim=-1)
    terms = image_losses(emb, k)
    assert torch.allclose(terms["clip"], clip_loss(emb[1:2], emb[2:3]))
    assert torch.allclose(terms["within"], within_loss(emb[0:1], emb[1:2], emb[3:5], emb[5:7]))
    assert torch.allclose(terms["within"], terms["across"])  # the squared-L2 forms coincide
    # A sample moved exactly like the exemplar (same style direction) costs nothing.
    shift = emb[1:2] - emb[0:1]
    same_direction = torch.cat([emb[:3], emb[3:5], emb[3:5] + shift], 0)
    assert float(across_loss(emb[0:1], emb[1:2], emb[3:5], emb[3:5] + shift)) < 1e-10
    assert float(image_losses(same_direction, k)["within"]) < 1e-10
    m = head.v_template
    assert float(vert_loss(m, m[None], 0.1)) == 0.0
    assert torch.allclose(vert_loss(m, (m + 0.001)[None], 0.1), torch.tensor(3 * 0.01**2))
    out = weigh({"vert": torch.tensor(1.0), "clip": torch.tensor(2.0), "within": torch.tensor(0.0),
                 "across": torch.tensor(0.0), "style": torch.tensor(1.0)}, LossWeights.tiny())
    assert torch.isclose(out["total"], torch.tensor(80.0 + 2 * 0.0002 + 0.0004))
    assert float(out["raw_clip"]) == 2.0
    with pytest.raises(ValueError, match="3 \\+ 2k"):
        image_losses(emb[:5], k)
