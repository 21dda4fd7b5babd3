"""Exports: what the ``lego`` commands write for people to open (meshes, pictures, pages).

Today: the demo folder (:func:`write_demo`), the main job on the embedded model.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from lego.mesh import save_mesh
from lego.remesh import remesh_template
from lego.synthetic import load_tiny_head
from lego.utils import atomic_dir, check_output_dir, seed_everything
from lego.viz import gl_available, image_grid, render_mesh, save_png

DEMO_OWNER = "lego demo"  # the marker a demo folder carries: only such folders are replaced


def write_demo(out: Path, *, n_faces: int = 6, seed: int = 0, size: int = 256) -> dict:
    """The main job on the embedded model: renders, OBJ meshes and ``summary.json``.

    Writes ``out/`` atomically: identities and expressions grids, the remeshed
    template topologies (checkerboard + wireframe), and every mesh as OBJ.
    ``out`` must be new, empty, or an earlier demo's folder (checked before any work);
    anything else of the user's is left alone.
    """
    check_output_dir(out, owner=DEMO_OWNER)
    start = time.perf_counter()
    generator = seed_everything(seed)
    model = load_tiny_head()
    faces = model.faces.numpy()
    summary: dict = {
        "model": model.name, "vertices": model.n_verts, "faces": int(faces.shape[0]),
        "identity_components": model.n_shape, "expression_components": model.n_expr,
        "joints": model.n_joints, "renderer": "pyrender" if gl_available() else "matplotlib",
        "seed": seed, "files": [],
    }
    with atomic_dir(out, owner=DEMO_OWNER) as stage:
        def write_mesh(name: str, verts: np.ndarray, f: np.ndarray) -> None:
            save_mesh(stage / f"{name}.obj", verts, f)
            summary["files"].append(f"{name}.obj")

        def write_png(name: str, image: np.ndarray) -> None:
            save_png(stage / f"{name}.png", image)
            summary["files"].append(f"{name}.png")

        write_mesh("template", model.v_template.numpy(), faces)
        write_png("template", image_grid([render_mesh(model.v_template, faces, size=size, azimuth=a)
                                          for a in (0, 30, 90)], ncols=3, labels=["front", "3/4", "profile"]))
        with torch.no_grad():
            beta, _ = model.sample_coefficients(n_faces, generator=generator)
            identities = model(beta).numpy()
            psi = torch.zeros(n_faces, model.n_expr)
            for i in range(n_faces):
                psi[i, i % model.n_expr] = 2.0
            expressions = model(None, psi).numpy()
            jaw = torch.zeros(1, 3 * model.n_joints)
            jaw[0, 6] = 0.35
            jaw_open = model(None, None, jaw).numpy()[0]
        for i in range(n_faces):
            write_mesh(f"identity_{i}", identities[i], faces)
            write_mesh(f"expression_{i}", expressions[i], faces)
        write_mesh("jaw_open", jaw_open, faces)
        names = model.component_names.get("expression", [f"psi{i}" for i in range(model.n_expr)])
        write_png("identities", image_grid([render_mesh(v, faces, size=size, azimuth=20) for v in identities],
                                           ncols=3, labels=[f"identity {i}" for i in range(n_faces)]))
        write_png("expressions", image_grid([render_mesh(v, faces, size=size, azimuth=20) for v in expressions]
                                            + [render_mesh(jaw_open, faces, size=size, azimuth=20)], ncols=4,
                                            labels=[names[i % model.n_expr] for i in range(n_faces)] + ["jaw pose"]))
        tiles, labels, remeshed = [], [], {}
        for kind in ("original", "loop1", "loop2", "simplified"):
            verts, f, _, _ = remesh_template(model.v_template.numpy(), faces, kind)
            write_mesh(f"topology_{kind}", verts, f)
            remeshed[kind] = {"vertices": int(len(verts)), "faces": int(len(f))}
            tiles.append(render_mesh(verts, f, size=size, azimuth=25, checkerboard=True, wireframe=True))
            labels.append(f"{kind}: {len(verts)} v")
        write_png("topologies", image_grid(tiles, ncols=4, labels=labels))
        summary["topologies"] = remeshed
        summary["seconds"] = round(time.perf_counter() - start, 2)
        (stage / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
