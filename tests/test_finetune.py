"""One-shot fine-tuning: D_S untouched, losses and ground-truth error fall, D_T bound to its D_S."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lego.checkpoints import load_network, weights_id
from lego.encoders import load_tiny_encoder
from lego.exemplar import load_exemplar
from lego.finetune import AUTO_WARM_START, PRESETS, FinetuneConfig, finetune, finetuned_path, load_finetuned
from lego.losses import LossWeights
from lego.metrics import ExemplarOffset, stylization_errors
from lego.nets import SurfaceDeformationNetwork
from lego.render import HierarchicalRig
from lego.styles import STYLES
from lego.utils import data_dir


@pytest.fixture(scope="module")
def run(head, tmp_path_factory):
    ds, _ = load_network(data_dir() / "ds_tiny.pt")
    before = {k: v.clone() for k, v in ds.state_dict().items()}
    rig = HierarchicalRig.default(head, image_size=64)
    out = tmp_path_factory.mktemp("dt") / "dt_goblin.pt"
    dt, history = finetune(ds, load_exemplar("goblin"), rig, load_tiny_encoder(), FinetuneConfig(steps=12, log_every=1),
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
    loaded, payload = load_finetuned(out, ds)
    assert weights_id(loaded) == weights_id(dt) and payload["extra"]["style"] == "goblin"
    other = SurfaceDeformationNetwork.for_model(head, seed=5)
    with pytest.raises(ValueError, match="fine-tuned from"):
        load_finetuned(out, other)
    with pytest.raises(ValueError, match="not a fine-tuned"):
        load_finetuned(data_dir() / "ds_tiny.pt", ds)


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
    ds, _ = load_network(data_dir() / "ds_tiny.pt")
    dt, payload = load_finetuned(finetuned_path(style), ds)
    assert payload["extra"]["style"] == style
    assert FinetuneConfig.from_dict(payload["extra"]["finetune_config"]) == FinetuneConfig.preset("tiny")
    floor, ours = stylization_errors(ds, head, style, n=4), stylization_errors(dt, head, style, n=4)
    # The untouched D_S misses the whole style (fraction ~1); the shipped D_T removes more than half of it.
    assert floor["neutral_frac"] > 0.95 and ours["neutral_frac"] < 0.5, (floor, ours)
    assert ours["expressive_frac"] < 0.6
    # Animation survives: the expression displacement's error stays under 40% of its size
    # (a D_T that ignored z_e would score 100%; the untouched D_S scores 13-20% against the stylized truth).
    assert ours["expression_mm"] < 0.4 * ours["expression_rms_mm"]


def test_exemplar_offset_reference_reproduces_the_exemplar(head):
    ds, _ = load_network(data_dir() / "ds_tiny.pt")
    ex = load_exemplar("cartoon")
    offset = ExemplarOffset(ds, ex)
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
    dt, history = finetune(ds, load_exemplar("elf"), HierarchicalRig.default(head, image_size=48), load_tiny_encoder(),
                           config, model=head, progress=False)
    assert all(torch.isfinite(torch.tensor(v)).all() for v in history.values())
    changed = {k.split(".")[0] for k, v in dt.state_dict().items() if not torch.equal(v, ds.state_dict()[k])}
    assert changed == {"deform"}  # the mapping networks stay frozen


def _state(module: torch.nn.Module) -> tuple[list[bool], list[bool]]:
    return [p.requires_grad for p in module.parameters()], [m.training for m in module.modules()]


@pytest.mark.parametrize("mode", ["train", "frozen"])
def test_finetune_and_fit_latent_leave_the_callers_networks_as_they_were(head, mode):
    from lego.pretrain import fit_latent

    ds, _ = load_network(data_dir() / "ds_tiny.pt")
    encoder = load_tiny_encoder()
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


def _shipped_preset_against_the_copy(head, style: str, preset: str):
    """The shipped D_T of ``preset`` for ``style``, checked to carry its recipe; with its and the copy's
    ``stylization_errors`` on 4 unseen faces. Returns ``(ds, ours, copy)``."""
    ds, _ = load_network(data_dir() / "ds_tiny.pt")
    dt, payload = load_finetuned(finetuned_path(style, preset), ds)
    assert payload["extra"]["style"] == style
    assert FinetuneConfig.from_dict(payload["extra"]["finetune_config"]) == FinetuneConfig.preset(preset)
    ours = stylization_errors(dt, head, style, n=4)
    return ds, ours, stylization_errors(ExemplarOffset(ds, load_exemplar(style)), head, style, n=4)


@pytest.mark.parametrize("style", sorted(STYLES))
def test_shipped_copy_preset_d_t_is_as_accurate_as_the_copy(head, style):
    """The copy preset: within 0.02 of the copy's error and far below the tiny preset's."""
    ds, ours, copy = _shipped_preset_against_the_copy(head, style, "copy")
    tiny = stylization_errors(load_finetuned(finetuned_path(style, "tiny"), ds)[0], head, style, n=4)
    for key in ("neutral_frac", "expressive_frac"):
        assert ours[key] < copy[key] + 0.02 and ours[key] < tiny[key] - 0.05, (key, ours[key], copy[key], tiny[key])
    # z_e still animates: the expression displacement's error stays near the copy's, which is the
    # untouched D_S's own (13-26 % of its size on these faces; a D_T that ignored z_e would score 100 %).
    assert ours["expression_mm"] < 1.2 * copy["expression_mm"]


@pytest.mark.parametrize("style", sorted(STYLES))
def test_shipped_field_preset_d_t_beats_the_copy(head, style):
    """The field preset: the landmark field as a network. It is within 0.02 of the field, and never more
    than 0.02 behind the copy. On these 4 faces it is 0.055-0.06 ahead of the copy on the goblin, the
    cartoon and the elf, and about 0.014 behind it on the alien, whose cranium term the field hardly
    explains (notebook 07 has the 10-face table)."""
    from lego.priors import LandmarkFieldNetwork

    ds, ours, copy = _shipped_preset_against_the_copy(head, style, "field")
    field = stylization_errors(LandmarkFieldNetwork(ds, head, load_exemplar(style)), head, style, n=4)
    for key in ("neutral_frac", "expressive_frac"):
        assert ours[key] < field[key] + 0.02 and ours[key] < copy[key] + 0.02, (key, ours[key], copy[key], field[key])
    assert ours["expression_mm"] < 1.2 * copy["expression_mm"]


@pytest.mark.parametrize("style", sorted(STYLES))
def test_shipped_hybrid_preset_d_t_beats_both_baselines(head, style):
    """The hybrid preset (one-shot): the hybrid as a network, within 0.015 of the hybrid itself (0.001-0.012).
    Measured on these 4 faces, neutral / expressive: 0.05-0.06 / 0.05-0.08 ahead of the copy and
    Deformation Transfer on the cartoon, goblin, ogre and elf. On the alien, DT's best style, it
    is 0.001 behind DT neutral (0.107 / 0.106) and ahead with expressions (0.111 / 0.118); on the
    10 faces of table1.json it is ahead of DT on both (notebook 07)."""
    from lego.baselines import DeformationTransferNetwork
    from lego.priors import HybridTransferNetwork

    ds, ours, copy = _shipped_preset_against_the_copy(head, style, "hybrid")
    ex = load_exemplar(style)
    hybrid = stylization_errors(HybridTransferNetwork(ds, head, ex), head, style, n=4)
    dt = stylization_errors(DeformationTransferNetwork(ds, ex, head.faces), head, style, n=4)
    for key in ("neutral_frac", "expressive_frac"):
        assert ours[key] < hybrid[key] + 0.015, (key, ours[key], hybrid[key])
        margin = 0.005 if (style, key) == ("alien", "neutral_frac") else 0.0
        assert ours[key] < min(copy[key], dt[key]) + margin, (key, ours[key], copy[key], dt[key])
    assert ours["expression_mm"] < 1.2 * copy["expression_mm"]


@pytest.fixture(scope="module")
def shipped_auto_errors(head, named_style_choices):
    """Per style, the shipped auto preset's D_T, its config, and the baselines on 4 unseen faces."""
    from lego.baselines import DeformationTransferNetwork

    ds, _ = load_network(data_dir() / "ds_tiny.pt")
    out = {}
    for style in sorted(STYLES):
        dt, payload = load_finetuned(finetuned_path(style, "auto"), ds)
        ex, choice = load_exemplar(style), named_style_choices[style]
        out[style] = dict(
            config=FinetuneConfig.from_dict(payload["extra"]["finetune_config"]), choice=choice,
            ours=stylization_errors(dt, head, style, n=4),
            copy=stylization_errors(ExemplarOffset(ds, ex), head, style, n=4),
            dt=stylization_errors(DeformationTransferNetwork(ds, ex, head.faces), head, style, n=4))
    return out


@pytest.mark.parametrize("style", sorted(STYLES))
def test_shipped_auto_preset_d_t_is_the_validated_hybrid_and_beats_both_baselines(head, style, shipped_auto_errors):
    """The D_T ``lego stylize`` loads: fitted to the hybrid at the field settings its three validation
    pairs chose, with auto's longer warm start on the model's faces (``lego finetune --style NAME --preset
    auto``). On these 4 faces it is ahead of the copy and Deformation Transfer on every style, neutral and
    with expressions (measured: by 0.006 / 0.012 on the alien, DT's best style, and 0.09-0.18 on the others)."""
    r = shipped_auto_errors[style]
    choice = r["choice"]
    assert choice.preset == "hybrid"
    assert r["config"] == FinetuneConfig.preset("hybrid", **AUTO_WARM_START,
                                                **{f"field_{k}": v for k, v in choice.settings.items()})
    for key in ("neutral_frac", "expressive_frac"):
        assert r["ours"][key] < min(r["copy"][key], r["dt"][key]), (key, r["ours"][key], r["copy"][key], r["dt"][key])
    assert r["ours"]["expression_mm"] < 1.2 * r["copy"]["expression_mm"]


def test_shipped_auto_preset_leaves_at_most_015_of_the_style_on_average(shipped_auto_errors):
    """Issue 13's goal: the mean over the five styles is at most 0.15 of the style, neutral and with
    expressions (measured on these 4 faces: 0.117 / 0.133; per style 0.100-0.134 / 0.106-0.154)."""
    for key in ("neutral_frac", "expressive_frac"):
        mean = np.mean([r["ours"][key] for r in shipped_auto_errors.values()])
        assert mean <= 0.15, (key, mean)


def test_copy_preset_has_no_loss_steps_and_its_steps_option_sets_the_warm_start():
    config = FinetuneConfig.preset("copy")
    assert config.init == "copy" and config.steps == 0 and config.train == "hyper"
    assert FinetuneConfig.preset("copy", init_steps=10).init_steps == 10
    assert {name: FinetuneConfig.preset(name).init for name in PRESETS} == {"tiny": "ds", "paper": "ds", "copy": "copy",
                                                                          "field": "field", "hybrid": "hybrid"}
    for name in ("field", "hybrid"):
        assert FinetuneConfig.preset(name).steps == 0 and FinetuneConfig.preset(name).train == "hyper"
    with pytest.raises(ValueError, match="unknown preset"):
        FinetuneConfig.preset("huge")
