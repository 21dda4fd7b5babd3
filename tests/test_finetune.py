"""One-shot fine-tuning: D_S untouched, losses and ground-truth error fall, D_T bound to its D_S."""

from __future__ import annotations

import pytest
import torch

from lego.checkpoints import load_network, weights_id
from lego.encoders import load_tiny_encoder
from lego.exemplar import load_exemplar
from lego.finetune import FinetuneConfig, finetune, load_finetuned
from lego.metrics import stylization_errors
from lego.nets import SurfaceDeformationNetwork
from lego.render import HierarchicalRig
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
