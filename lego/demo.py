"""``lego demo``: the main job on the shipped tiny models, written to one folder with an index page.

Three faces that no training step has seen, each given in another topology
(the template's mesh, a 25 % simplification, a 3k-point cloud), go through
MAGE and each of the five shipped D_T. The folder gets:

* ``styles.png``: the grid (rows: faces, columns: the input, then each style),
  and every stylized mesh as OBJ (``FACE_STYLE.obj``, template topology);
* ``blend.png``: a strip between two styles by weight blending (:func:`lego.stylize.blend`);
* ``talk.gif``: one stylized face driven by the ``talk`` clip (:mod:`lego.animate`);
* ``topologies.png``: the template in four topologies (what D_T can be evaluated on);
* ``summary.json``: timings, and the ground-truth error of every stylized face
  (against the procedural style applied to the true face), in mm and as a
  fraction of the style's own displacement;
* ``index.html``: all of it on one page, with captions.

The folder is staged and moved into place only when everything succeeded
(:func:`lego.utils.atomic_dir`), and only over a folder a demo wrote.
"""

from __future__ import annotations

import html
import json
import time
from pathlib import Path

import numpy as np
import torch

from lego.mesh import Mesh, save_mesh
from lego.utils import atomic_dir, check_output_dir, seed_everything

__all__ = ["DEMO_OWNER", "write_demo", "DEMO_TOPOLOGIES"]

DEMO_OWNER = "lego demo"  # the marker a demo folder carries: only such folders are replaced
#: How each of the three demo faces is given to MAGE.
DEMO_TOPOLOGIES = ("template", "simplified", "cloud")


def _rms_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).sum(1).mean())) * 1000


def write_demo(out: Path, *, seed: int = 0, size: int = 256, blend_pair: tuple[str, str] = ("goblin", "elf"),
               gif_frames: int = 24) -> dict:
    """Run the main job and write ``out/`` (see the module docstring); return the summary.

    ``out`` must be new, empty, or an earlier demo's folder (checked before any work);
    anything else of the user's is left alone.
    """
    from lego.animate import animate, make_clip
    from lego.mage.quality import evaluation_inputs
    from lego.metrics import held_out_coefficients
    from lego.remesh import remesh_template
    from lego.styles import STYLES, apply_style
    from lego.stylize import Stylizer, blend
    from lego.viz import (
        gl_available,
        image_grid,
        render_mesh,
        render_points,
        save_gif,
        save_png,
    )

    out = Path(out)
    check_output_dir(out, owner=DEMO_OWNER)
    start = time.perf_counter()
    seed_everything(seed)
    stylizer = Stylizer.default()
    model = stylizer.model
    tf = model.faces.numpy()
    styles = list(STYLES)
    for name in (*styles, *blend_pair):
        stylizer.style(name)  # every D_T loads (and is checked against D_S) before any output
    summary: dict = {"model": model.name, "vertices": model.n_verts, "styles": styles, "seed": seed,
                     "renderer": "pyrender" if gl_available() else "matplotlib", "files": [], "faces": [],
                     "seconds": {}}
    captions: list[tuple[str, str]] = []

    def timed(stage: str, t0: float) -> None:
        summary["seconds"][stage] = round(time.perf_counter() - t0, 2)

    with atomic_dir(out, owner=DEMO_OWNER) as stage:
        def write(name: str, image: np.ndarray | None = None, mesh: Mesh | None = None) -> None:
            if image is not None:
                save_png(stage / name, image)
            elif mesh is not None:
                save_mesh(stage / name, mesh.verts, mesh.faces)
            summary["files"].append(name)

        t0 = time.perf_counter()
        shape, expression = held_out_coefficients(model, len(DEMO_TOPOLOGIES), seed=10_000 + seed,
                                                  expression_std=0.5)
        with torch.no_grad():
            truth = model(shape, expression)
        inputs = evaluation_inputs(model, kinds=DEMO_TOPOLOGIES, seed=seed)
        rng = np.random.default_rng(seed)
        tiles, labels, latents = [], [], []
        for i, kind in enumerate(DEMO_TOPOLOGIES):
            inp = inputs[kind]
            face = Mesh(inp.verts_on(tf, truth[i].double().numpy(), rng), inp.faces)
            write(f"face{i}_input_{kind}.{'ply' if face.faces is None else 'obj'}", mesh=face)
            t_enc = time.perf_counter()
            z = stylizer.encode(face.verts, face.faces)
            latents.append(z)
            record = {"input": kind, "input_vertices": int(len(face.verts)),
                      "mage_seconds": round(time.perf_counter() - t_enc, 3),
                      "reconstruction_mm": _rms_mm(stylizer.ds.deform_template(model, z)[0].detach().numpy(),
                                                   truth[i].numpy()), "styles": {}}
            tiles.append(render_points(face.verts, size=size, azimuth=25, point_size=2) if face.faces is None
                         else render_mesh(face.verts, face.faces, size=size, azimuth=25))
            labels.append(f"face {i}: {kind}, {len(face.verts)} v")
            for name in styles:
                result = stylizer.stylize(face, name, z=z)
                write(f"face{i}_{name}.obj", mesh=result.mesh())
                with torch.no_grad():
                    target = apply_style(name, model, truth[i:i + 1])[0].numpy()
                err = _rms_mm(result.verts, target)
                style_mm = _rms_mm(target, truth[i].numpy())
                record["styles"][name] = {"error_mm": round(err, 3), "style_mm": round(style_mm, 3),
                                          "fraction": round(err / style_mm, 3)}
                tiles.append(render_mesh(result.verts, tf, size=size, azimuth=25))
                labels.append(f"{name}: {err:.1f} of {style_mm:.1f} mm" if i == 0 else f"{err:.1f} of {style_mm:.1f} mm")
            summary["faces"].append(record)
        write("styles.png", image_grid(tiles, ncols=len(styles) + 1, labels=labels))
        captions.append(("styles.png", "Three unseen faces, given as the template mesh, a 25 % simplification "
                         "and a 3k-point cloud (left), each encoded by MAGE and stylized by the five shipped D_T. "
                         "Labels: RMS error against the procedural ground truth, of the style's own displacement."))
        timed("stylize", t0)

        t0 = time.perf_counter()
        a, b = blend_pair
        weights = np.linspace(0.0, 1.0, 5)
        strip = []
        for w in weights:
            dt = blend([stylizer.style(a), stylizer.style(b)], [1.0 - w, w])
            strip.append(render_mesh(stylizer.stylize(Mesh(truth[0], tf), dt, z=latents[0]).verts, tf,
                                     size=size, azimuth=25))
        write("blend.png", image_grid(strip, ncols=len(strip),
                                      labels=[f"{1 - w:.2f} {a} + {w:.2f} {b}" for w in weights]))
        captions.append(("blend.png", f"Style interpolation on face 0: the weights of the {a} and {b} D_T "
                         "blended (both fine-tuned from one D_S)."))
        timed("blend", t0)

        t0 = time.perf_counter()
        frames = animate(stylizer, None, a, make_clip("talk", model, frames=gif_frames), z=latents[0])
        gif_size = min(size, 192)
        save_gif(stage / "talk.gif", [render_mesh(f, tf, size=gif_size, azimuth=25) for f in frames], fps=12)
        summary["files"].append("talk.gif")
        captions.append(("talk.gif", f"Face 0 as {a}, talking: the model's expressions through D_T "
                         "(z_e = M_exp(psi)) and the jaw by the model's skinning."))
        timed("animate", t0)

        t0 = time.perf_counter()
        tiles, labels, remeshed = [], [], {}
        for kind in ("original", "loop1", "loop2", "simplified"):
            verts, f, _, _ = remesh_template(model.v_template.numpy(), tf, kind)
            remeshed[kind] = {"vertices": int(len(verts)), "faces": int(len(f))}
            tiles.append(render_mesh(verts, f, size=size, azimuth=25, checkerboard=True, wireframe=True))
            labels.append(f"{kind}: {len(verts)} v")
        write("topologies.png", image_grid(tiles, ncols=4, labels=labels))
        summary["topologies"] = remeshed
        captions.append(("topologies.png", "The template in four topologies: D_T can be evaluated at the "
                         "vertices of any mesh on the template surface (the desired topology)."))
        timed("topologies", t0)

        errors = [s["fraction"] for f in summary["faces"] for s in f["styles"].values()]
        summary["mean_fraction_of_style"] = round(float(np.mean(errors)), 3)
        summary["seconds"]["total"] = round(time.perf_counter() - start, 2)
        (stage / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        (stage / "index.html").write_text(_index_html(summary, captions))
    return summary


def _index_html(summary: dict, captions: list[tuple[str, str]]) -> str:
    rows = "".join(
        f"<tr><td>face {i} ({html.escape(f['input'])}, {f['input_vertices']} v)</td>"
        + "".join(f"<td>{s['error_mm']:.2f} mm ({s['fraction']:.0%})</td>" for s in f["styles"].values()) + "</tr>"
        for i, f in enumerate(summary["faces"]))
    head = "".join(f"<th>{html.escape(s)}</th>" for s in summary["styles"])
    figures = "".join(f'<figure><img src="{html.escape(name)}" alt="{html.escape(name)}">'
                      f"<figcaption>{html.escape(text)}</figcaption></figure>" for name, text in captions)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>lego demo</title>
<style>body{{font-family:sans-serif;max-width:1400px;margin:2em auto;padding:0 1em}}
img{{max-width:100%}}figure{{margin:2em 0}}figcaption{{color:#444}}
table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}</style></head>
<body><h1>lego demo: one-shot stylized faces from any topology</h1>
<p>Model {html.escape(summary['model'])} ({summary['vertices']} vertices), renderer {summary['renderer']},
{summary['seconds']['total']} s in all. Ground-truth error of each stylized face (RMS over the template's
vertices, and as a fraction of the style's own displacement; mean {summary['mean_fraction_of_style']:.0%}):</p>
<table><tr><th>face</th>{head}</tr>{rows}</table>
{figures}
</body></html>
"""
