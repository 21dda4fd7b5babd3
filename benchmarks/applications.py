"""The applications' figures: lego stylize end to end, ground truth in foreign topologies, studio latency, bad input.

    python benchmarks/applications.py [--faces 5] [--sections 1,2,3,4]

1. ``lego stylize`` (the library call behind the command, in a fresh process
   state: operator cache cleared) of a 5k- and a 20k-vertex foreign mesh of an
   unseen face, split into load (files and networks), MAGE (with its
   refinement, ``lego.mage.refine_latent``), D_T and write, with the default
   refinement and with ``--refine-steps 0``. Goal: at most 2 s for 5k
   vertices, first call, on 2 cores (set before the refinement existed).
2. Ground-truth error of ``Stylizer.stylize`` on held-out neutral faces given
   in foreign topologies, for the ``template`` output (against the procedural
   style of the true face at the template's vertices) and the ``input`` output
   (against the style at each input vertex's own surface point), beside the
   same faces given in template topology. Mean over the five styles, mm and
   as a fraction of the style's displacement. Beside them, what copying the
   exemplar's displacement onto the true faces leaves: these faces are harder
   than table1's (the copy leaves 0.28 on these 5 and 0.18 on table1's 10), so
   compare each figure with the copy on the same faces, not with table1.
3. The style studio's update latency (``lego.widgets.render_studio``), median
   and worst of 20 updates after one warm-up (the first builds the GL context).
4. Bad input to ``lego stylize``: the message, and that no output file appeared.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from lego.assets import load_exemplar
from lego.cli import main as lego_main
from lego.commands.stylize import run_stylize
from lego.mage import DEFAULT_REFINE_STEPS, clear_operator_cache
from lego.mage.quality import evaluation_inputs
from lego.mesh import Mesh, save_mesh
from lego.metrics import held_out_coefficients
from lego.remesh import decimate, loop_subdivide
from lego.styles import STYLES, apply_style
from lego.stylize import Stylizer
from lego.widgets import StudioSession, render_studio


def _rms_mm(a, b) -> float:
    return float(np.sqrt(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).sum(1).mean())) * 1000


def end_to_end(tmp: Path, face: np.ndarray, faces: np.ndarray) -> None:
    print("1. lego stylize end to end, first call (seconds)")
    print(f"{'verts':>7} {'refine':>7} {'load':>6} {'MAGE':>6} {'D_T':>6} {'write':>6} {'total':>6}")
    v1, f1 = loop_subdivide(face, faces, 1)
    v2, f2 = loop_subdivide(face, faces, 2)
    for (v, f), steps in itertools.product((decimate(v1, f1, vertex_count=5000), decimate(v2, f2, vertex_count=20000)),
                                           (DEFAULT_REFINE_STEPS, 0)):
        src = save_mesh(tmp / f"face_{len(v)}.obj", v, f)
        clear_operator_cache()
        with tempfile.TemporaryDirectory() as cache:
            import os

            os.environ["LEGO_CACHE"] = cache  # nothing from an earlier run on disk either
            t0 = time.perf_counter()
            report = run_stylize(src, tmp / f"out_{len(v)}.obj", styles=["goblin"], force=True, refine_steps=steps)
            total = time.perf_counter() - t0
        s = report["seconds"]
        print(f"{len(v):7d} {steps:7d} {s['load']:6.2f} {s['mage']:6.2f} {s['dt']:6.2f} {s['write']:6.2f} {total:6.2f}")


def ground_truth(stylizer: Stylizer, n: int) -> None:
    model = stylizer.model
    tf = model.faces.numpy()
    shape, expression = held_out_coefficients(model, n, expression_std=0.0)
    with torch.no_grad():
        truth = model(shape, expression)
        targets = {s: apply_style(s, model, truth) for s in STYLES}
    inputs = evaluation_inputs(model, kinds=("template", "simplified", "cloud", "midpoint"))
    print(f"\n2. ground truth on {n} held-out neutral faces, mean over the five styles (mm, fraction of the style)")
    copy_mm, copy_f = [], []
    for name in STYLES:
        pair = load_exemplar(name)
        for b in range(n):
            target = targets[name][b].numpy()
            copy_mm.append(_rms_mm(truth[b].numpy() + (pair.target - pair.source).numpy(), target))
            copy_f.append(copy_mm[-1] / _rms_mm(target, truth[b].numpy()))
    print(f"{'(copy M_T - M_S on the true faces)':34s} {np.mean(copy_mm):7.2f} ({np.mean(copy_f):4.2f})")
    print(f"{'input':11s} {'template out':>16s} {'input out':>16s}")
    rng = np.random.default_rng(0)
    for kind, inp in inputs.items():
        tpl, own, tpl_f, own_f = [], [], [], []
        for b in range(n):
            face = Mesh(inp.verts_on(tf, truth[b].double().numpy(), rng), inp.faces)
            z = stylizer.encode(face.verts, face.faces)
            for name in STYLES:
                target = targets[name][b].numpy()
                style_mm = _rms_mm(target, truth[b].numpy())
                out = stylizer.stylize(face, name, z=z)
                tpl.append(_rms_mm(out.verts, target))
                tpl_f.append(tpl[-1] / style_mm)
                out_in = stylizer.stylize(face, name, z=z, topology="input")
                target_in = inp.verts_on(tf, target.astype(np.float64))
                own.append(_rms_mm(out_in.verts, target_in))
                own_f.append(own[-1] / _rms_mm(target_in, inp.verts_on(tf, truth[b].double().numpy())))
        print(f"{kind:11s} {np.mean(tpl):7.2f} ({np.mean(tpl_f):4.2f})  {np.mean(own):7.2f} ({np.mean(own_f):4.2f})")


def studio_latency(stylizer: Stylizer) -> None:
    session = StudioSession(stylizer, ["goblin", "elf", "cartoon"])
    session.random_face(1)
    render_studio(session, [1, 0, 0])  # warm-up: the GL context
    times = []
    for i in range(20):
        t0 = time.perf_counter()
        render_studio(session, [1 - i / 20, i / 20, 0.1], [i / 10, 0, 0.5], jaw=0.01 * i,
                      topology="input" if i % 2 else "template")
        times.append(time.perf_counter() - t0)
    print(f"\n3. studio update (render included, 256 px): median {np.median(times):.3f} s, worst {max(times):.3f} s "
          "(goal 0.3 s)")


def bad_inputs(tmp: Path, face: np.ndarray, faces: np.ndarray) -> None:
    import contextlib
    import io

    print("\n4. bad input to lego stylize (exit code, message, output left behind)")
    (tmp / "garbage.obj").write_text("this is not a mesh\n")
    far = save_mesh(tmp / "far.obj", face + np.array([3.0, 0.0, 0.0]), faces)
    good = save_mesh(tmp / "good.obj", face, faces)
    other = tmp / "other_dt.pt"
    from lego.assets import head_files
    from lego.checkpoints import load_network, save_checkpoint, weights_id

    ds, _ = load_network(head_files("tiny").ds_path())
    with torch.no_grad():
        next(ds.parameters()).add_(1e-3)  # a D_S of its own: its D_T is another network's
    save_checkpoint(other, ds, kind="D_T", extra={"source_id": weights_id(ds)})
    cases = {"unreadable file": [str(tmp / "garbage.obj"), "--style", "goblin"],
             "far from the head's frame": [str(far), "--style", "goblin"],
             "unknown style": [str(good), "--style", "dragon"],
             "D_T from another D_S": [str(good), "--dt", str(other)]}
    for label, args in cases.items():
        out = tmp / f"bad_{label.replace(' ', '_')}.obj"
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            code = lego_main(["stylize", *args, "--out", str(out)])
        print(f"  {label:26s} exit {code}, output exists: {out.exists()}; {err.getvalue().strip()[:150]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--faces", type=int, default=5)
    parser.add_argument("--sections", default="1,2,3,4", help="which of the four parts to run, e.g. 1,3")
    args = parser.parse_args()
    sections = {int(x) for x in args.sections.split(",") if x}
    stylizer = Stylizer.default()
    model = stylizer.model
    shape, _ = held_out_coefficients(model, 1, seed=777, expression_std=0.0)
    face = model(shape)[0].detach().double().numpy()
    faces = model.faces.numpy()
    print(f"torch threads: {torch.get_num_threads()}")
    with tempfile.TemporaryDirectory() as tmp:
        if 1 in sections:
            end_to_end(Path(tmp), face, faces)
        if 2 in sections:
            ground_truth(stylizer, args.faces)
        if 3 in sections:
            studio_latency(stylizer)
        if 4 in sections:
            bad_inputs(Path(tmp), face, faces)


if __name__ == "__main__":
    main()
