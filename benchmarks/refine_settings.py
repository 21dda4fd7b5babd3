"""The refinement's settings on the ICT head (``lego.assets.Head.refine_steps``, ``refine_points``, ``refine_lr``):
the face region's surface error and the seconds of ``lego.mage.refine_latent`` for each setting.

Four held-out faces with expressions, each given as a 2k quadric decimation, a 4k cloud with 0.5 mm
noise and a 10k remesh (Loop-subdivided, then decimated); MAGE's latent refined with each
``(steps, max_points, lr)``; the RMS distance of ``D_S(template; z)``'s face-region vertices from
the true face's surface, in mm, and from the true vertices (``_vert``), and the mean seconds.

    python benchmarks/refine_settings.py [--settings 150,6000,0.01 75,4000,0.01 ...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import trimesh
from ict_head import _face_rms_mm

from lego.assets import load_ds, load_mage, load_model
from lego.mage.fit import refine_latent
from lego.metrics import held_out_coefficients
from lego.remesh import decimate


def inputs(model, truth: np.ndarray, rng: np.random.Generator):
    faces = model.faces.numpy()
    for i, v in enumerate(truth):
        yield ("dec2k", i, *decimate(v, faces, vertex_count=2000))
        points, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, faces, process=False), 4000, seed=i)
        yield "cloud", i, points + rng.normal(scale=5e-4, size=points.shape), None
        sv, sf = trimesh.remesh.subdivide_loop(v, faces, iterations=1)
        yield ("mesh10k", i, *decimate(sv, sf, vertex_count=10_000))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--settings", nargs="+", default=["150,6000,0.01", "75,4000,0.01", "50,4000,0.01"],
                        help="steps,max_points,lr triples")
    args = parser.parse_args()
    model, ds = load_model("ict"), load_ds("ict").eval()
    mage = load_mage("ict", ds=ds)
    beta, psi = held_out_coefficients(model, 4, seed=27_000, expression_std=1.0)
    with torch.no_grad():
        truth = model(beta, psi).double().numpy()
    face = model.regions["face"].numpy()
    cases = list(inputs(model, truth, np.random.default_rng(0)))
    with torch.no_grad():
        z0 = [mage.encode(torch.as_tensor(v, dtype=torch.float32), None if f is None else torch.as_tensor(f))
              for _, _, v, f in cases]
    for setting in args.settings:
        steps, points, lr = setting.split(",")
        errors, seconds = {}, {}
        for (kind, i, v, _), z in zip(cases, z0):
            t0 = time.perf_counter()
            z = refine_latent(ds, model, z, v, steps=int(steps), lr=float(lr), max_points=int(points))
            seconds.setdefault(kind, []).append(time.perf_counter() - t0)
            with torch.no_grad():
                r = ds.deform_template(model, z)[0].numpy()
            errors.setdefault(kind, []).append(_face_rms_mm(r[face], truth[i], model.faces.numpy()))
            errors.setdefault(kind + "_vert", []).append(float(np.sqrt(((r - truth[i])[face] ** 2).sum(1).mean())) * 1000)
        print(f"steps {steps}, points {points}, lr {lr}:",
              {k: round(float(np.sqrt(np.mean(np.square(e)))), 3) for k, e in errors.items()},
              "seconds", {k: round(float(np.mean(s)), 2) for k, s in seconds.items()}, flush=True)


if __name__ == "__main__":
    main()
