"""Faces from outside: MAGE and its refinement on inputs whose vertices are not on the true surface.

The quality table (``benchmarks/mage_quality.py``) builds every input on the true face's polygons.
Here each foreign kind of ``lego.mage.quality.FOREIGN_KINDS`` (a real Loop-2, a marching-cubes
surface of a 2 mm voxelization, the face region as a scan with holes and noise, a noisy cloud with 5 %
outliers) stands beside the projected kind it imitates, on held-out faces with expressions. Printed
per kind: vertices, the input's own RMS distance from the true surface (what a fit that follows
the input cannot beat), the RMS error (mm, template vertices; the face region for the masks) of MAGE
alone, of MAGE + ``refine_latent`` as ``lego stylize`` runs it (a cloud without its stray points,
``lego.remesh.stray_points``), and of the refinement with each ``--trim`` (input points farther than
that many times the median distance left out of the pull), and the foreign kind's refined error
over its projected twin's (the goal: at most 1.5).

    python benchmarks/foreign_inputs.py [--model tiny|ict] [--faces 4] [--trim 2.5,4] [--keep-strays]

About 4 minutes on the tiny head (2 cores).
"""

from __future__ import annotations

import argparse

import numpy as np

from lego.assets import head_files, load_mage, load_model
from lego.checkpoints import load_network
from lego.mage.quality import FOREIGN_KINDS, evaluation_inputs, foreign_inputs, mage_errors
from lego.metrics import HELD_OUT_SEED, held_out_coefficients
from lego.remesh import STRAY_FACTOR


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="tiny", choices=("tiny", "ict"))
    parser.add_argument("--faces", type=int, default=4)
    parser.add_argument("--trim", default="", help="comma-separated trims to try beside none")
    parser.add_argument("--keep-strays", action="store_true", help="read clouds with their stray points")
    args = parser.parse_args()
    model = load_model(args.model)
    head = head_files(args.model)
    ds, _ = load_network(head.ds_path())
    mage = load_mage(args.model)
    beta, psi = held_out_coefficients(model, args.faces, seed=HELD_OUT_SEED + 3)
    inputs = {**evaluation_inputs(model, tuple(dict.fromkeys(FOREIGN_KINDS.values()))), **foreign_inputs(model)}
    options = {"lr": head.refine_lr, "max_points": head.refine_points,
               "stray_factor": 0.0 if args.keep_strays else STRAY_FACTOR}
    runs = {"refined": mage_errors(mage, ds, model, beta, psi, inputs=inputs, refine_steps=head.refine_steps,
                                   **options)}
    trims = [float(t) for t in args.trim.split(",") if t]
    for trim in trims:
        runs[f"trim {trim:g}"] = mage_errors(mage, ds, model, beta, psi, inputs=inputs,
                                             refine_steps=head.refine_steps, trim=trim, **options)
    base = runs["refined"]
    print(f"{args.model} head, {args.faces} held-out faces with expressions; RMS error in mm (face region for masks)")
    print(f"{'kind':14s} {'vertices':>8s} {'input':>6s} {'MAGE':>6s} " + " ".join(f"{name:>9s}" for name in runs)
          + "   foreign / projected, refined" + "".join(f" / {name}" for name in runs if name != "refined"))
    for kind in inputs:
        row = f"{kind:14s} {base[kind]['vertices']:8d} {base[kind]['input_mm']:6.2f} {base[kind]['mage_mm']:6.2f} " + " ".join(
            f"{runs[name][kind]['refined_mm']:9.2f}" for name in runs)
        if kind in FOREIGN_KINDS:
            twin = FOREIGN_KINDS[kind]
            row += "   " + " / ".join(f"{runs[n][kind]['refined_mm'] / runs[n][twin]['refined_mm']:.2f}x" for n in runs)
        print(row, flush=True)
    for name, run in runs.items():
        ratios = [run[k]["refined_mm"] / run[t]["refined_mm"] for k, t in FOREIGN_KINDS.items()]
        print(f"{name:10s}: worst foreign / projected {max(ratios):.2f}x, mean refine time "
              f"{np.mean([r['refine_seconds'] for r in run.values()]):.2f} s")


if __name__ == "__main__":
    main()
