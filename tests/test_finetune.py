"""One-shot fine-tuning: D_S untouched, losses and ground-truth error fall, D_T bound to its D_S."""

from __future__ import annotations

import pytest
import torch

from lego.assets import dt_path, head_files, load_encoder, load_exemplar
from lego.checkpoints import load_dt, load_network, weights_id
from lego.finetune import PRESETS, FinetuneConfig, finetune
from lego.losses import LossWeights
from lego.metrics import stylization_errors
from lego.nets import SurfaceDeformationNetwork
from lego.render import HierarchicalRig
from lego.styles import STYLES
from lego.transfers import CopyTransfer, TransferNetwork


@pytest.fixture(scope="module")
def run(head, tmp_path_factory):
    ds, _ = load_network(head_files("tiny").ds_path())
    before = {k: v.clone() for k, v in ds.state_dict().items()}
    rig = HierarchicalRig.default(head, image_size=64)
    out = tmp_path_factory.mktemp("dt") / "dt_goblin.pt"
    dt, history = finetune(ds, load_exemplar("goblin"), rig, load_encoder(), FinetuneConfig(steps=12, log_every=1),
                           model=head, out=out, progress=False)
    return ds, before, dt, history, out


def test_ds_is_bit_identical_after_finetuning(run):
    ds, before, _, _, _ = run
    for key, value in ds.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_short_run_lowers_l_vert_and_the_ground_truth_error(head, run):
    ds, _, dt, history, _ = run
    assert history["raw_vert"][-1] < history["raw_vert"][0] / 2
    before, after = stylization_errors(ds, head, "goblin", n=4), stylization_errors(dt, head, "goblin", n=4)
    assert after["neutral_mm"] < 0.9 * before["neutral_mm"], (before, after)
    # The mapping networks are frozen: D_T reads latents exactly as D_S does.
    assert torch.equal(dt.map_shape.net[0].weight, ds.map_shape.net[0].weight)


def test_finetuned_network_refuses_another_ds(head, run):
    ds, _, dt, _, out = run
    loaded, payload = load_dt(out, ds)
    assert weights_id(loaded) == weights_id(dt) and payload["extra"]["style"] == "goblin"
    other = SurfaceDeformationNetwork.for_model(head, seed=5)
    with pytest.raises(ValueError, match="fine-tuned from"):
        load_dt(out, other)
    with pytest.raises(ValueError, match="not a fine-tuned"):
        load_dt(head_files("tiny").ds_path(), ds)


def test_bad_configs_are_rejected():
    with pytest.raises(ValueError, match="style"):
        FinetuneConfig(style="sideways")
    with pytest.raises(ValueError, match="train"):
        FinetuneConfig(train="everything")
    with pytest.raises(ValueError, match="preset"):
        FinetuneConfig.preset("huge")


def test_d_t_is_stored_as_its_difference_from_d_s(run, head, tmp_path):
    ds, _, dt, _, out = run
    payload = torch.load(out, weights_only=True)
    stored = sum(v.numel() for v in payload["state_dict"].values())
    assert 0 < stored < sum(v.numel() for v in dt.state_dict().values()) / 10  # hyper_bias: a few biases
    assert payload["base_id"] == weights_id(ds)
    with pytest.raises(ValueError, match="base="):
        load_network(out)  # without the D_S it was saved against, a delta cannot be rebuilt
    with pytest.raises(ValueError, match="same config"):
        from lego.checkpoints import save_checkpoint
        from lego.nets import NetConfig
        other = SurfaceDeformationNetwork(NetConfig.preset("tiny", head.n_shape, head.n_expr, siren_width=32),
                                          ds.centre, float(ds.scale))
        save_checkpoint(tmp_path / "x.pt", dt, base=other)


def test_only_the_chosen_part_trains(run):
    ds, _, dt, _, _ = run
    changed = {k for k, v in dt.state_dict().items() if not torch.equal(v, ds.state_dict()[k])}
    assert changed and all(k.startswith("deform.hyper.") and k.endswith(".bias") for k in changed), changed


@pytest.mark.parametrize("style", sorted(STYLES))
def test_shipped_d_t_loads_against_the_shipped_d_s_and_stylizes_unseen_faces(head, style):
    ds, _ = load_network(head_files("tiny").ds_path())
    dt, payload = load_dt(dt_path(style, "tiny"), ds)
    assert payload["extra"]["style"] == style
    assert (payload["extra"]["method"], payload["extra"]["recipe"]) == ("finetune", "tiny")
    assert FinetuneConfig.from_dict(payload["extra"]["finetune_config"]) == FinetuneConfig.preset("tiny")
    floor, ours = stylization_errors(ds, head, style, n=4), stylization_errors(dt, head, style, n=4)
    # The untouched D_S misses the whole style (fraction ~1); the shipped D_T removes more than half of it.
    assert floor["neutral_frac"] > 0.95 and ours["neutral_frac"] < 0.5, (floor, ours)
    assert ours["expressive_frac"] < 0.6
    # Animation survives: the expression displacement's error stays under 40% of its size
    # (a D_T that ignored z_e would score 100%; the untouched D_S scores 13-20% against the stylized truth).
    assert ours["expression_mm"] < 0.4 * ours["expression_rms_mm"]


def test_exemplar_offset_reference_reproduces_the_exemplar(head):
    ds, _ = load_network(head_files("tiny").ds_path())
    ex = load_exemplar("cartoon")
    offset = TransferNetwork(ds, CopyTransfer.of(ex))
    with torch.no_grad():
        z = ds.encode(ex.shape, ex.expression)
        err = (offset.deform_template(head, z)[0] - ex.target).norm(dim=-1).square().mean().sqrt()
        rec = (ds.deform_template(head, z)[0] - ex.source).norm(dim=-1).square().mean().sqrt()
    assert torch.allclose(err, rec, atol=1e-6)  # exactly D_S's reconstruction error, moved by the style


def test_paper_preset_runs_at_the_paper_size(head):
    # The official recipe on a paper-size network (about 35 M parameters), two steps on CPU.
    ds = SurfaceDeformationNetwork.for_model(head, preset="paper")
    config = FinetuneConfig.preset("paper", steps=2, log_every=1)
    assert config.train == "hyper" and config.weights == LossWeights.official()
    dt, history = finetune(ds, load_exemplar("elf"), HierarchicalRig.default(head, image_size=48), load_encoder(),
                           config, model=head, progress=False)
    assert all(torch.isfinite(torch.tensor(v)).all() for v in history.values())
    changed = {k.split(".")[0] for k, v in dt.state_dict().items() if not torch.equal(v, ds.state_dict()[k])}
    assert changed == {"deform"}  # the mapping networks stay frozen


def _state(module: torch.nn.Module) -> tuple[list[bool], list[bool]]:
    return [p.requires_grad for p in module.parameters()], [m.training for m in module.modules()]


@pytest.mark.parametrize("mode", ["train", "frozen"])
def test_finetune_and_fit_latent_leave_the_callers_networks_as_they_were(head, mode):
    from lego.pretrain import fit_latent

    ds, _ = load_network(head_files("tiny").ds_path())
    encoder = load_encoder()
    for module in (ds, encoder):
        module.train(mode == "train")
        for i, p in enumerate(module.parameters()):
            p.requires_grad_(mode == "train" or i % 2 == 0)  # a mixed state must come back too
    before = _state(ds), _state(encoder)
    rig = HierarchicalRig.default(head, image_size=32)
    finetune(ds, load_exemplar("elf"), rig, encoder, FinetuneConfig(steps=1), model=head, progress=False)
    assert (_state(ds), _state(encoder)) == before
    fit_latent(ds, head, load_exemplar("elf").source, steps=2)
    assert _state(ds) == before[0]


def test_presets_are_the_papers_and_bad_values_are_refused():
    assert PRESETS == ("tiny", "paper")
    with pytest.raises(ValueError, match="unknown preset"):
        FinetuneConfig.preset("copy")
    with pytest.raises(ValueError, match="train must be one of"):
        FinetuneConfig(train="hyper_last")
    with pytest.raises(ValueError, match="steps"):
        FinetuneConfig(steps=0)
    assert FinetuneConfig.from_dict(FinetuneConfig.preset("paper").to_dict()) == FinetuneConfig.preset("paper")
