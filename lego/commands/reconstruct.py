"""``lego reconstruct``: a face in any topology fitted by the morphable model, in the template's topology."""

from __future__ import annotations

import argparse
import time
from os import PathLike
from typing import Any

from lego.assets import DEFAULT_HEAD
from lego.commands.stylize import (
    align_input,
    aligned_or_explained,
    print_report,
    read_job,
    read_landmarks,
    write_result,
)
from lego.mage.fit import MAX_FIT_RESIDUAL_MM
from lego.stylize import Stylizer


def run_reconstruct(input_path: str | PathLike, out: str | PathLike, *, topology: str = "template",
                    expression: str | None = None, align: bool = False, force: bool = False,
                    refine_steps: int | None = None, model: str = DEFAULT_HEAD,
                    max_fit_mm: float | None = MAX_FIT_RESIDUAL_MM,
                    landmarks: str | PathLike | None = None) -> dict[str, Any]:
    """Write ``D_S(z)`` of the face in ``input_path``: its latent from MAGE plus the refinement, the
    3DMM fit of a scan given in any topology (mesh or point cloud), on the shipped head ``model``.

    With ``align`` the face is first brought into the head's frame (similarity ICP) and the result is
    written back in the input's own frame and units; the report's ``alignment`` says what was found.
    ``landmarks`` (a JSON file, :func:`lego.commands.stylize.read_landmarks`) aligns from them (implies ``align``).
    Inputs are checked and the output checked new (or ``force``) before any work.
    """
    start = time.perf_counter()
    out, face, target, psi = read_job(input_path, out, topology, expression, force=force)
    named = read_landmarks(landmarks) if landmarks is not None else None
    stylizer = Stylizer.default(refine_steps, head=model, max_fit_mm=max_fit_mm)
    load_time = time.perf_counter() - start
    face, fit = align_input(face, stylizer.model, input_path, named) if align or named else (face, None)
    with aligned_or_explained(fit):
        result = stylizer.reconstruct(face, topology=target, expression=psi)
    return write_result(out, result, fit, {"load": load_time}, stylizer.last_fit_mm)


def main(args: argparse.Namespace) -> None:
    print_report(run_reconstruct(args.input, args.out, topology=args.topology, expression=args.expression,
                                 align=args.align, force=args.force, refine_steps=args.refine_steps,
                                 model=args.model, max_fit_mm=args.max_fit_mm, landmarks=args.landmarks))
