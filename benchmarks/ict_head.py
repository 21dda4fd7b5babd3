"""The ICT head's numbers: D_S on real faces, ``lego reconstruct`` on foreign inputs, ``lego stylize`` time.

1. **D_S**: held-out reconstruction error on the face region (``model.regions["face"]``), RMS
   over its vertices in mm, of ``D_S(template; M(beta, psi))`` against the ICT model's own face,
   for neutral faces and faces with expressions (the model's blend-shape prior), beside
   ``lego.pretrain.fit_latent``'s (z fitted to the true mesh through the mapping networks).
2. **reconstruct**: ``lego reconstruct`` (MAGE plus its refinement, the command's own function) on
   held-out faces given in foreign forms, each measured as the RMS distance of the result's
   face-region vertices from the true face's surface, in mm:

   - ``decimated``: the true face quadric-decimated to 2,000 vertices (its vertices off the
     true surface, the triangles not the template's);
   - ``cloud``: 4,000 points sampled on the true surface with 0.5 mm Gaussian noise;
   - ``rotated_cm``: the true mesh in centimetres, turned 20 degrees about y and shifted, with
     ``--align`` (the result comes back in centimetres, in that frame; measured there, in mm).
3. **stylize**: ``lego stylize`` of a 10k-vertex mesh (the true face loop-subdivided, then
   decimated), the seconds inside the command, first call (a fresh process).

    python benchmarks/ict_head.py [--faces 8] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation

from lego.assets import load_ds, load_model
from lego.commands.reconstruct import run_reconstruct
from lego.mesh import load_mesh, save_mesh
from lego.metrics import held_out_coefficients
from lego.pretrain import fit_latent
from lego.remesh import decimate


def _face_rms_mm(points: np.ndarray, truth: np.ndarray, faces: np.ndarray) -> float:
    _, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(truth, faces, process=False), points)
    return float(np.sqrt(np.mean(dist ** 2)) * 1000)


def ds_errors(model, ds, n: int, fit_faces: int) -> dict:
    face = model.regions["face"]
    out = {}
    for kind, std in (("neutral", 0.0), ("expressive", 1.0)):
        beta, psi = held_out_coefficients(model, n, expression_std=std)
        with torch.no_grad():
            truth = model(beta, psi)
            pred = ds.deform_template(model, ds.encode(beta, psi))
        err = (pred - truth)[:, face].norm(dim=-1)
        fitted = []
        for i in range(fit_faces):
            z = fit_latent(ds, model, truth[i]).z
            with torch.no_grad():
                fitted.append((ds.deform_template(model, z)[0] - truth[i])[face].norm(dim=-1))
        out[kind] = {"ds_face_rms_mm": round(float(err.square().mean().sqrt()) * 1000, 3),
                     "fit_latent_face_rms_mm": round(float(torch.cat(fitted).square().mean().sqrt()) * 1000, 3),
                     "faces": n, "fit_faces": fit_faces,
                     "displacement_face_rms_mm": round(float((truth - model.v_template)[:, face].norm(dim=-1)
                                                             .square().mean().sqrt()) * 1000, 3)}
    return out


def _foreign(kind: str, verts: np.ndarray, faces: np.ndarray, rng: np.random.Generator):
    """A foreign form of the true face: ``(verts, faces or None, to_metres (points -> the head's frame))``."""
    if kind == "decimated":
        dv, df = decimate(verts, faces, vertex_count=2000)
        return dv, df, {}
    if kind == "cloud":
        points, _ = trimesh.sample.sample_surface(trimesh.Trimesh(verts, faces, process=False), 4000,
                                                  seed=int(rng.integers(1 << 31)))
        return points + rng.normal(scale=0.0005, size=points.shape), None, {}
    r = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    return 100 * verts @ r.T + np.array([3.0, -5.0, 10.0]), faces, {"align": True}


def reconstruct_errors(model, n: int, seed: int = 7) -> dict:
    beta, psi = held_out_coefficients(model, n, seed=seed + 20_000, expression_std=1.0)
    with torch.no_grad():
        truth = model(beta, psi).double().numpy()
    faces, face = model.faces.numpy(), model.regions["face"].numpy()
    rng = np.random.default_rng(seed)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("decimated", "cloud", "rotated_cm"):
            errors, seconds = [], []
            for i in range(n):
                v, f, options = _foreign(kind, truth[i], faces, rng)
                src = Path(tmp) / f"{kind}_{i}.ply"
                save_mesh(src, v, f)
                t0 = time.perf_counter()
                report = run_reconstruct(src, Path(tmp) / f"fit_{kind}_{i}.obj", model="ict", force=True, **options)
                seconds.append(time.perf_counter() - t0)
                result = load_mesh(report["path"]).verts
                if kind == "rotated_cm":  # measured in the input's own frame: centimetres, so /100 to metres
                    reference = 100 * truth[i] @ Rotation.from_euler("y", 20, degrees=True).as_matrix().T
                    reference = reference + np.array([3.0, -5.0, 10.0])
                    errors.append(_face_rms_mm(result[face], reference, faces) / 100)
                else:
                    errors.append(_face_rms_mm(result[face], truth[i], faces))
            out[kind] = {"face_surface_rms_mm": round(float(np.sqrt(np.mean(np.square(errors)))), 3),
                         "worst_mm": round(float(np.max(errors)), 3), "faces": n,
                         "seconds_mean": round(float(np.mean(seconds)), 2)}
    return out


def stylize_seconds(model) -> dict:
    beta, psi = held_out_coefficients(model, 1, seed=31_000, expression_std=1.0)
    with torch.no_grad():
        truth = model(beta, psi)[0].double().numpy()
    sv, sf = trimesh.remesh.subdivide_loop(truth, model.faces.numpy(), iterations=1)
    dv, df = decimate(sv, sf, vertex_count=10_000)
    with tempfile.TemporaryDirectory() as tmp:
        src = save_mesh(Path(tmp) / "face10k.obj", dv, df)
        code = ("import json, sys; from lego.commands.stylize import run_stylize; "
                "r = run_stylize(sys.argv[1], sys.argv[2], styles=['goblin'], model='ict', topology='input'); "
                "print(json.dumps(r))")
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", code, str(src), str(Path(tmp) / "out.obj")], check=True,
                              capture_output=True, text=True)
        wall = time.perf_counter() - t0
    report = json.loads(done.stdout.strip().splitlines()[-1])
    inside = sum(report["seconds"].values())
    return {"vertices": int(len(dv)), "seconds_inside_command": round(inside, 2), "stages": report["seconds"],
            "process_seconds": round(wall, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--faces", type=int, default=8, help="held-out faces per measurement")
    parser.add_argument("--fit-faces", type=int, default=4, help="faces fit_latent fits (300 steps each)")
    parser.add_argument("--skip", default="", help="comma-separated parts to skip: ds, reconstruct, stylize")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON")
    args = parser.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    model, ds = load_model("ict"), load_ds("ict").eval()
    result = {}
    if "ds" not in skip:
        result["ds"] = ds_errors(model, ds, args.faces * 4, args.fit_faces)
        print("D_S on the face region:", json.dumps(result["ds"]))
    if "reconstruct" not in skip:
        result["reconstruct"] = reconstruct_errors(model, args.faces)
        print("lego reconstruct:", json.dumps(result["reconstruct"]))
    if "stylize" not in skip:
        result["stylize"] = stylize_seconds(model)
        print("lego stylize, 10k vertices:", json.dumps(result["stylize"]))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
