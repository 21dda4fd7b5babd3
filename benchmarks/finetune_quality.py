"""One-shot fine-tuning against the procedural ground truth, with the paper's Table 1 ablations.

For each style, D_T is fine-tuned from the shipped D_S with the tiny preset (or
one ablation of it) and measured on 10 held-out identities, neutral and with
random expressions (``lego.metrics.stylization_errors``):

- neutral / expressive: vertex RMSE of D_T(z) against style(FLAME(beta, psi)),
  mm and as a fraction of the style's own displacement RMS;
- expression: RMSE of the expression displacement D_T(z_s, z_e(psi)) -
  D_T(z_s, z_e(0)) against the ground truth's, as a fraction of its RMS.

Two reference rows: the untouched D_S (no style at all: the floor to beat) and
the naive transfer that adds the exemplar's displacement M_T - M_S to every face.

    python benchmarks/finetune_quality.py [--styles goblin,elf] [--ablations] [--weights tiny|official]
                                          [--steps 300] [--out FILE]

About 2 minutes per fine-tuning run on 2 CPU cores (300 steps, 64 px rig).
"""

from __future__ import annotations

import argparse
import json
import time

from style_tables import print_mean_over_styles  # benchmarks/style_tables.py, beside this script

from lego import seed_everything
from lego.assets import head_files, load_encoder, load_exemplar, load_model
from lego.checkpoints import load_network
from lego.finetune import ABLATIONS, FinetuneConfig, finetune
from lego.losses import LossWeights
from lego.metrics import stylization_errors
from lego.render import HierarchicalRig
from lego.styles import STYLES
from lego.transfers import CopyTransfer, TransferNetwork


def row(errors: dict[str, float], seconds: float | None = None) -> dict[str, float]:
    out = {k: round(v, 4) for k, v in errors.items()}
    out["expression_frac"] = round(errors["expression_mm"] / errors["expression_rms_mm"], 4)
    if seconds is not None:
        out["train_seconds"] = round(seconds, 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--styles", default=",".join(STYLES), help="comma-separated style names")
    parser.add_argument("--ablations", action="store_true", help="also run w/o L_style, direct L_style, w/o hierarchy")
    parser.add_argument("--steps", type=int, default=None, help="default: the tiny preset's steps")
    parser.add_argument("--weights", choices=["tiny", "official"], default="tiny",
                        help="LossWeights.tiny() (the preset's) or LossWeights.official()")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="also write the table as JSON here")
    args = parser.parse_args()
    model = load_model("tiny")
    ds, _ = load_network(head_files("tiny").ds_path())
    encoder = load_encoder()
    rig = HierarchicalRig.default(model, image_size=args.image_size)
    variants = {"LeGO": {}, **(ABLATIONS if args.ablations else {})}
    table: dict[str, dict[str, dict[str, float]]] = {}
    for style in args.styles.split(","):
        exemplar = load_exemplar(style)
        rows = {"D_S (no style)": row(stylization_errors(ds, model, style)),
                "copy M_T - M_S": row(stylization_errors(TransferNetwork(ds, CopyTransfer.of(exemplar)), model, style))}
        for name, switches in variants.items():
            seed_everything(args.seed)
            overrides = {"seed": args.seed, "weights": getattr(LossWeights, args.weights)(), **switches,
                         **({"steps": args.steps} if args.steps else {})}
            config = FinetuneConfig.preset("tiny", **overrides)
            start = time.perf_counter()
            dt, _ = finetune(ds, exemplar, rig, encoder, config, model=model, progress=False)
            rows[name] = row(stylization_errors(dt, model, style), time.perf_counter() - start)
        table[style] = rows
        print(f"\n{style}: style displacement {rows['D_S (no style)']['style_rms_mm']:.2f} mm RMS, "
              f"expression displacement {rows['D_S (no style)']['expression_rms_mm']:.2f} mm RMS")
        print(f"  {'':18s} {'neutral mm (frac)':>18s} {'expressive mm (frac)':>21s} {'expression (frac)':>18s}")
        for name, r in rows.items():
            print(f"  {name:18s} {r['neutral_mm']:8.2f} ({r['neutral_frac']:5.2f})   "
                  f"{r['expressive_mm']:8.2f} ({r['expressive_frac']:5.2f})   {r['expression_frac']:13.2f}")
    print_mean_over_styles(table, width=18)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"steps": args.steps or FinetuneConfig.preset("tiny").steps, "image_size": args.image_size,
                       "weights": args.weights, "table": table}, fh, indent=2)


if __name__ == "__main__":
    main()
