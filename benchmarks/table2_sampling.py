"""The paper's Table 2 on the tiny head: D_S trained with SIMS, hybrid and vertex sampling.

Each sampler trains the same network (tiny preset, same seed, same steps, same
number of points per step); the reconstruction error on held-out (beta, psi)
is measured at the vertices of four meshes lying on the template surface.

    python benchmarks/table2_sampling.py [--steps 4000] [--out table2.json]

The paper's figures (x1e-5, FLAME): SIMS 1.790 / 1.635 / 1.612 / 1.591,
hybrid 2.300 / 2.019 / 2.138 / 2.118, vertex 1.955 / 5.866 / 3.258 / 2.959
(original / simplified / Loop-1 / Loop-2).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from lego import seed_everything
from lego.assets import load_model
from lego.metrics import (
    TABLE2_TOPOLOGIES,
    displacement_rms_mm,
    held_out_coefficients,
    reconstruction_errors,
    template_topologies,
)
from lego.nets import SurfaceDeformationNetwork
from lego.pretrain import PretrainConfig, pretrain

PAPER = {"sims": (1.790, 1.635, 1.612, 1.591), "hybrid": (2.300, 2.019, 2.138, 2.118),
         "vertex": (1.955, 5.866, 3.258, 2.959)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=4000,
                        help="steps per sampler (table2.json: 4000; the shipped D_S trained 12000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="also write the table as JSON here")
    args = parser.parse_args()
    model = load_model("tiny")
    topologies = template_topologies(model)
    beta, psi = held_out_coefficients(model)
    print(f"held-out faces: {len(beta)}, {displacement_rms_mm(model, beta, psi):.2f} mm RMS from the template")
    rows = {}
    for sampler in ("sims", "hybrid", "vertex"):
        seed_everything(args.seed)
        overrides = {"sampler": sampler, "seed": args.seed}
        if args.steps:
            overrides["steps"] = args.steps
        cfg = PretrainConfig.preset("tiny", **overrides)
        net = SurfaceDeformationNetwork.for_model(model, seed=args.seed)
        t0 = time.perf_counter()
        pretrain(model, net, cfg, progress=False)
        rows[sampler] = reconstruction_errors(net, model, topologies, beta, psi)
        rows[sampler]["train_seconds"] = round(time.perf_counter() - t0, 1)
    header = " ".join(f"{t:>18s}" for t in TABLE2_TOPOLOGIES)
    print(f"\nMSE x1e-5 m^2 (RMSE mm)   {header}")
    for sampler, row in rows.items():
        cells = " ".join(f"{row[t]['mse'] * 1e5:8.3f} ({row[t]['rmse_mm']:5.2f})" for t in TABLE2_TOPOLOGIES)
        print(f"{sampler:8s} {row['train_seconds']:6.0f} s      {cells}")
    print("\npaper (x1e-5, FLAME)      " + " ".join(f"{t:>18s}" for t in TABLE2_TOPOLOGIES))
    for sampler, vals in PAPER.items():
        print(f"{sampler:26s}" + " ".join(f"{v:18.3f}" for v in vals))
    order = sorted(rows, key=lambda s: sum(rows[s][t]["mse"] for t in TABLE2_TOPOLOGIES))
    print("\nours, best to worst by mean MSE over the four topologies:", " < ".join(order))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    torch.set_num_threads(max(1, torch.get_num_threads()))
    main()
