"""The frame check of ``lego stylize`` (``lego.stylize.Stylizer.max_fit_mm``): the refined fit's residual
for faces in the right frame and in wrong ones, and which of them the default bound refuses.

For held-out faces with expressions in four forms (the template mesh, a 1.5k decimation, a 3k cloud
with 0.5 mm noise, the face region alone), each as given and turned 15-180 degrees about x, y or z
(about its centroid) or mirrored (left to right: a face; front to back: facing backwards), it prints
the RMS distance of the face's points from the fitted head (``lego.mage.fit.fit_residual_mm``) and
whether ``MAX_FIT_RESIDUAL_MM`` refuses it. With ``--ict-source`` (ICT's packed npz) it adds faces of
all 100 ICT identity modes, 60 beyond the shipped head's, as given.

    python benchmarks/frame_check.py [--model ict|tiny] [--faces 2] [--ict-source PATH]
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation

from lego.mage.fit import MAX_FIT_RESIDUAL_MM, fit_residual_mm
from lego.metrics import held_out_coefficients
from lego.remesh import crop, decimate
from lego.stylize import Stylizer

TURNS = (("y", 15), ("y", 30), ("x", 20), ("x", 90), ("x", 180), ("y", 90), ("y", 180), ("z", 90), ("z", 30))


def forms(model, v: np.ndarray, rng: np.random.Generator):
    f = model.faces.numpy()
    yield "mesh", v, f
    yield ("decimated", *decimate(v, f, vertex_count=1500))
    points, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), 3000, seed=1)
    yield "cloud", points + rng.normal(scale=5e-4, size=points.shape), None
    keep = np.zeros(len(v), bool)
    keep[model.regions["face"].numpy()] = True
    yield ("mask", *crop(v, f, keep)[:2])


def variants(v: np.ndarray, f: np.ndarray | None):
    c = v.mean(0)
    yield "as given", v, f
    for axis, degrees in TURNS:
        yield f"turned {degrees} about {axis}", (v - c) @ Rotation.from_euler(axis, degrees, degrees=True).as_matrix().T + c, f
    for axis, name in ((0, "mirrored left-right"), (2, "facing backwards")):
        m = v.copy()
        m[:, axis] = 2 * c[axis] - m[:, axis]
        yield name, m, None if f is None else f[:, ::-1]


def residual(stylizer: Stylizer, v: np.ndarray, f: np.ndarray | None) -> float:
    try:
        z = stylizer.encode(torch.as_tensor(v, dtype=torch.float32), None if f is None else torch.as_tensor(f.copy()))
    except ValueError:  # MAGE's own frame check (centroid, size): refused before any fit
        return float("inf")
    return fit_residual_mm(stylizer.ds, stylizer.model, z, v)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="ict", choices=["ict", "tiny"])
    parser.add_argument("--faces", type=int, default=2)
    parser.add_argument("--ict-source", default=None, help="ict_face_model_light.npz: add faces of all 100 modes")
    args = parser.parse_args()
    stylizer = Stylizer.default(head=args.model, max_fit_mm=None)
    model = stylizer.model
    beta, psi = held_out_coefficients(model, args.faces, seed=41_000, expression_std=1.0)
    with torch.no_grad():
        truth = model(beta, psi).double().numpy()
    rng = np.random.default_rng(0)
    table: dict[str, list[float]] = defaultdict(list)
    for i in range(args.faces):
        for kind, v, f in forms(model, truth[i], rng):
            for name, vv, ff in variants(v, f):
                r = residual(stylizer, vv, ff)
                table[name].append(r)
                print(f"face {i} {kind:9s} {name:22s} {r:7.2f} mm", flush=True)
    if args.ict_source and args.model == "ict":
        from lego.heads.ict import build_ict_head

        full = build_ict_head(args.ict_source, identity_modes=100)
        g = torch.Generator().manual_seed(5)
        _, psi = model.sample_coefficients(2 * args.faces, generator=g)
        with torch.no_grad():
            faces100 = full(torch.randn(2 * args.faces, 100, generator=g), psi).double().numpy()
        for v in faces100:
            for kind, vv, ff in forms(model, v, rng):
                table["100 identity modes"].append(residual(stylizer, vv, ff))
    print(f"\nfit residual, RMS mm (refused above {MAX_FIT_RESIDUAL_MM:g} mm)")
    for name, values in table.items():
        refused = sum(r > MAX_FIT_RESIDUAL_MM for r in values)
        print(f"{name:24s} {min(values):6.2f} - {max(values):6.2f}   refused {refused} of {len(values)}")


if __name__ == "__main__":
    main()
