"""MAGE's reconstruction quality per input kind, against the true faces; writes data/synthetic/mage_quality.json.

    python benchmarks/mage_quality.py [--faces 10] [--refine-steps 100] [--mage FILE] [--no-write] [--l-enc]

Held-out identities (``lego.metrics.held_out_coefficients``: coefficients no
training drew), neutral and with expressions, each given to the shipped MAGE
in every input kind of :mod:`lego.mage.quality` (template, Loop-2, 25 %
simplified, the face-mask crop scored on the face region, a noisy 3k-point
cloud, and the ``midpoint`` remesh that training never saw). Printed per kind:
the RMS error (mm, template vertices) of ``D_S(MAGE(input))`` and of MAGE plus
the :func:`lego.mage.refine_latent` polish (what ``lego stylize`` does), the
expression-displacement error of each, the encode and refine times; beside them
``fit_latent`` on the template mesh, which knows the correspondence (D_S's
floor), and the issue's goals (1.5x that anchor for meshes, 2x for masks and
clouds).

The table is what notebook 05 shows; ``--no-write`` only prints.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lego.assets import head_files, load_mage, load_model
from lego.checkpoints import load_network
from lego.mage import DEFAULT_REFINE_STEPS
from lego.mage import load_mage as load_mage_file
from lego.mage.quality import evaluation_inputs, mage_errors
from lego.metrics import held_out_coefficients
from lego.pretrain import fit_latent
from lego.utils import atomic_path

GOAL_FACTOR = {"template": 1.5, "loop2": 1.5, "simplified": 1.5, "midpoint": 1.5, "crop": 2.0, "cloud": 2.0}


def fit_latent_mm(ds, model, shape, expression) -> float:
    """Mean RMS error (mm) of ``fit_latent`` (template topology, correspondence known)."""
    truth = model(shape, expression).detach()
    errs = []
    for b in range(len(shape)):
        fit = fit_latent(ds, model, truth[b])
        rec = ds.deform_template(model, fit.z)[0].detach()
        errs.append(float((rec - truth[b]).square().sum(-1).mean().sqrt()) * 1000)
    return float(np.mean(errs))


def l_enc_figures(ds, model, shipped) -> dict:
    """Held-out L_enc (held-out faces in held-out topologies, as ``lego train-mage`` reports it)."""
    from dataclasses import replace

    from lego.mage import MAGE, MAGEConfig, MAGETrainConfig, evaluate_mage, topology_pool
    from lego.mage.train import warm_start_projection

    cfg = MAGETrainConfig.tiny(seed=0)
    held_out = topology_pool(model, replace(cfg, seed=1000))
    count = 2 * len(held_out)
    fresh = MAGE.for_network(ds, model, MAGEConfig.tiny(), seed=0)
    figures = {"mean_latent": evaluate_mage(fresh, ds, model, held_out, count=count, config=cfg)}
    warm_start_projection(fresh, ds, model, topology_pool(model, cfg), cfg)
    figures["warm_start_only"] = evaluate_mage(fresh, ds, model, held_out, count=count, config=cfg)
    figures["shipped"] = evaluate_mage(shipped, ds, model, held_out, count=count, config=cfg)
    print("\nheld-out L_enc: " + ", ".join(f"{k} {v:.3f}" for k, v in figures.items()))
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--faces", type=int, default=10, help="held-out faces per condition")
    parser.add_argument("--refine-steps", type=int, default=DEFAULT_REFINE_STEPS)
    parser.add_argument("--mage", type=Path, default=None, help="a MAGE file (default: the shipped one)")
    parser.add_argument("--no-write", action="store_true", help="print only")
    parser.add_argument("--l-enc", action="store_true",
                        help="also print held-out L_enc of the mean latent, the ridge warm start alone and the "
                             "shipped MAGE (about 2 more minutes)")
    args = parser.parse_args()

    model = load_model("tiny")
    ds, _ = load_network(head_files("tiny").ds_path())
    mage = load_mage(ds=ds) if args.mage is None else load_mage_file(args.mage, ds=ds)
    inputs = evaluation_inputs(model)
    report: dict = {"faces": args.faces, "refine_steps": args.refine_steps, "conditions": {}}
    start = time.perf_counter()
    for condition, expression_std in (("neutral", 0.0), ("expressive", 1.0)):
        shape, expression = held_out_coefficients(model, args.faces, expression_std=expression_std)
        anchor = fit_latent_mm(ds, model, shape, expression)
        rows = mage_errors(mage, ds, model, shape, expression, inputs=inputs, refine_steps=args.refine_steps)
        report["conditions"][condition] = {"fit_latent_mm": anchor, "kinds": rows}
        print(f"\n{condition} faces ({args.faces}): fit_latent on the template mesh {anchor:.2f} mm")
        print(f"{'input':11s} {'verts':>6s} {'MAGE mm':>8s} {'+refine':>8s} {'goal':>6s} {'expr mm':>8s} "
              f"{'+refine':>8s} {'s/face':>7s} {'+refine':>8s}")
        for kind, r in rows.items():
            goal = GOAL_FACTOR[kind] * anchor

            def cell(key: str, width: int = 8, digits: int = 2) -> str:
                return f"{r[key]:{width}.{digits}f}" if key in r else f"{'-':>{width}s}"

            print(f"{kind:11s} {r['vertices']:6d} {cell('mage_mm')} {cell('refined_mm')} {goal:6.2f} "
                  f"{cell('expression_mm')} {cell('refined_expression_mm')} {cell('seconds', 7, 3)} "
                  f"{cell('refine_seconds', 8, 3)}")
    if args.l_enc:
        report["l_enc"] = l_enc_figures(ds, model, mage)
    report["seconds"] = round(time.perf_counter() - start, 1)
    print(f"\n{report['seconds']} s in all (torch threads: {torch.get_num_threads()})")
    if not args.no_write:
        out = head_files("tiny").folder() / "mage_quality.json"
        with atomic_path(out) as tmp:
            Path(tmp).write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
