"""``lego demo``: the main job on a shipped head's models (``--model``), written to one folder with an index page.

Three faces that no training step has seen, each given in another topology
(the template's mesh, a 25 % simplification, a 3k-point cloud), go through
MAGE (refined on the face, :func:`lego.mage.refine_latent`) and each of the five
shipped D_T. The folder gets:

* ``styles.png``: the grid (rows: faces, columns: the input, then each style),
  and every stylized mesh as OBJ (``FACE_STYLE.obj``, template topology);
* ``blend.png``: a strip between two styles by weight blending (:func:`lego.stylize.blend`);
* ``talk.gif``: one stylized face driven by the ``talk`` clip (:mod:`lego.animate`);
* ``topologies.png``: the template in four topologies (what D_T can be evaluated on);
* ``rig/``: face 0's stylized blend-shape rig (:mod:`lego.export`: one OBJ and one GLB morph target
  per expression, named as the model names them: ARKit's names on the ICT head);
* ``summary.json``: timings, and the ground-truth error of every stylized face
  (against the procedural style applied to the true face), in mm and as a
  fraction of the style's own displacement;
* ``index.html``: all of it on one page, with captions, and a link to every file.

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

from lego.animate import animate, make_clip
from lego.assets import DEFAULT_HEAD
from lego.export import export_blendshapes
from lego.mage.quality import evaluation_inputs
from lego.mesh import Mesh, save_mesh
from lego.metrics import held_out_coefficients
from lego.remesh import remesh_template
from lego.styles import STYLES, apply_style
from lego.stylize import Stylizer, blend
from lego.utils import atomic_dir, check_output_dir, seed_everything
from lego.viz import gl_available, image_grid, render_mesh, render_points, save_gif, save_png

__all__ = ["DEMO_OWNER", "write_demo", "DEMO_TOPOLOGIES"]

DEMO_OWNER = "lego demo"  # the marker a demo folder carries: only such folders are replaced
#: How each of the three demo faces is given to MAGE.
DEMO_TOPOLOGIES = ("template", "simplified", "cloud")


def _rms_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).sum(1).mean())) * 1000


class _Writer:
    """The staged folder, the summary's file list and the page's captions."""

    def __init__(self, stage: Path, summary: dict) -> None:
        self.stage, self.summary, self.captions = stage, summary, []

    def png(self, name: str, image: np.ndarray, caption: str | None = None) -> None:
        save_png(self.stage / name, image)
        self._add(name, caption)

    def mesh(self, name: str, mesh: Mesh) -> None:
        save_mesh(self.stage / name, mesh.verts, mesh.faces)
        self._add(name, None)

    def _add(self, name: str, caption: str | None) -> None:
        self.summary["files"].append(name)
        if caption:
            self.captions.append((name, caption))


def _stylize_faces(stylizer, out: _Writer, styles: list[str], seed: int, size: int) -> list:
    """The five styles on three unseen faces in three input topologies; returns their latents."""

    model = stylizer.model
    tf = model.faces.numpy()
    shape, expression = held_out_coefficients(model, len(DEMO_TOPOLOGIES), seed=10_000 + seed, expression_std=0.5)
    with torch.no_grad():
        truth = model(shape, expression)
    inputs = evaluation_inputs(model, kinds=DEMO_TOPOLOGIES, seed=seed)
    rng = np.random.default_rng(seed)
    tiles, labels, latents = [], [], []
    for i, kind in enumerate(DEMO_TOPOLOGIES):
        inp = inputs[kind]
        face = Mesh(inp.verts_on(tf, truth[i].double().numpy(), rng), inp.faces)
        out.mesh(f"face{i}_input_{kind}.{'ply' if face.faces is None else 'obj'}", face)
        t_enc = time.perf_counter()
        z = stylizer.encode(face.verts, face.faces)
        latents.append(z)
        with torch.no_grad():
            recon = stylizer.ds.deform_template(model, z)[0].numpy()
        record = {"input": kind, "input_vertices": int(len(face.verts)),
                  "mage_seconds": round(time.perf_counter() - t_enc, 3),  # MAGE and its refinement
                  "reconstruction_mm": _rms_mm(recon, truth[i].numpy()), "styles": {}}
        tiles.append(render_points(face.verts, size=size, azimuth=25, point_size=2) if face.faces is None
                     else render_mesh(face.verts, face.faces, size=size, azimuth=25))
        labels.append(f"face {i}: {kind}, {len(face.verts)} v")
        for name in styles:
            result = stylizer.stylize(face, name, z=z)
            out.mesh(f"face{i}_{name}.obj", result.mesh())
            with torch.no_grad():
                target = apply_style(name, model, truth[i:i + 1])[0].numpy()
            err, style_mm = _rms_mm(result.verts, target), _rms_mm(target, truth[i].numpy())
            record["styles"][name] = {"error_mm": round(err, 3), "style_mm": round(style_mm, 3),
                                      "fraction": round(err / style_mm, 3)}
            tiles.append(render_mesh(result.verts, tf, size=size, azimuth=25))
            labels.append(f"{name}: {err:.1f} of {style_mm:.1f} mm" if i == 0 else f"{err:.1f} of {style_mm:.1f} mm")
        out.summary["faces"].append(record)
    out.png("styles.png", image_grid(tiles, ncols=len(styles) + 1, labels=labels),
            "Three unseen faces, given as the template mesh, a 25 % simplification and a 3k-point cloud (left), "
            "each encoded by MAGE, refined on the face (lego.mage.refine_latent) and stylized by the five "
            "shipped D_T. Labels: RMS error against the procedural ground truth, of the style's own displacement.")
    return latents


def _blend_strip(stylizer, out: _Writer, z: torch.Tensor, pair: tuple[str, str], size: int) -> None:

    a, b = pair
    weights = np.linspace(0.0, 1.0, 5)
    tf = stylizer.model.faces.numpy()
    strip = [render_mesh(stylizer.stylize(None, blend([stylizer.style(a), stylizer.style(b)], [1.0 - w, w]),
                                          z=z).verts, tf, size=size, azimuth=25) for w in weights]
    out.png("blend.png", image_grid(strip, ncols=len(strip), labels=[f"{1 - w:.2f} {a} + {w:.2f} {b}" for w in weights]),
            f"Style interpolation on face 0: the weights of the {a} and {b} D_T blended (both fine-tuned from one D_S).")


def _talk_gif(stylizer, out: _Writer, z: torch.Tensor, style: str, frames: int, size: int) -> None:

    tf = stylizer.model.faces.numpy()
    verts = animate(stylizer, None, style, make_clip("talk", stylizer.model, frames=frames), z=z)
    save_gif(out.stage / "talk.gif", [render_mesh(v, tf, size=min(size, 192), azimuth=25) for v in verts], fps=12)
    out._add("talk.gif", f"Face 0 as {style}, talking: the model's expressions through D_T (z_e = M_exp(psi)) "
             "and the jaw by the model's skinning.")


def _rig(stylizer, out: _Writer, z: torch.Tensor, style: str) -> None:
    """Face 0's stylized blend-shape rig (``rig/``: OBJ targets, ``rig.glb`` with morph targets)."""
    rig = export_blendshapes(stylizer, None, style, out.stage / "rig", z=z)
    for name in rig["files"]:
        out._add(f"rig/{name}", None)


def _topologies(model, out: _Writer, size: int) -> None:

    tiles, labels, remeshed = [], [], {}
    for kind in ("original", "loop1", "loop2", "simplified"):
        verts, f, _, _ = remesh_template(model.v_template.numpy(), model.faces.numpy(), kind)
        remeshed[kind] = {"vertices": int(len(verts)), "faces": int(len(f))}
        tiles.append(render_mesh(verts, f, size=size, azimuth=25, checkerboard=True, wireframe=True))
        labels.append(f"{kind}: {len(verts)} v")
    out.summary["topologies"] = remeshed
    out.png("topologies.png", image_grid(tiles, ncols=4, labels=labels),
            "The template in four topologies: D_T can be evaluated at the vertices of any mesh on the template "
            "surface (the desired topology).")


def write_demo(out: Path, *, seed: int = 0, size: int = 256, blend_pair: tuple[str, str] = ("goblin", "elf"),
               gif_frames: int = 24, head: str = DEFAULT_HEAD) -> dict:
    """Run the main job on the shipped head ``head`` and write ``out/`` (see the module docstring); return the summary.

    ``out`` must be new, empty, or an earlier demo's folder (checked before any work);
    anything else of the user's is left alone.
    """

    out = Path(out)
    check_output_dir(out, owner=DEMO_OWNER)
    start = time.perf_counter()
    seed_everything(seed)
    stylizer = Stylizer.default(head=head)
    styles = list(STYLES)
    for name in (*styles, *blend_pair):
        stylizer.style(name)  # every D_T loads (and is checked against D_S) before any output
    summary: dict = {"model": head, "model_name": stylizer.model.name, "vertices": stylizer.model.n_verts, "styles": styles,
                     "seed": seed, "renderer": "pyrender" if gl_available() else "matplotlib", "files": [],
                     "faces": [], "seconds": {}}
    with atomic_dir(out, owner=DEMO_OWNER) as stage:
        writer = _Writer(stage, summary)

        def timed(section: str, run):
            t0 = time.perf_counter()
            result = run()
            summary["seconds"][section] = round(time.perf_counter() - t0, 2)
            return result

        latents = timed("stylize", lambda: _stylize_faces(stylizer, writer, styles, seed, size))
        timed("blend", lambda: _blend_strip(stylizer, writer, latents[0], blend_pair, size))
        timed("animate", lambda: _talk_gif(stylizer, writer, latents[0], blend_pair[0], gif_frames, size))
        timed("topologies", lambda: _topologies(stylizer.model, writer, size))
        timed("rig", lambda: _rig(stylizer, writer, latents[0], blend_pair[0]))
        errors = [s["fraction"] for f in summary["faces"] for s in f["styles"].values()]
        summary["mean_fraction_of_style"] = round(float(np.mean(errors)), 3)
        summary["seconds"]["total"] = round(time.perf_counter() - start, 2)
        (stage / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        (stage / "index.html").write_text(_index_html(summary, writer.captions))
    return summary


def _index_html(summary: dict, captions: list[tuple[str, str]]) -> str:
    rows = "".join(
        f"<tr><td>face {i} ({html.escape(f['input'])}, {f['input_vertices']} v)</td>"
        + "".join(f"<td>{s['error_mm']:.2f} mm ({s['fraction']:.0%})</td>" for s in f["styles"].values()) + "</tr>"
        for i, f in enumerate(summary["faces"]))
    head = "".join(f"<th>{html.escape(s)}</th>" for s in summary["styles"])
    figures = "".join(f'<figure><img src="{html.escape(name)}" alt="{html.escape(name)}">'
                      f"<figcaption>{html.escape(text)}</figcaption></figure>" for name, text in captions)
    # Every file the demo wrote, not only the pictures: the meshes and the rig are what a user takes away.
    files = "".join(f'<li><a href="{html.escape(name)}">{html.escape(name)}</a></li>'
                    for name in [*summary["files"], "summary.json"])
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>lego demo</title>
<style>body{{font-family:sans-serif;max-width:1400px;margin:2em auto;padding:0 1em}}
img{{max-width:100%}}figure{{margin:2em 0}}figcaption{{color:#444}}
table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}</style></head>
<body><h1>lego demo: one-shot stylized faces from any topology</h1>
<p>Model {html.escape(summary['model'])}: {html.escape(summary['model_name'])} ({summary['vertices']} vertices), renderer {summary['renderer']},
{summary['seconds']['total']} s in all. Ground-truth error of each stylized face (RMS over the template's
vertices, and as a fraction of the style's own displacement; mean {summary['mean_fraction_of_style']:.0%}):</p>
<table><tr><th>face</th>{head}</tr>{rows}</table>
{figures}
<h2>Files</h2>
<ul>{files}</ul>
</body></html>
"""
