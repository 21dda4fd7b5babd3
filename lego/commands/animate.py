"""``lego animate``: a face file in any topology, stylized and driven by an expression clip, to a GIF or MP4.

The clip is a named one, a ``.npy`` array (``--clip``), or a take of ARKit blendshape weights
(``--arkit``: a Live Link Face or MediaPipe CSV, :mod:`lego.arkit`), which drives a head whose
expressions carry ARKit's names (``--model ict``).
"""

from __future__ import annotations

import argparse
import time
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from lego.animate import CLIPS, animate, make_clip, require_mp4_writer, write_video
from lego.arkit import load_arkit
from lego.assets import DEFAULT_HEAD, load_model
from lego.mage.fit import MAX_FIT_RESIDUAL_MM
from lego.mesh import load_mesh, save_mesh
from lego.stylize import Stylizer
from lego.utils import atomic_dir, check_new_output, check_number, check_output_dir
from lego.viz import render_mesh

#: The picture sizes (pixels) and clip lengths (frames) the command accepts.
MIN_PICTURE_PX, MAX_PICTURE_PX, MAX_FRAMES = 16, 2048, 10_000


def run_animation(input_path: str | PathLike, out: str | PathLike, *, style: str, clip: str | None = None,
                  frames: int = 24, size: int = 256, fps: float = 12, meshes_dir: str | PathLike | None = None,
                  force: bool = False, preset: str | None = None, model: str = DEFAULT_HEAD,
                  arkit: str | PathLike | None = None,
                  max_fit_mm: float | None = MAX_FIT_RESIDUAL_MM) -> dict[str, Any]:
    """Stylize the face in ``input_path`` and animate it with ``clip``; write ``out`` (``.gif`` or ``.mp4``).

    ``clip`` is a name of :data:`lego.animate.CLIPS` or a ``.npy`` file of a ``(T, E)`` or
    ``(T, E + 1)`` array (see :func:`lego.animate.make_clip`); None: ``"talk"``. ``arkit``, instead
    of ``clip``, is a CSV of ARKit blendshape weights, one frame per row (:func:`lego.arkit.load_arkit`),
    for a head with ARKit's expression names (``"ict"``). ``meshes_dir`` also writes each
    frame as an OBJ. ``model`` is the shipped head (``lego.assets.HEADS``). A style name loads ``preset``'s shipped D_T (default
    ``lego.assets.DEFAULT_STYLE_PRESET``). Inputs and outputs are checked before any work.
    """
    start = time.perf_counter()
    if clip is not None and arkit is not None:
        raise ValueError("give --clip or --arkit, not both: each is a whole clip")
    check_number(size, "--size", MIN_PICTURE_PX, MAX_PICTURE_PX, integer=True)
    check_number(fps, "--fps", 0.1, 120)
    check_number(frames, "--frames", 1, MAX_FRAMES, integer=True)
    out = check_new_output(Path(out), force=force, what="animation")
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"{out}: an animation must end in .gif or .mp4")
    if out.suffix.lower() == ".mp4":
        require_mp4_writer()
    if meshes_dir is not None:
        check_output_dir(Path(meshes_dir), owner="lego animate", option="--meshes")
    face = load_mesh(input_path)
    psi = None
    if arkit is not None:  # the take and the head's names are checked before D_S and MAGE load
        psi = load_arkit(arkit, load_model(model))
        if len(psi) > MAX_FRAMES:
            raise ValueError(f"--arkit {arkit}: {len(psi)} frames; lego animate takes at most {MAX_FRAMES}")
    clip = "talk" if clip is None and psi is None else clip
    stylizer = Stylizer.default(preset=preset, head=model, max_fit_mm=max_fit_mm)
    if psi is not None:
        the_clip = make_clip(psi, stylizer.model)
    elif clip in CLIPS:
        the_clip = make_clip(clip, stylizer.model, frames=frames)
    elif Path(clip).suffix == ".npy" and Path(clip).is_file():
        the_clip = make_clip(np.load(clip, allow_pickle=False), stylizer.model)
    else:
        raise ValueError(f"--clip must be one of {', '.join(CLIPS)} or a .npy file of (T, E) psi; got {clip!r}")
    verts = animate(stylizer, face, style, the_clip)
    faces = stylizer.model.faces.numpy()
    pictures = [render_mesh(v, faces, size=size, azimuth=25) for v in verts]
    write_video(out, pictures, fps=fps)
    if meshes_dir is not None:
        with atomic_dir(Path(meshes_dir), owner="lego animate") as stage:
            for t, v in enumerate(verts):
                save_mesh(stage / f"frame_{t:04d}.obj", v, faces)
    return {"path": str(out), "frames": len(the_clip), "seconds": round(time.perf_counter() - start, 2)}


def main(args: argparse.Namespace) -> None:
    report = run_animation(args.input, args.out, style=args.style, clip=args.clip, frames=args.frames,
                           size=args.size, fps=args.fps, meshes_dir=args.meshes, force=args.force,
                           preset=args.preset, model=args.model, arkit=args.arkit,
                           max_fit_mm=args.max_fit_mm)
    print(f"wrote {report['path']} ({report['frames']} frames) in {report['seconds']} s")
