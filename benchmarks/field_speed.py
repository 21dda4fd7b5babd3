"""How long the landmark field and its hybrid take: the fit, a face's transfer, and ``choose_prior``.

For the default 3x3x3 grid of centres around each landmark and the 5x5x5 grid that
``lego finetune --preset auto`` chose for four of the five shipped styles (``LandmarkField``'s
``grid_points``), on the shipped head and the ogre's exemplar:

- ``fit``: ``LandmarkField(...)``, the ridge regression on the exemplar (for 5x5x5, more terms
  than vertices: solved on the vertices);
- ``field``: ``LandmarkField.displacement`` per face (the ``auto`` warm start evaluates it on
  a pool of 3,000 faces);
- ``hybrid``: ``HybridTransfer.transfer`` per face, the field and Deformation Transfer's sparse solve;

then ``choose_prior`` on the three validation pairs, with all of ``HYBRID_SETTINGS`` and with the
3x3x3 ones only.

    python benchmarks/field_speed.py [--faces 20]

About 15 s on one core.
"""

from __future__ import annotations

import argparse
import time

import torch

from lego.assets import load_exemplar, load_model
from lego.exemplar import validation_exemplars
from lego.transfers import HYBRID_SETTINGS, HybridTransfer, LandmarkField, choose_prior


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--faces", type=int, default=20, help="faces to transfer for the per-face times")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model("tiny")
    pair = load_exemplar("ogre")
    beta, psi = model.sample_coefficients(args.faces, generator=torch.Generator().manual_seed(1))
    faces = model(beta, psi).detach().double().numpy()
    print(f"torch threads: {torch.get_num_threads()}; {args.faces} faces, {faces.shape[1]} vertices")
    print(f"{'centres':10s} {'terms':>6s} {'fit':>8s} {'field':>12s} {'hybrid':>12s}")
    for points, settings in ((3, dict(ridge=1e-2, width=0.3)), (5, dict(ridge=3e-3, width=0.3, grid=0.75))):
        start = time.perf_counter()
        field = LandmarkField(model, pair.source, pair.target, grid_points=points, **settings)
        fit = time.perf_counter() - start
        start = time.perf_counter()
        field.displacement(faces)
        per_field = (time.perf_counter() - start) / args.faces
        hybrid = HybridTransfer(model, pair.source, pair.target, grid_points=points, **settings)
        start = time.perf_counter()
        hybrid.transfer(faces)
        per_hybrid = (time.perf_counter() - start) / args.faces
        print(f"{points}x{points}x{points:<6d} {field.weights.shape[0]:6d} {fit:7.2f}s {per_field * 1e3:9.1f} ms "
              f"{per_hybrid * 1e3:9.1f} ms   (per face)")
    pairs = validation_exemplars(model, "ogre")
    sources, targets = torch.stack([p.source for p in pairs]), torch.stack([p.target for p in pairs])
    coarse = tuple(s for s in HYBRID_SETTINGS if "grid_points" not in s)
    for name, candidates in (("all HYBRID_SETTINGS", HYBRID_SETTINGS), ("3x3x3 settings only", coarse)):
        start = time.perf_counter()
        choice = choose_prior(model, pair.source, pair.target, sources, targets, settings=candidates)
        print(f"choose_prior, {name} ({len(candidates)} + the copy): {time.perf_counter() - start:.1f} s, "
              f"chose {choice.label}")


if __name__ == "__main__":
    main()
