"""What stands between the ``auto`` preset's D_T and its transfer: the transfer's own error, and the network's.

For each shipped style, on the 10 held-out faces of ``lego.metrics.stylization_errors``
(measured as ``benchmarks/table1.py`` measures, fractions of the style's displacement):

- ``transfer on true faces``: the ``auto`` settings' ``HybridTransfer`` applied to the
  morphable model's true faces, no D_S and no network: what a perfect fit of
  the auto recipe's targets (``lego.recipes.RECIPES["auto"]``) would leave;
- ``auto D_T``: the shipped ``dt_STYLE_auto.pt``.

Then the network's error against its own target, ``|D_T(z) - transfer(M)|`` in mm, on the
first faces of its pool (the faces it was fitted to) and on fresh faces. When the
two are alike the fit does not overfit its pool, and what is left is the network's capacity.

    python benchmarks/auto_fit.py [--faces 50]

About a minute on one core.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from lego.assets import dt_path, head_files, load_exemplar, load_model
from lego.checkpoints import load_dt, load_network
from lego.distill import DistillConfig, pool_coefficients
from lego.metrics import stylization_errors
from lego.morphable import MorphableModel
from lego.styles import STYLES
from lego.transfers import HybridTransfer


class TransferOfTrueFaces(torch.nn.Module):
    """A transfer applied to the model's own face, with the network interface ``stylization_errors`` takes."""

    def __init__(self, transfer: HybridTransfer) -> None:
        super().__init__()
        self.transfer = transfer

    def encode(self, shape: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        return torch.cat([shape, expression], -1)  # the "latent" is the coefficients themselves

    def deform_template(self, model: MorphableModel, z: torch.Tensor) -> torch.Tensor:
        faces = model(z[:, :model.n_shape], z[:, model.n_shape:])
        return self.transfer.transfer(faces.double()).float()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--faces", type=int, default=50, help="faces for the network-against-target check")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model("tiny")
    ds, _ = load_network(head_files("tiny").ds_path())
    rms = lambda d: float(d.square().sum(-1).mean().sqrt()) * 1000  # noqa: E731  mm
    print(f"{'':8s} {'transfer on true faces':>24s} {'auto D_T':>16s}   D_T against its target, mm: pool / fresh")
    rows = []
    for style in STYLES:
        dt, payload = load_dt(dt_path(style, "auto"), ds)
        config = DistillConfig.from_dict(payload["extra"]["distill_config"])
        exemplar = load_exemplar(style)
        transfer = HybridTransfer(model, exemplar.source, exemplar.target, **config.field.kwargs())
        ideal = stylization_errors(TransferOfTrueFaces(transfer), model, style)
        ours = stylization_errors(dt, model, style)
        beta, psi = pool_coefficients(model, config)  # the faces it was fitted to
        fresh = model.sample_coefficients(args.faces, generator=torch.Generator().manual_seed(99))
        gaps = []
        for b, p in ((beta[:args.faces], psi[:args.faces]), fresh):
            with torch.no_grad():
                want = transfer.transfer(model(b, p).double()).float()
                gaps.append(rms(dt.deform_template(model, dt.encode(b, p)) - want))
        row = (ideal["neutral_frac"], ideal["expressive_frac"], ours["neutral_frac"], ours["expressive_frac"])
        rows.append(row)
        print(f"{style:8s} {row[0]:11.3f} / {row[1]:.3f}    {row[2]:7.3f} / {row[3]:.3f}   {gaps[0]:.3f} / {gaps[1]:.3f}")
    m = np.mean(rows, 0)
    print(f"{'mean':8s} {m[0]:11.3f} / {m[1]:.3f}    {m[2]:7.3f} / {m[3]:.3f}")


if __name__ == "__main__":
    main()
