"""lego.distill: D_T fitted to a transfer of the exemplar (the copy, the landmark field, the hybrid)."""

from __future__ import annotations

import copy

import pytest
import torch

from lego.assets import load_exemplar
from lego.checkpoints import load_dt, read_checkpoint
from lego.distill import DistillConfig, distill, fit_to_transfer, pool_coefficients
from lego.finetune import reference_latent, trainable_parameters
from lego.transfers import CopyTransfer, FieldSettings, LandmarkField, TransferNetwork
from lego.utils import step_generator


def _gap(net, other, head, z):
    """RMS distance of two networks' faces (the style is local, so a mean would weigh the untouched skin)."""
    with torch.no_grad():
        return (net.deform_template(head, z) - other.deform_template(head, z)).square().mean().sqrt()


def test_fit_to_the_copy_approaches_it_and_saves_its_recipe(head, shipped_ds, tmp_path):
    ex = load_exemplar("goblin")
    config = DistillConfig(transfer="copy", steps=40, samples_per_step=2)
    dt, history = distill(shipped_ds, ex, config, model=head, out=tmp_path / "dt.pt", recipe="copy", progress=False)
    losses = history["loss"]
    assert len(losses) == 40 and losses[-1] < losses[0] / 3
    target = TransferNetwork(shipped_ds, CopyTransfer.of(ex))
    z = shipped_ds.encode(*head.sample_coefficients(3, generator=torch.Generator().manual_seed(5)))
    assert _gap(dt, target, head, z) < _gap(shipped_ds, target, head, z) / 2
    extra = read_checkpoint(tmp_path / "dt.pt")["extra"]
    assert (extra["method"], extra["recipe"]) == ("distill", "copy")
    assert DistillConfig.from_dict(extra["distill_config"]) == config
    loaded, _ = load_dt(tmp_path / "dt.pt", shipped_ds)
    assert _gap(loaded, dt, head, z) == 0  # exact: the same weights, read back, on the same input


def test_fit_to_the_landmark_field_approaches_it(head, shipped_ds):
    ex = load_exemplar("goblin")
    config = DistillConfig(transfer="field", steps=40, samples_per_step=2)
    dt, history = distill(shipped_ds, ex, config, model=head, progress=False)
    assert len(history["loss"]) == 40 and history["loss"][-1] < history["loss"][0] / 3
    field = TransferNetwork(shipped_ds, LandmarkField.of(head, ex))
    z = shipped_ds.encode(*head.sample_coefficients(3, generator=torch.Generator().manual_seed(5)))
    assert _gap(dt, field, head, z) < _gap(shipped_ds, field, head, z) / 2


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="transfer must be one of"):
        DistillConfig(transfer="offset")
    with pytest.raises(ValueError, match="steps"):
        DistillConfig(steps=0)
    with pytest.raises(ValueError, match="lr > 0"):
        DistillConfig(lr=0.0)
    with pytest.raises(ValueError, match="faces must be one of"):
        DistillConfig(faces="true")
    with pytest.raises(ValueError, match="train must be one of"):
        DistillConfig(train="hyper_last")
    for pool in (-1, 2.5, True):
        with pytest.raises(ValueError, match="pool must be an integer >= 0"):
            DistillConfig(pool=pool)
    for points in (0, 4, True, 5.0):
        with pytest.raises(ValueError, match="grid_points must be an odd integer"):
            FieldSettings(grid_points=points)
    with pytest.raises(ValueError, match="grid >= 0"):
        FieldSettings(grid=-0.5)
    with pytest.raises(ValueError, match="FieldSettings"):
        DistillConfig(field={"ridge": 1e-3})
    with pytest.raises(ValueError, match="has no field 'init'"):
        DistillConfig.from_dict({"init": "copy"})
    # a stored config without the field's grid settings loads with the default 3x3x3 field
    stored = DistillConfig(field=FieldSettings(ridge=3e-3)).to_dict()
    del stored["field"]["grid"], stored["field"]["grid_points"]
    assert DistillConfig.from_dict(stored).field == FieldSettings(ridge=3e-3, grid=0.5, grid_points=3)


def _fit_spy(head, shipped_ds, config):
    """Run ``fit_to_transfer`` with a displacement that records the faces it is given."""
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
    losses = fit_to_transfer(dt, shipped_ds, head, ex.target, z_ref, params, config, displacement)
    return losses, seen


def test_pool_transfers_the_models_faces_once(head, shipped_ds):
    """With ``pool`` the transfer runs once, before the first step, on at most the faces the steps
    draw in all; ``faces="model"`` hands it the morphable model's faces, not D_S's reconstructions."""
    config = DistillConfig(steps=12, samples_per_step=2, pool=5, faces="model")
    losses, seen = _fit_spy(head, shipped_ds, config)
    assert len(losses) == 12 and len(seen) == 1 and seen[0].shape == (5, *head.v_template.shape)
    beta, psi = pool_coefficients(head, config)
    torch.testing.assert_close(seen[0], head(beta, psi))
    with torch.no_grad():
        reconstructed = shipped_ds.deform_template(head, shipped_ds.encode(beta, psi))
    assert (seen[0] - reconstructed).norm(dim=-1).mean() > 1e-5  # D_S's own error, about 0.2 mm

    _, seen = _fit_spy(head, shipped_ds, DistillConfig(steps=3, samples_per_step=2, pool=100))
    assert len(seen) == 1 and len(seen[0]) == 6  # never more than 3 steps x 2 faces

    fresh = DistillConfig(steps=3, samples_per_step=2)
    _, seen = _fit_spy(head, shipped_ds, fresh)
    assert [len(s) for s in seen] == [2, 2, 2]  # the default: fresh D_S faces every step
    with torch.no_grad():
        beta, psi = head.sample_coefficients(2, generator=step_generator(fresh.seed + 7919, 1))
        torch.testing.assert_close(seen[0], shipped_ds.deform_template(head, shipped_ds.encode(beta, psi)))


def test_fit_on_a_pool_of_model_faces_approaches_the_copy_of_them(head, shipped_ds):
    ex = load_exemplar("goblin")
    config = DistillConfig(steps=40, samples_per_step=2, pool=20, faces="model")
    dt, history = distill(shipped_ds, ex, config, model=head, progress=False)
    assert len(history["loss"]) == 40 and history["loss"][-1] < history["loss"][0] / 3
    beta, psi = head.sample_coefficients(3, generator=torch.Generator().manual_seed(5))
    z = shipped_ds.encode(beta, psi)
    with torch.no_grad():
        want = head(beta, psi) + (ex.target - ex.source)
        gap_before = (shipped_ds.deform_template(head, z) - want).square().mean().sqrt()
        gap_after = (dt.deform_template(head, z) - want).square().mean().sqrt()
    assert gap_after < gap_before / 2


def test_distill_leaves_ds_as_it_was(head, shipped_ds):
    before = {k: v.clone() for k, v in shipped_ds.state_dict().items()}
    grads = [p.requires_grad for p in shipped_ds.parameters()]
    distill(shipped_ds, load_exemplar("elf"), DistillConfig(steps=2, samples_per_step=1), model=head, progress=False)
    assert all(torch.equal(before[k], v) for k, v in shipped_ds.state_dict().items())
    assert [p.requires_grad for p in shipped_ds.parameters()] == grads
