"""``lego export-rig``: a face in any topology to its stylized blend-shape rig (OBJ targets and a GLB)."""

from __future__ import annotations

import argparse
from os import PathLike
from pathlib import Path
from typing import Any

from lego.assets import DEFAULT_HEAD
from lego.export import RIG_OWNER, default_amplitude, export_blendshapes
from lego.mage.fit import MAX_FIT_RESIDUAL_MM
from lego.mesh import load_mesh
from lego.morphable import MAX_JAW_RADIANS, check_coefficients
from lego.stylize import Stylizer
from lego.utils import check_output_dir


def run_export_rig(input_path: str | PathLike, out: str | PathLike, *, style: str, amplitude: float | None = None,
                   jaw_angle: float = 0.3, preset: str | None = None, model: str = DEFAULT_HEAD,
                   max_fit_mm: float | None = MAX_FIT_RESIDUAL_MM) -> dict[str, Any]:
    """Read a face and write its stylized rig folder, on the shipped head ``model`` (a style name
    loads ``preset``'s shipped D_T)."""
    if amplitude is not None:
        check_coefficients(amplitude, "--amplitude")
    check_coefficients(jaw_angle, "--jaw", MAX_JAW_RADIANS)
    check_output_dir(Path(out), owner=RIG_OWNER)
    face = load_mesh(input_path)
    stylizer = Stylizer.default(preset=preset, head=model, max_fit_mm=max_fit_mm)
    if amplitude is None:
        amplitude = default_amplitude(stylizer.model)
    return export_blendshapes(stylizer, face, style, out, amplitude=amplitude, jaw_angle=jaw_angle)


def main(args: argparse.Namespace) -> None:
    report = run_export_rig(args.input, args.out, style=args.style, amplitude=args.amplitude,
                            jaw_angle=args.jaw, preset=args.preset, model=args.model,
                            max_fit_mm=args.max_fit_mm)
    print(f"wrote {len(report['files'])} files to {args.out}: neutral.obj, {len(report['targets'])} targets "
          "as OBJ, and rig.glb with them as morph targets")
