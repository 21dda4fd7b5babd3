"""How well MAGE recovers faces, per input kind: the numbers ``benchmarks/mage_quality.py`` prints.

Each held-out face (coefficients never drawn in training) is written in the
input kinds a user sends (:data:`INPUT_KINDS`): the template's own mesh, Loop-2,
a 25 % simplification, the face-mask crop, a noisy 3k-point cloud, and a
``midpoint`` remesh (a coarse decimation split to small edges by trimesh),
which training never shows. Every kind's vertices sit on the true face
surface, by barycentric coordinates on the template.

Faces from outside do not: :data:`FOREIGN_KINDS` are built from the true face's
mesh by what a scanner or another tool does to it, and their vertices lie off
the polygon surface (:class:`ForeignInput`): a real Loop-2 subdivision (Loop's
rule smooths, unprojected), a marching-cubes surface of a 2 mm voxelization,
the face region as a scan sees it (holes, 0.3 mm noise), and the noisy cloud with
5 % outliers in the head's bounding box.

The score is the RMS distance in millimetres between ``D_S(template; z)`` and
the true face at the template's vertices (only the face region for the crop,
which sees nothing else), for ``z`` from MAGE alone and from MAGE followed by
:func:`~lego.mage.fit.refine_latent`. ``fit_latent`` on the template mesh
(correspondence known) is the anchor: it is D_S's own floor.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lego.mage.fit import at_most, refine_latent
from lego.mage.model import MAGE
from lego.morphable import MorphableModel
from lego.remesh import (
    closest_point,
    crop,
    decimate,
    remesh_template,
    stray_points,
    vertex_face_barycentrics,
)
from lego.sampling import sample_point_cloud

__all__ = ["INPUT_KINDS", "FOREIGN_KINDS", "EvalInput", "ForeignInput", "evaluation_inputs", "foreign_inputs",
           "mage_errors"]

#: Input kinds of the quality table, in its order; "midpoint" is never trained on.
INPUT_KINDS = ("template", "loop2", "simplified", "crop", "cloud", "midpoint")
CLOUD_POINTS = 3000
CLOUD_NOISE = 3e-4  # meters
#: Input kinds whose vertices are not on the true surface (:func:`foreign_inputs`), beside the
#: projected kind each is compared with.
FOREIGN_KINDS = {"loop2_real": "loop2", "marching": "template", "scan_mask": "crop", "outlier_cloud": "cloud"}
VOXEL_PITCH = 2e-3  # meters
OUTLIER_SHARE = 0.05


@dataclass(frozen=True)
class EvalInput:
    """One input kind on the template: where its vertices sit (``face_id``, ``bary``) and its faces."""

    kind: str
    face_id: np.ndarray
    bary: np.ndarray
    faces: np.ndarray | None
    noise: float = 0.0

    def verts_on(self, template_faces: np.ndarray, face_verts: np.ndarray,
                 rng: np.random.Generator | None = None) -> np.ndarray:
        """``(M, 3)`` this input's vertices on a face in template topology ``(N, 3)``."""
        tri = face_verts[template_faces[self.face_id]]
        v = (tri * self.bary[:, :, None]).sum(1)
        if self.noise and rng is not None:
            v = v + self.noise * rng.standard_normal(v.shape)
        return v


def evaluation_inputs(model: MorphableModel, kinds: tuple[str, ...] = INPUT_KINDS, seed: int = 0) -> dict[str, EvalInput]:
    """The input kinds of the quality table on ``model``'s template (deterministic in ``seed``)."""
    import trimesh


    v = model.v_template.detach().double().cpu().numpy()
    f = model.faces.cpu().numpy().astype(np.int64)
    out: dict[str, EvalInput] = {}
    for kind in kinds:
        if kind in ("template", "loop2", "simplified"):
            _, new_f, fid, bary = remesh_template(v, f, "original" if kind == "template" else kind)
            out[kind] = EvalInput(kind, fid, bary, new_f)
        elif kind == "crop":
            mask = np.zeros(len(v), bool)
            mask[model.regions["face"].cpu().numpy()] = True
            _, new_f, kept = crop(v, f, mask)
            fid, bary = vertex_face_barycentrics(f, len(v))
            out[kind] = EvalInput(kind, fid[kept], bary[kept], new_f)
        elif kind == "cloud":
            _, fid, bary = sample_point_cloud(v, f, CLOUD_POINTS, seed=seed)
            out[kind] = EvalInput(kind, np.asarray(fid), np.asarray(bary), None, CLOUD_NOISE)
        elif kind == "midpoint":
            cv, cf = decimate(v, f, vertex_count=len(v) // 10)
            edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
            sv, sf = trimesh.remesh.subdivide_to_size(cv, cf, max_edge=0.8 * edge)
            _, fid, bary, _ = closest_point(v, f, sv)
            out[kind] = EvalInput(kind, fid, bary, np.asarray(sf, dtype=np.int64))
        else:
            raise ValueError(f"unknown input kind {kind!r}; valid: {INPUT_KINDS}")
    return out


@dataclass(frozen=True)
class ForeignInput:
    """An input kind made from the true face's mesh, off its polygon surface.

    ``build(face_verts (N, 3), template_faces (F, 3), rng) -> (points (M, 3), faces (K, 3) or None)``.
    ``region``: the model region it is scored on (``None``: the whole head).
    """

    kind: str
    build: Any
    region: str | None = None


def _loop2_real(v: np.ndarray, f: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sv, sf = trimesh.remesh.subdivide_loop(v, f, iterations=2)
    return np.asarray(sv, np.float64), np.asarray(sf, np.int64)


def _marching(v: np.ndarray, f: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        import skimage  # noqa: F401  (trimesh's marching cubes)
    except ImportError as error:
        raise ImportError("the marching-cubes input kind needs scikit-image: pip install 'lego[test]'") from error

    # A shell voxelization (the head is open at the neck): the surface comes back as a thin double wall,
    # each side about half a pitch off the true one, decimated to the template's size.
    grid = trimesh.Trimesh(v, f, process=False).voxelized(VOXEL_PITCH)
    mesh = grid.marching_cubes
    mesh.apply_transform(grid.transform)
    return decimate(np.asarray(mesh.vertices), np.asarray(mesh.faces), vertex_count=len(v))


def _scan_mask(model: MorphableModel):
    face = model.regions["face"].cpu().numpy()

    def build(v: np.ndarray, f: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        keep = np.zeros(len(v), bool)
        keep[face] = True
        size = np.linalg.norm(v[face].max(0) - v[face].min(0))
        for centre in v[rng.choice(face, 3, replace=False)]:  # three holes, each a tenth of the mask across
            keep &= np.linalg.norm(v - centre, axis=1) > 0.05 * size
        cv, cf, _ = crop(v, f, keep)
        return cv + CLOUD_NOISE * rng.standard_normal(cv.shape), cf

    return build


def _outlier_cloud(v: np.ndarray, f: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, None]:
    pts, _, _ = sample_point_cloud(v, f, CLOUD_POINTS, seed=int(rng.integers(2**31)))
    pts = np.asarray(pts, np.float64) + CLOUD_NOISE * rng.standard_normal((len(pts), 3))
    lo, hi = v.min(0), v.max(0)
    centre, half = (lo + hi) / 2, 0.6 * (hi - lo)
    n_out = int(round(OUTLIER_SHARE * len(pts)))
    outliers = centre + half * (2 * rng.random((n_out, 3)) - 1)
    return np.concatenate([pts, outliers]), None


def foreign_inputs(model: MorphableModel, kinds: tuple[str, ...] = tuple(FOREIGN_KINDS)) -> dict[str, ForeignInput]:
    """The :data:`FOREIGN_KINDS` asked for; each is built per face by :func:`mage_errors`."""
    makers = {"loop2_real": _loop2_real, "marching": _marching, "scan_mask": _scan_mask(model),
              "outlier_cloud": _outlier_cloud}
    unknown = [k for k in kinds if k not in makers]
    if unknown:
        raise ValueError(f"unknown foreign input kinds {unknown}; valid: {tuple(FOREIGN_KINDS)}")
    return {k: ForeignInput(k, makers[k], "face" if k == "scan_mask" else None) for k in kinds}


def _rms_mm(a: Tensor, b: Tensor) -> float:
    return float((a - b).square().sum(-1).mean().sqrt()) * 1000


@torch.no_grad()
def mage_errors(mage: MAGE, ds: nn.Module, model: MorphableModel, shape: Tensor, expression: Tensor, *,
                inputs: dict[str, EvalInput | ForeignInput] | None = None, refine_steps: int = 0,
                seed: int = 0, stray_factor: float = 0.0, **refine_options: Any) -> dict[str, dict[str, float]]:
    """Per input kind: mean RMS error (mm) of ``D_S(MAGE(input))`` against the true face, and seconds.

    Args:
        shape, expression: ``(B, S)``, ``(B, E)`` held-out coefficients.
        inputs: from :func:`evaluation_inputs` and :func:`foreign_inputs` (default: every projected kind).
        refine_steps: also score MAGE + :func:`~lego.mage.fit.refine_latent` (0: not).
        stray_factor: when > 0, a cloud's stray points (:func:`~lego.remesh.stray_points` at this factor)
            are left out before MAGE and the refinement, as ``lego stylize`` reads a cloud.
        refine_options: more keyword arguments of ``refine_latent`` (``trim``, ``lr``, ...).

    Returns:
        ``{kind: {"mage_mm", "expression_mm", "seconds", "vertices", "input_mm"}}`` (``input_mm``: the
        input's own RMS distance from the true surface, the floor of a fit that follows it), and
        with ``refine_steps`` also ``"refined_mm"``, ``"refined_expression_mm"``
        and ``"refine_seconds"``; ``expression_mm`` is the RMS error of the
        expression displacement ``D_S(z_s, z_e) - D_S(z_s, z_e(0))`` against
        the true ``FLAME(beta, psi) - FLAME(beta, 0)``.
    """
    inputs = inputs if inputs is not None else evaluation_inputs(model)
    tf = model.faces.cpu().numpy().astype(np.int64)
    truth = model(shape, expression)
    truth_neutral = model(shape, torch.zeros_like(expression))
    z_e0 = ds.encode(shape[:1] * 0, torch.zeros_like(expression[:1]))[:, mage.z_shape:]
    face = model.regions["face"]
    rng = np.random.default_rng(seed)

    def score(rows: dict[str, list[float]], prefix: str, z: Tensor, b: int, region: Any) -> None:
        rec = ds.deform_template(model, z)[0]
        neutral = ds.deform_template(model, torch.cat([z[:, :mage.z_shape], z_e0], -1))[0]
        rows["refined_mm" if prefix else "mage_mm"].append(_rms_mm(rec[region], truth[b][region]))
        rows[f"{prefix}expression_mm"].append(_rms_mm((rec - neutral)[region], (truth[b] - truth_neutral[b])[region]))

    out: dict[str, dict[str, float]] = {}
    for kind, inp in inputs.items():
        rows: dict[str, list[float]] = {"mage_mm": [], "expression_mm": [], "seconds": [], "input_mm": [], "refined_mm": [],
                                        "refined_expression_mm": [], "refine_seconds": []}
        if isinstance(inp, ForeignInput):
            region = model.regions[inp.region] if inp.region else slice(None)
        else:
            region = face if kind == "crop" else slice(None)
        sizes = []
        for b in range(len(shape)):
            if isinstance(inp, ForeignInput):
                pts, in_faces = inp.build(truth[b].double().cpu().numpy(), tf, rng)
            else:
                pts, in_faces = inp.verts_on(tf, truth[b].double().cpu().numpy(), rng), inp.faces
            if stray_factor and in_faces is None:
                pts = pts[~stray_points(pts, factor=stray_factor)]
            sizes.append(len(pts))
            off = closest_point(truth[b].double().cpu().numpy(), tf, at_most(pts, 2000, seed))[3]
            rows["input_mm"].append(float(np.sqrt(np.mean(off ** 2))) * 1000)
            t0 = time.perf_counter()
            z = mage.encode(pts, in_faces, cache=False)
            rows["seconds"].append(time.perf_counter() - t0)
            score(rows, "", z, b, region)
            if refine_steps:
                t0 = time.perf_counter()
                zr = refine_latent(ds, model, z, pts, steps=refine_steps, **refine_options)
                rows["refine_seconds"].append(time.perf_counter() - t0)
                score(rows, "refined_", zr, b, region)
        out[kind] = {k: float(np.mean(v)) for k, v in rows.items() if v}
        out[kind]["vertices"] = int(round(np.mean(sizes)))
    return out
