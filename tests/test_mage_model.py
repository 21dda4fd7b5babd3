"""MAGE (lego.mage.model) and its training (lego.mage.train): shapes, input checks, L_enc, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lego.mage import DiffusionNetConfig
from lego.mage.model import MAGE, MAGEConfig
from lego.mage.train import MAGETrainConfig, evaluate_mage, topology_pool, train_mage
from lego.remesh import decimate
from lego.sampling import sample_point_cloud

# Small enough for a handful of seconds on 2 busy cores; the tiny presets are larger.
SMALL = MAGEConfig.tiny(net=DiffusionNetConfig.tiny(width=16, k=16), feature_dim=32, head_hidden=(32,),
                        mapper_hidden=(64,))


@pytest.fixture(scope="module")
def setup(head, shipped_ds):
    return head, shipped_ds


@pytest.fixture(scope="module")
def coarse(setup):
    model, _ = setup
    v, f = decimate(model.v_template.double().numpy(), model.faces.numpy(), vertex_count=300)
    return v, f


def test_encode_shapes_mesh_and_cloud(setup, coarse, tmp_path):
    model, ds = setup
    mage = MAGE.for_network(ds, model, SMALL)
    v, f = coarse
    z = mage.encode(v, f, cache_dir=tmp_path)
    assert z.shape == (1, ds.cfg.z_shape + ds.cfg.z_expr) and torch.isfinite(z).all()
    z_s, z_e = mage.split(z)
    assert z_s.shape == (1, ds.cfg.z_shape) and z_e.shape == (1, ds.cfg.z_expr)
    pts, _, _ = sample_point_cloud(v, f, 400, seed=0)
    zc = mage.encode(torch.as_tensor(pts), None, cache_dir=tmp_path)
    assert zc.shape == z.shape and torch.isfinite(zc).all()


def test_hks_inputs(setup, coarse, tmp_path):
    model, ds = setup
    mage = MAGE.for_network(ds, model, MAGEConfig.tiny(net=DiffusionNetConfig.tiny(width=8, k=16), hks_count=4))
    assert mage.id_net.config.in_channels == 3 + 1 + 64 + 4  # xyz, template offset, anchors, HKS
    assert mage.encode(*coarse, cache_dir=tmp_path).shape == (1, mage.z_dim)


@pytest.mark.parametrize("mutate, message", [
    (lambda v, f: (np.zeros((0, 3)), None), "non-empty"),
    (lambda v, f: (np.where(np.arange(len(v))[:, None] == 3, np.nan, v), f), "NaN"),
    (lambda v, f: (v[:10], None), "too few"),
    (lambda v, f: (v, np.where(f == f.max(), len(v) + 5, f)), "face indices"),
    (lambda v, f: (v * 1000.0, f), "align"),
    (lambda v, f: (v + np.array([2.0, 0.0, 0.0]), f), "centroid"),
])
def test_bad_inputs_rejected(setup, coarse, tmp_path, mutate, message):
    model, ds = setup
    mage = MAGE.for_network(ds, model, SMALL)
    v, f = mutate(*coarse)
    with pytest.raises(ValueError, match=message):
        mage.encode(v, f, cache_dir=tmp_path)


def test_gradients_reach_both_diffusionnets(setup, coarse, tmp_path):
    model, ds = setup
    mage = MAGE.for_network(ds, model, SMALL)
    # The mapper's last layer starts at zero (the warm-started projection head is the first
    # estimate), which blocks gradients to the branches until it has trained: give it weights.
    torch.nn.init.normal_(mage.mapper[-1].weight, std=0.1)
    z = mage.encode(*coarse, cache_dir=tmp_path)
    z.square().sum().backward()
    for net in (mage.id_net, mage.exp_net):
        grads = [p.grad for p in net.parameters() if p.grad is not None]
        assert grads and sum(float(g.abs().sum()) for g in grads) > 0


def test_short_training_lowers_l_enc(setup):
    model, ds = setup
    torch.manual_seed(0)
    # Small decimations only, so that a few steps take seconds.
    cfg = MAGETrainConfig.tiny(steps=10, batch=1, lr=3e-3, pool=dict(kinds=("decimated",), per_kind=2,
                               decimate_range=(0.08, 0.1)), bank_faces=2, warm_start=60, ridge=1e-2)
    pool = topology_pool(model, cfg)
    assert {t.kind for t in pool} == {"decimated"}
    mage = MAGE.for_network(ds, model, SMALL)
    before = evaluate_mage(mage, ds, model, pool, count=4, config=cfg)
    history = train_mage(mage, ds, model, cfg, progress=False, pool=pool)
    after = evaluate_mage(mage, ds, model, pool, count=4, config=cfg)
    assert len(history["loss"]) == 10 and all(np.isfinite(history["loss"]))
    assert np.isfinite(history["warm_start_loss"][0]) and history["bank_time"][0] > 0
    # The ridge warm start does most of it (notebook 05 and the README give the figures).
    assert after < before / 1.4, (before, after)


def test_gradient_steps_move_the_branches(setup):
    model, ds = setup
    cfg = MAGETrainConfig.tiny(steps=3, batch=1, pool=dict(kinds=("decimated",), per_kind=1,
                               decimate_range=(0.08, 0.1)), bank_faces=1, warm_start=0)
    mage = MAGE.for_network(ds, model, SMALL)
    torch.nn.init.normal_(mage.mapper[-1].weight, std=0.1)  # let gradients reach the DiffusionNets
    before = {k: v.clone() for k, v in mage.id_net.state_dict().items()}
    train_mage(mage, ds, model, cfg, progress=False)
    moved = [k for k, v in mage.id_net.state_dict().items() if not torch.equal(v, before[k])]
    assert moved, "no identity-branch parameter changed in 3 Adam steps"
