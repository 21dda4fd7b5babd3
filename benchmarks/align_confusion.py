"""The confusion table of ``--align``: over rotations, units and input kinds, how often it finds the
face, refuses it, or accepts it wrong (issue 30's goal: never accepted wrong).

Each held-out face (neutral, the head's own surface) is given whole or as its face region alone
(a mask), turned 0-180 degrees about x, y or z, in metres, centimetres or millimetres, and moved
off the origin. The alignment is then judged as ``lego stylize --align`` judges it
(``lego.commands.stylize.align_input``): refused when it does not converge or has a doubt
(``Alignment.doubt``: too few inliers, or a runner-up orientation nearly as good); otherwise
**found** when the aligned points lie within ``--wrong-mm`` (3 mm) RMS of where they belong,
**wrong** when not. Without landmarks; ``--landmarks`` is what the refusal asks for.

    python benchmarks/align_confusion.py [--model ict|tiny ...] [--faces 1] [--wrong-mm 3]
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np
from scipy.spatial.transform import Rotation

from lego.assets import load_model
from lego.mage import align_to_template
from lego.metrics import held_out_coefficients

TURNS = (("x", 0), ("x", 45), ("x", 90), ("x", 135), ("x", 180), ("y", 45), ("y", 90), ("y", 135), ("y", 180),
         ("z", 45), ("z", 90), ("z", 135), ("z", 180))
UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0}


def verdict(points: np.ndarray, truth: np.ndarray, model, wrong_mm: float) -> tuple[str, float, float]:
    """``("found" | "refused" | "wrong", RMS mm of the aligned points from the truth, Alignment.span)``."""
    fit = align_to_template(points, model)
    error = float(np.sqrt(((fit.verts - truth) ** 2).sum(1).mean())) * 1000
    if not fit.converged or fit.doubt:
        return "refused", error, fit.span
    return ("found" if error <= wrong_mm else "wrong"), error, fit.span


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", nargs="+", default=["tiny", "ict"])
    parser.add_argument("--faces", type=int, default=1, help="held-out faces per head")
    parser.add_argument("--wrong-mm", type=float, default=3.0)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    for name in args.model:
        model = load_model(name)
        faces = model(*held_out_coefficients(model, args.faces, expression_std=0.0)).detach().double().numpy()
        kinds = {"whole head": slice(None), "face mask": model.regions["face"].numpy()}
        for kind, index in kinds.items():
            table, worst, spans, t0 = Counter(), {}, {}, time.perf_counter()
            for face in faces:
                truth = face[index]
                for axis, angle in TURNS:
                    turn = Rotation.from_euler(axis, angle, degrees=True).as_matrix()
                    for unit, factor in UNITS.items():
                        offset = rng.normal(0.0, 0.2, 3) * factor
                        points = factor * (truth - truth.mean(0)) @ turn.T + offset
                        label, error, span = verdict(points, truth, model, args.wrong_mm)
                        table[label] += 1
                        spans.setdefault(label, []).append(span)
                        if label != "refused":
                            worst[label] = max(worst.get(label, 0.0), error)
                        if label == "wrong":
                            print(f"  wrong: {name} {kind}, {angle} deg about {axis}, {unit}: {error:.1f} mm off")
            runs = sum(table.values())
            print(f"{name:4s} {kind:10s} {runs} runs: found {table['found']}, refused {table['refused']}, "
                  f"wrong {table['wrong']}; worst accepted {max(worst.values(), default=0.0):.2f} mm; "
                  f"{(time.perf_counter() - t0) / runs:.1f} s a run; Alignment.span " +
                  ", ".join(f"{k} {min(v):.2f}-{max(v):.2f}" for k, v in sorted(spans.items())))


if __name__ == "__main__":
    main()
