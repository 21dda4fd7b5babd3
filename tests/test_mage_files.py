"""MAGE on disk (lego.mage.files), alignment (lego.mage.align), refinement (lego.mage.fit), quality inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import lego.checkpoints
from lego.assets import head_files
from lego.assets import load_mage as load_shipped_mage
from lego.mage import DiffusionNetConfig, align_to_template, load_mage, refine_latent, save_mage
from lego.mage.model import MAGE, MAGEConfig
from lego.mage.quality import INPUT_KINDS, evaluation_inputs
from lego.mage.train import MAGETrainConfig, topology_pool, warm_start_projection
from lego.remesh import closest_point

SMALL = MAGEConfig.tiny(net=DiffusionNetConfig.tiny(width=16, k=16), feature_dim=16, head_hidden=(16,),
                        mapper_hidden=(32,), anchor_channels=8)


@pytest.fixture(scope="module")
def setup(head, shipped_ds):
    return head, shipped_ds


@pytest.fixture(scope="module")
def face(setup):
    model, _ = setup
    beta, psi = model.sample_coefficients(1, generator=torch.Generator().manual_seed(7))
    return model(beta, psi)[0].detach().double().numpy()


def test_save_load_round_trip(setup, face, tmp_path):
    model, ds = setup
    mage = MAGE.for_network(ds, model, SMALL, seed=3)
    with torch.no_grad():
        for p in mage.parameters():  # non-zero heads, so the round trip compares real outputs
            p.add_(0.01 * torch.randn_like(p))
    path = save_mage(tmp_path / "m.pt", mage, ds, extra={"note": "test"})
    back = load_mage(path, ds=ds)
    assert back.config == mage.config and back.extra["note"] == "test"
    for name, t in mage.state_dict().items():
        assert torch.equal(back.state_dict()[name], t), name
    f = model.faces.numpy()
    z0, z1 = mage.eval().encode(face, f, cache=False), back.encode(face, f, cache=False)
    torch.testing.assert_close(z0, z1)


def test_shipped_mage_loads_and_encodes(setup):
    from lego.metrics import held_out_coefficients

    model, ds = setup
    mage = load_shipped_mage()
    shape, expression = held_out_coefficients(model, 4, expression_std=0.5)
    ratios = []
    for b in range(4):
        face = model(shape[b:b + 1], expression[b:b + 1])[0].detach().double().numpy()
        z = mage.encode(face, model.faces.numpy())
        assert z.shape == (1, ds.cfg.z_shape + ds.cfg.z_expr)
        with torch.no_grad():
            rec = ds.deform_template(model, z)[0].numpy()
            mean = ds.deform_template(model, mage.z_mean[None])[0].numpy()
        err, err_mean = (np.sqrt(((r - face) ** 2).sum(1).mean()) for r in (rec, mean))
        ratios.append(err / err_mean)
    # Held-out faces, mild expressions: far better than answering the mean latent.
    assert np.mean(ratios) < 0.5, ratios  # measured 0.42, 0.27, 0.24, 0.22


def test_load_refuses_another_ds_and_other_files(setup, tmp_path):
    model, ds = setup
    mage = MAGE.for_network(ds, model, SMALL)
    path = save_mage(tmp_path / "m.pt", mage, ds)
    other = lego.checkpoints.load_network(head_files("tiny").ds_path())[0]
    with torch.no_grad():
        next(other.parameters()).add_(1e-3)
    with pytest.raises(ValueError, match="encodes for the D_S"):
        load_mage(path, ds=other)
    with pytest.raises(ValueError, match="not a MAGE file"):
        load_mage(head_files("tiny").ds_path(), ds=other)
    with pytest.raises(FileNotFoundError, match="train-mage"):
        load_mage(tmp_path / "missing.pt", ds=other)


def test_load_refuses_forged_config_before_allocating(setup, tmp_path):
    model, ds = setup
    path = save_mage(tmp_path / "m.pt", MAGE.for_network(ds, model, SMALL), ds)
    payload = torch.load(path, weights_only=True)
    payload["net_config"]["mage"]["net"]["width"] = 100_000
    torch.save(payload, tmp_path / "forged.pt")
    with pytest.raises(ValueError, match="parameters|shape"):
        load_mage(tmp_path / "forged.pt", ds=ds)
    payload["net_config"]["mage"]["net"]["width"] = 16
    payload["net_config"]["z_shape"] = 0
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not valid"):
        load_mage(tmp_path / "bad.pt", ds=ds)


def test_align_recovers_a_rotated_scaled_face(setup, face):
    model, _ = setup
    r = Rotation.from_euler("xyz", [25, -40, 15], degrees=True).as_matrix()
    moved = 1000.0 * face @ r.T + np.array([12.0, -150.0, 30.0])  # millimetres, turned, shifted
    fit = align_to_template(moved, model)
    assert fit.converged and abs(fit.scale - 1e-3) < 3e-5
    # The same face given in the head's frame lands in the same place: the fit is equivariant.
    direct = align_to_template(face, model)
    assert np.sqrt(((fit.verts - direct.verts) ** 2).sum(1).mean()) < 2e-4
    # With the model in the loop the face's own shape no longer pulls the pose: the face comes back.
    assert np.sqrt(((fit.verts - face) ** 2).sum(1).mean()) < 5e-4 and fit.rms < 5e-4
    assert abs(fit.rotation_degrees - np.degrees(Rotation.from_matrix(r).magnitude())) < 0.5
    template = model.v_template.double().numpy()
    fit_t = align_to_template(template @ r.T * 2.0 + 1.0, model)
    assert np.abs(fit_t.verts - template).max() < 5e-4  # the template itself: to ICP's stopping tolerance


def test_align_rejects_flat_and_tiny_inputs(setup):
    model, _ = setup
    flat = np.random.default_rng(0).uniform(size=(50, 3)) * np.array([1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="plane"):
        align_to_template(flat, model)
    with pytest.raises(ValueError, match="too few"):
        align_to_template(np.eye(3), model)


def test_refine_latent_lowers_surface_error(setup, face):
    model, ds = setup
    mage = MAGE.for_network(ds, model, SMALL)
    z0 = mage.z_mean[None].clone()
    # From the mean latent, with only a light pull back toward it (the default pulls harder toward
    # MAGE's own prediction, which a real call starts from).
    z = refine_latent(ds, model, z0, face, steps=40, z_std=mage.z_std, prior=1e-4)
    tv = model.faces.numpy()

    def surface_rms(zz):
        rec = ds.deform_template(model, zz)[0].detach().double().numpy()
        return np.sqrt(np.mean(closest_point(rec, tv, face)[3] ** 2))

    assert surface_rms(z) < 0.6 * surface_rms(z0)
    assert torch.equal(refine_latent(ds, model, z0, face, steps=0), z0)


def test_refine_latents_adam_is_torchs():
    from lego.mage.fit import _Adam

    g = torch.Generator().manual_seed(0)
    ours = torch.randn(1, 8, generator=g)
    theirs = ours.clone().requires_grad_(True)
    reference = torch.optim.Adam([theirs], lr=0.05)
    adam = _Adam(ours, 0.05)
    for _ in range(20):
        grad = torch.randn(1, 8, generator=g)
        theirs.grad = grad.clone()
        reference.step()
        adam.step(grad)
    torch.testing.assert_close(ours, theirs.detach(), rtol=1e-5, atol=1e-7)


def test_refine_latent_rejects_bad_input(setup, face):
    model, ds = setup
    z0 = torch.zeros(1, ds.cfg.z_dim)
    bad = face.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        refine_latent(ds, model, z0, bad)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        refine_latent(ds, model, z0, face[:, :2])
    with pytest.raises(ValueError, match="one latent"):
        refine_latent(ds, model, torch.zeros(2, ds.cfg.z_dim), face)
    with pytest.raises(ValueError, match="steps"):
        refine_latent(ds, model, z0, face, steps=-1)
    with pytest.raises(ValueError, match="max_points >= 3, got 2 and 2"):
        refine_latent(ds, model, z0, face, max_points=2)


def test_refine_latent_fits_a_seeded_subset_of_a_large_input(setup, face):
    model, ds = setup
    z0 = torch.zeros(1, ds.cfg.z_dim)
    dense = np.concatenate([face, face + 1e-4])  # twice the points: only max_points take part
    few = refine_latent(ds, model, z0, dense, steps=3, max_points=len(face))
    again = refine_latent(ds, model, z0, dense, steps=3, max_points=len(face))
    assert torch.equal(few, again)  # the subset is seeded: the same call gives the same latent
    assert not torch.equal(few, refine_latent(ds, model, z0, dense, steps=3))  # all of them: another fit


def test_warm_start_beats_the_mean(setup):
    model, ds = setup
    cfg = MAGETrainConfig.tiny(pool=dict(kinds=("original", "decimated"), per_kind=1), warm_start=80, ridge=1e-2)
    mage = MAGE.for_network(ds, model, SMALL)
    pool = topology_pool(model, cfg)
    fit = warm_start_projection(mage, ds, model, pool, cfg)
    mean_loss = float(mage.z_std.square().sum())  # L_enc of always answering z_mean (about)
    assert fit < 0.7 * mean_loss, (fit, mean_loss)
    assert mage.projection.weight.abs().sum() > 0


def test_evaluation_inputs_lie_on_the_face(setup, face):
    model, _ = setup
    inputs = evaluation_inputs(model, kinds=("simplified", "crop", "cloud", "midpoint"))
    tf = model.faces.numpy()
    for kind, inp in inputs.items():
        pts = inp.verts_on(tf, face)
        assert np.sqrt(np.mean(closest_point(face, tf, pts)[3] ** 2)) < 1e-9, kind
        if inp.faces is not None:
            assert inp.faces.max() < len(pts)
    assert inputs["cloud"].faces is None and set(inputs) <= set(INPUT_KINDS)
