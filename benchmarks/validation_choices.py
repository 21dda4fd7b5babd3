"""What three validation pairs choose, for the named styles and for random warps (notebook 08, section 6).

For each named style, ``lego.transfers.choose_prior`` chooses among the copy and the hybrid at
every one of ``HYBRID_SETTINGS`` with the style on ``lego.exemplar.validation_exemplars``'s
three identities, as ``lego finetune --preset auto`` does (7 s a style on one core, most of it
the 5x5x5 candidates). For each of ``--warps N`` random warps (``lego.metrics.random_warp``, the warps of
``lego.metrics.random_warp_errors``), the warp of the goblin exemplar's identity is the
pair, the same warp of ``lego.exemplar.validation_exemplars``'s three identities the
validation pairs; ``lego.transfers.choose_prior`` chooses among the copy and the hybrid at
the field's 3x3x3 settings (the 5x5x5 ones are most of its time). The chosen transfer is then
scored on 10 held-out faces as a fraction of the warp's displacement, beside the copy's score
from ``random_warp_errors``. Notebook 08 loads the JSON instead of spending two minutes or
more on it, and chooses the goblin's live.

    python benchmarks/validation_choices.py [--warps 20] [--out data/synthetic/validation_choices.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lego import seed_everything
from lego.assets import head_files, load_exemplar, load_model
from lego.exemplar import validation_exemplars
from lego.metrics import HELD_OUT_SEED, held_out_coefficients, random_warp, random_warp_errors
from lego.styles import STYLES
from lego.transfers import HYBRID_SETTINGS, HybridTransfer, choose_prior


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--warps", type=int, default=20)
    parser.add_argument("--out", type=Path, default=head_files("tiny").folder() / "validation_choices.json")
    args = parser.parse_args()
    if args.warps < 1:
        parser.error("--warps must be at least 1")
    seed_everything(0)
    t0 = time.perf_counter()
    model = load_model("tiny")
    named = {}
    for style in STYLES:
        first, pairs = load_exemplar(style), validation_exemplars(model, style)
        choice = choose_prior(model, first.source, first.target, torch.stack([p.source for p in pairs]),
                              torch.stack([p.target for p in pairs]))
        named[style] = {"label": choice.label, "preset": choice.preset, "settings": choice.settings,
                        "errors": {k: round(v, 6) for k, v in choice.errors.items()}}
        print(f"{style:8s} {choice.label} ({choice.errors[choice.label]:.3f} on the validation pairs)")
    copy_errors = random_warp_errors(model, n_warps=args.warps)["copy M_T - M_S"]
    coarse = tuple(s for s in HYBRID_SETTINGS if "grid_points" not in s)
    first_face = load_exemplar("goblin").source
    sources = torch.stack([p.source for p in validation_exemplars(model, "goblin")])  # the three identities
    faces = model(*held_out_coefficients(model, 10, seed=HELD_OUT_SEED + 2, expression_std=0.0)).detach()
    rms = lambda d: d.square().sum(-1).mean(-1).sqrt()  # noqa: E731 - (n, N, 3) -> (n,)
    rows = []
    for k in range(args.warps):
        warp = random_warp(model, k)
        choice = choose_prior(model, first_face, warp(first_face), sources, torch.stack([warp(v) for v in sources]),
                              settings=coarse)
        if choice.preset == "copy":
            error = copy_errors[k]
        else:
            truth = torch.stack([warp(x) for x in faces])
            out = HybridTransfer(model, first_face, warp(first_face), **choice.settings).transfer(faces)
            error = float((rms(out - truth) / rms(truth - faces)).mean())
        rows.append({"warp": k, "preset": choice.preset, "settings": choice.settings, "chosen_error": round(error, 6),
                     "copy_error": round(float(copy_errors[k]), 6)})
        print(f"warp {k:2d}: {choice.label:32s} chosen {error:.3f}  copy {copy_errors[k]:.3f}")
    seconds = time.perf_counter() - t0
    presets = [r["preset"] for r in rows]
    print(f"chooses the copy on {presets.count('copy')} of {len(rows)}; the chosen transfer leaves "
          f"{np.mean([r['chosen_error'] for r in rows]):.3f} (the copy {np.mean(copy_errors):.3f}); {seconds:.0f} s")
    report = {"command": "python benchmarks/validation_choices.py", "named": named,
              "named_settings": "the copy and every one of HYBRID_SETTINGS", "warps": rows,
              "settings": "the copy and HYBRID_SETTINGS without grid_points (3x3x3 centres)",
              "seconds": round(seconds, 1)}
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
