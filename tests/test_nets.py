"""D_S: identity at initialization, shapes, gradients, presets, checkpoints, pretraining, resume."""

from __future__ import annotations

import pytest
import torch

from lego.checkpoints import load_network, read_checkpoint, save_checkpoint, weights_id
from lego.nets import NetConfig, SurfaceDeformationNetwork, count_parameters
from lego.pretrain import PretrainConfig, fit_latent, pretrain
from lego.remesh import remesh_template

SMALL = dict(batch_size=4, points_per_face=512, log_every=1, warmup_steps=5)
#: The bound the shipped D_S stays under on held-out faces (its measured figure is in the note).
SHIPPED_RMSE_MM = 1.0


@pytest.mark.parametrize("conditioning", ["hyper", "film"])
def test_identity_map_at_initialization(head, conditioning):
    net = SurfaceDeformationNetwork.for_model(head, conditioning=conditioning)
    beta, psi = head.sample_coefficients(3, generator=torch.Generator().manual_seed(0))
    out = net.deform_template(head, net.encode(beta, psi))
    assert out.shape == (3, head.n_verts, 3)
    assert torch.allclose(out, head.v_template.expand(3, -1, -1), atol=1e-6)


def test_shapes_and_desired_topology(head):
    net = SurfaceDeformationNetwork.for_model(head)
    z = net.encode(*head.sample_coefficients(2))
    assert net.deform_points(head.v_template[:10], z).shape == (2, 10, 3)
    assert net.deform_points(head.v_template[:10].expand(2, -1, -1), z).shape == (2, 10, 3)
    verts, _, _, _ = remesh_template(head.v_template.numpy(), head.faces.numpy(), "loop1")
    assert net.deform_mesh(torch.as_tensor(verts), z, chunk=4000).shape == (2, len(verts), 3)
    z_s, z_e = net.split(z)
    assert z_s.shape == (2, net.cfg.z_shape) and z_e.shape == (2, net.cfg.z_expr)


def test_bad_input_is_rejected(head):
    net = SurfaceDeformationNetwork.for_model(head)
    with pytest.raises(ValueError, match="beta"):
        net.encode(torch.zeros(1, 3), torch.zeros(1, head.n_expr))
    with pytest.raises(ValueError, match="z must be"):
        net.deform_points(head.v_template, torch.zeros(1, 5))
    with pytest.raises(ValueError, match="points must be"):
        net.deform_points(torch.zeros(3, 10, 3), torch.zeros(2, net.cfg.z_dim))
    with pytest.raises(ValueError, match="preset"):
        NetConfig.preset("huge", 10, 10)
    with pytest.raises(ValueError, match="conditioning"):
        NetConfig(10, 10, conditioning="concat")


def test_paper_preset_has_the_paper_sizes():
    cfg = NetConfig.preset("paper", 300, 100)
    net = SurfaceDeformationNetwork(cfg, torch.zeros(3), 0.1)
    linear = lambda m: [(l.in_features, l.out_features) for l in m.net if isinstance(l, torch.nn.Linear)]  # noqa: E731
    assert linear(net.map_shape) == [(300, 512), (512, 256), (256, 256)]
    assert linear(net.map_expr) == [(100, 128), (128, 64), (64, 64)]
    assert net.deform.shapes == [(256, 3), (256, 256), (256, 256), (3, 256)]  # width 256, 3 hidden layers
    assert net.deform.hyper[0][0].out_features == 256  # hypernetwork hidden 256
    assert count_parameters(net) > 30e6


@pytest.mark.parametrize("conditioning", ["hyper", "film"])
def test_gradients_reach_mapping_and_deformation_networks(head, conditioning):
    net = SurfaceDeformationNetwork.for_model(head, conditioning=conditioning)
    # The zero-initialized last layer blocks gradients at step 0; two steps open them.
    pretrain(head, net, PretrainConfig(steps=2, **SMALL), progress=False)
    beta, psi = head.sample_coefficients(2)
    target = head(beta, psi)
    loss = (net.deform_template(head, net.encode(beta, psi)) - target).square().mean()
    net.zero_grad()
    loss.backward()
    groups = {"map_shape": net.map_shape, "map_expr": net.map_expr}
    if conditioning == "hyper":
        groups.update({f"hyper[{i}]": m for i, m in enumerate(net.deform.hyper)})
    else:
        groups.update({"film": net.deform.film})
    for name, module in groups.items():
        assert sum(float(p.grad.abs().sum()) for p in module.parameters()) > 0, name


def test_short_training_lowers_the_loss(head):
    net = SurfaceDeformationNetwork.for_model(head)
    hist = pretrain(head, net, PretrainConfig(steps=300, lr=1e-3, lr_final=1e-4, **{**SMALL, "batch_size": 8, "warmup_steps": 50}), progress=False)
    first, last = sum(hist["loss"][:5]) / 5, sum(hist["loss"][-10:]) / 10
    assert last < first / 3, (first, last)


def test_resume_is_bit_identical(head, tmp_path):
    cfg = PretrainConfig(steps=12, checkpoint_every=4, **SMALL)
    straight = SurfaceDeformationNetwork.for_model(head, seed=3)
    pretrain(head, straight, cfg, checkpoint_path=tmp_path / "a.pt", progress=False)
    chunked = SurfaceDeformationNetwork.for_model(head, seed=3)
    pretrain(head, chunked, cfg, checkpoint_path=tmp_path / "b.pt", stop_after=5, progress=False)
    assert read_checkpoint(tmp_path / "b.pt")["extra"]["step"] == 5
    resumed = SurfaceDeformationNetwork.for_model(head, seed=99)  # weights come from the checkpoint
    pretrain(head, resumed, cfg, checkpoint_path=tmp_path / "b.pt", resume=True, progress=False)
    for key, value in straight.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[key]), key
    assert weights_id(straight) == weights_id(resumed)
    a, b = read_checkpoint(tmp_path / "a.pt"), read_checkpoint(tmp_path / "b.pt")
    assert a["extra"]["history"] == b["extra"]["history"]
    with pytest.raises(ValueError, match="another PretrainConfig"):
        pretrain(head, resumed, PretrainConfig(steps=20, **SMALL), checkpoint_path=tmp_path / "b.pt",
                 resume=True, progress=False)


def test_checkpoints_are_weights_only_and_checked(head, tmp_path):
    net = SurfaceDeformationNetwork.for_model(head)
    path = save_checkpoint(tmp_path / "d.pt", net, extra={"note": "x"})
    raw = torch.load(path, weights_only=True)
    assert raw["id"] == weights_id(net) and raw["frame"] == net.frame
    back, payload = load_network(path, expect_config=net.cfg)
    assert weights_id(back) == weights_id(net) and payload["extra"]["note"] == "x"
    other = NetConfig.preset("tiny", head.n_shape, head.n_expr, siren_width=32)
    with pytest.raises(ValueError, match="siren_width"):
        load_network(path, expect_config=other)
    with pytest.raises(ValueError, match="fine-tuned from"):
        load_network(path, expect_source_id="0123456789abcdef")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="not a lego checkpoint"):
        read_checkpoint(garbage)

    class Evil:
        def __reduce__(self):
            return (print, ("ran code",))

    torch.save({"format": "lego-checkpoint-v1", "evil": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="not a lego checkpoint"):
        read_checkpoint(tmp_path / "evil.pt")


def test_fit_latent_rejects_wrong_topology(head):
    net = SurfaceDeformationNetwork.for_model(head)
    with pytest.raises(ValueError, match="template topology"):
        fit_latent(net, head, torch.zeros(10, 3))
    nan = head.v_template.clone()
    nan[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        fit_latent(net, head, nan)


def test_shipped_ds_reconstructs_held_out_faces(head):
    from lego.assets import head_files
    from lego.metrics import displacement_rms_mm, held_out_coefficients, reconstruction_errors, template_topologies

    ds, payload = load_network(head_files("tiny").ds_path(), expect_config=NetConfig.preset("tiny", head.n_shape, head.n_expr))
    assert payload["kind"] == "D_S" and payload["extra"]["pretrain_config"]["sampler"] == "sims"
    beta, psi = held_out_coefficients(head, n=16)
    errors = reconstruction_errors(ds, head, template_topologies(head, ("original", "simplified")), beta, psi)
    moved = displacement_rms_mm(head, beta, psi)
    for name, e in errors.items():
        assert e["rmse_mm"] < SHIPPED_RMSE_MM, (name, e)
        assert e["rmse_mm"] < moved / 4, (name, e, moved)
    fit = fit_latent(ds, head, head(beta[:1], psi[:1])[0].detach(), steps=200)
    assert fit.rmse_mm < SHIPPED_RMSE_MM and fit.history[-1] < fit.history[0] / 3
