"""``lego stylize`` and ``lego blend``: read a face, stylize it, write the result (OBJ, PLY or GLB)."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from lego.assets import DEFAULT_HEAD
from lego.mage.align import MAX_LANDMARK_DISTANCE, Alignment, align_to_template
from lego.mage.fit import MAX_FIT_RESIDUAL_MM
from lego.mesh import Mesh, load_mesh, save_mesh
from lego.morphable import MorphableModel, check_coefficients
from lego.nets import SurfaceDeformationNetwork
from lego.stylize import TOPOLOGIES, FrameError, Stylized, Stylizer, blend, check_blend_weights, check_input_size
from lego.utils import check_new_output


def _parse_floats(text: str | None, what: str) -> list[float] | None:
    """Comma-separated finite numbers (None stays None); a clear error naming the option otherwise."""
    if text is None:
        return None
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{what} must be comma-separated numbers, got {text!r}") from None
    if not values or not all(np.isfinite(values)):
        raise ValueError(f"{what} must be finite numbers, got {text!r}")
    return values


def run_stylize(input_path: str | PathLike, out: str | PathLike, *, styles: Sequence[str],
                weights: Sequence[float] | str | None = None, topology: str = "template",
                expression: str | None = None, align: bool = False, force: bool = False,
                refine_steps: int | None = None, preset: str | None = None,
                model: str = DEFAULT_HEAD, max_fit_mm: float | None = MAX_FIT_RESIDUAL_MM,
                landmarks: str | PathLike | None = None) -> dict[str, Any]:
    """Stylize the face in ``input_path`` with one style, or a blend of several, and write ``out``.

    ``landmarks`` (a JSON file, :func:`read_landmarks`) aligns the face from them (it implies ``align``).

    ``model`` names the shipped head (``lego.assets.HEADS``) whose D_S, MAGE and styles run.
    ``preset`` picks which shipped D_T a style name loads (``lego.assets.SHIPPED_PRESETS``;
    default ``DEFAULT_STYLE_PRESET``).

    Every input is read and checked, and the output checked writable and new
    (or ``force``), before any work; the output file appears only when complete.

    Returns:
        A report: the output path, its vertex count, the topology, seconds per stage.
    """
    start = time.perf_counter()
    out, face, target, psi = read_job(input_path, out, topology, expression, force=force)
    named = read_landmarks(landmarks) if landmarks is not None else None
    w: list[float] | None = None
    if len(styles) > 1:
        w = _parse_floats(weights, "--weights") if isinstance(weights, str) or weights is None else list(weights)
        w = check_blend_weights([1.0 / len(styles)] * len(styles) if w is None else w, len(styles), "--weights")
    stylizer = Stylizer.default(refine_steps, preset=preset, head=model, max_fit_mm=max_fit_mm)
    style: SurfaceDeformationNetwork
    if w is not None:
        style = blend([stylizer.style(s) for s in styles], w)
    else:
        style = stylizer.style(styles[0])
    load_time = time.perf_counter() - start
    face, fit = align_input(face, stylizer.model, input_path, named) if align or named else (face, None)
    with aligned_or_explained(fit):
        result = stylizer.stylize(face, style, topology=target, expression=psi)
    return write_result(out, result, fit, {"load": load_time}, stylizer.last_fit_mm)


@contextmanager
def aligned_or_explained(fit: Alignment | None) -> Iterator[None]:
    """Run a stylizer call; a :class:`FrameError` after ``--align`` says the alignment itself is the doubt."""
    try:
        yield
    except FrameError as exc:
        if fit is None:
            raise
        raise ValueError(f"--align {fit.summary()}, yet {exc.finding}: the alignment is likely wrong (a partial "
                         "face or a mask can match another part of the head); --max-fit-mm 0 takes it as it "
                         "is") from exc


def read_job(input_path: str | PathLike, out: str | PathLike, topology: str, expression: str | None, *,
             force: bool) -> tuple[Path, Mesh, str | Mesh, list[float] | None]:
    """The checks and reads every mesh command shares, before any work: the output (new or ``force``;
    .obj, .ply or .glb), the input face, the desired topology (a name or a mesh file) and ``psi``."""
    out = check_new_output(Path(out), force=force, what="output mesh")
    if out.suffix.lower() not in (".obj", ".ply", ".glb"):
        raise ValueError(f"{out}: the output must end in .obj, .ply or .glb")
    face = load_mesh(input_path)
    check_input_size(len(face.verts))
    target: str | Mesh = topology
    if topology not in TOPOLOGIES:
        if not Path(topology).is_file():
            raise ValueError(f"--topology must be template, input or a mesh file on the template surface; "
                             f"{topology!r} is none of these")
        target = load_mesh(topology)
        if target.faces is None:
            raise ValueError(f"{topology}: a desired topology must be a mesh with faces, not a point cloud")
    psi = _parse_floats(expression, "--expression")
    if psi is not None:
        check_coefficients(psi, "--expression")
    return out, face, target, psi


def read_landmarks(path: str | PathLike) -> dict[str, Any]:
    """``--landmarks FILE``: a JSON object from landmark names to the input's vertex indices or to points in its
    frame and units, e.g. ``{"nose_tip": 1234, "multipie_36": [12.1, 40.2, 88.0], ...}`` (names: the head's
    ``model.landmarks``; at least 3, checked by :func:`lego.mage.align.landmark_points`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--landmarks {path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--landmarks {path}: not JSON ({exc})") from exc
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise ValueError(f"--landmarks {path}: expected an object of landmark names, e.g. "
                         '{"nose_tip": 1234, "multipie_36": [12.1, 40.2, 88.0]}')
    return data


def align_input(face: Mesh, model: MorphableModel, input_path: str | PathLike,
                landmarks: dict[str, Any] | None = None) -> tuple[Mesh, Alignment]:
    """The face moved into the head's frame (``--align``, or from ``--landmarks``), with the similarity found;
    refused when the alignment does not converge."""
    fit = align_to_template(face.verts, model, landmarks=landmarks)
    if not fit.converged:
        if fit.landmark_rms is not None and fit.landmark_rms > MAX_LANDMARK_DISTANCE:
            raise ValueError(f"{input_path}: aligned from --landmarks, they end {fit.landmark_rms * 1000:.1f} mm "
                             f"(RMS) from the model's, more than {MAX_LANDMARK_DISTANCE * 1000:g} mm: is every "
                             "landmark the point its name says (left and right are the face's own)?")
        hint = "" if landmarks else "; for a partial face (a mask, a frontal scan) give --landmarks"
        raise ValueError(f"{input_path}: could not align the input to the template ({fit.rms * 1000:.1f} mm "
                         f"RMS after ICP); is it a head?{hint}")
    if fit.doubt:
        raise ValueError(f"{input_path}: --align {fit.summary()}, but {fit.doubt}: the alignment may be wrong (a "
                         "partial face, a mask or a frontal scan can match another part of the head); give "
                         "--landmarks FILE with a few named points of the face")
    return Mesh(fit.verts, face.faces), fit


def write_result(out: Path, result: Stylized, fit: Alignment | None, timings: dict[str, float],
                 fit_mm: float | None = None) -> dict[str, Any]:
    """Write a result mesh, back in the input's own frame and units when it was aligned; the report
    (with ``fit_mm``, the refined surface's RMS distance from the face's points, when measured)."""
    t0 = time.perf_counter()
    verts = result.verts if fit is None else fit.to_input(result.verts)
    save_mesh(out, verts, result.faces)
    timings = {**timings, **result.timings, "write": time.perf_counter() - t0}
    report: dict[str, Any] = {"path": str(out), "vertices": int(len(verts)), "topology": result.topology,
                              "seconds": {k: round(v, 3) for k, v in timings.items()}}
    if fit_mm is not None:
        report["fit_mm"] = round(fit_mm, 3)
    if fit is not None:
        report["alignment"] = {"scale": fit.scale, "rotation_degrees": round(fit.rotation_degrees, 3),
                               "residual_mm": round(fit.rms * 1000, 3), "summary": fit.summary()}
    return report


def main(args: argparse.Namespace) -> None:
    if args.command == "blend":
        styles = [s for s in args.styles.split(",") if s]
        if len(styles) < 2:
            raise ValueError("--styles needs at least two styles, comma-separated (e.g. goblin,elf)")
        weights = args.weights
    else:
        if (args.style is None) == (args.dt is None):
            raise ValueError("give exactly one of --style NAME or --dt FILE")
        styles, weights = [args.style or str(args.dt)], None
    report = run_stylize(args.input, args.out, styles=styles, weights=weights, topology=args.topology,
                         expression=args.expression, align=args.align, force=args.force,
                         refine_steps=args.refine_steps, preset=args.preset, model=args.model,
                         max_fit_mm=args.max_fit_mm, landmarks=args.landmarks)
    print_report(report)


def print_report(report: dict[str, Any]) -> None:
    """What a mesh command prints: the alignment found (with ``--align``), the file, its timings."""
    if "alignment" in report:
        print(report["alignment"]["summary"] + "; the output is in the input's frame and units")
    secs = ", ".join(f"{k} {v:.2f} s" for k, v in report["seconds"].items())
    fitted = f"the fit {report['fit_mm']:.2f} mm RMS from the face; " if "fit_mm" in report else ""
    print(f"wrote {report['path']} ({report['vertices']} vertices, {report['topology']} topology; {fitted}{secs})")
