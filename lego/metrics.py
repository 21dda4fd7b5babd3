"""Evaluation: reconstruction error of D_S on held-out faces in several topologies."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from lego.exemplar import exemplar_coefficients
from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork
from lego.remesh import remesh_template
from lego.sampling import SurfaceSamples
from lego.styles import apply_style, random_style_warp
from lego.transfers import CopyTransfer, HybridTransfer

__all__ = [
    "TABLE2_TOPOLOGIES", "HELD_OUT_SEED", "TemplateMesh", "template_topologies", "held_out_coefficients",
    "reconstruction_errors", "displacement_rms_mm", "stylization_errors", "stylization_error_maps",
    "random_warp", "random_warp_errors", "rigid_residuals", "rigid_error_mm",
]

#: The four topologies of the paper's Table 2, all lying on the template surface.
TABLE2_TOPOLOGIES = ("original", "simplified", "loop1", "loop2")

#: Seed of the held-out (beta, psi) draws; training draws use other seeds.
HELD_OUT_SEED = 20240617


@dataclass(frozen=True)
class TemplateMesh:
    """A mesh on the template surface: its vertices, its faces, and where each vertex sits on the template
    (``samples``: one point of the template surface per vertex, ``samples.kind`` the topology's name)."""

    verts: torch.Tensor  # (V, 3) meters, on the template surface
    faces: torch.Tensor  # (F, 3)
    samples: SurfaceSamples  # (V,) points: the template face and barycentrics of each vertex

    @property
    def name(self) -> str:
        return self.samples.kind


def template_topologies(model: MorphableModel, names: tuple[str, ...] = TABLE2_TOPOLOGIES) -> dict[str, TemplateMesh]:
    """The template written in each named topology (see ``lego.remesh.remesh_template``)."""
    out = {}
    for name in names:
        v, f, fid, bary = remesh_template(model.v_template.numpy(), model.faces.numpy(), name)
        out[name] = TemplateMesh(torch.as_tensor(v, dtype=torch.float32), torch.as_tensor(f),
                                 SurfaceSamples(torch.as_tensor(fid), torch.as_tensor(bary, dtype=torch.float32),
                                                kind=name))
    return out


def held_out_coefficients(model: MorphableModel, n: int = 32, seed: int = HELD_OUT_SEED,
                          expression_std: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed evaluation faces: ``(beta (n,S), psi (n,E))`` never drawn in training."""
    g = torch.Generator().manual_seed(seed)
    return model.sample_coefficients(n, expression_std=expression_std, generator=g)


@torch.no_grad()
def reconstruction_errors(net: SurfaceDeformationNetwork, model: MorphableModel, topologies: dict[str, TemplateMesh],
                          shape: torch.Tensor, expression: torch.Tensor, batch: int = 8) -> dict[str, dict[str, float]]:
    """MSE (m^2, per coordinate as the paper reports it) and RMSE (mm, per vertex) of
    ``D_S(topology verts; M(beta, psi))`` against FLAME(beta, psi) at the same surface points."""
    sq = {name: [] for name in topologies}
    for i in range(0, len(shape), batch):
        beta, psi = shape[i:i + batch], expression[i:i + batch]
        target = model(beta, psi)
        z = net.encode(beta, psi)
        for name, topo in topologies.items():
            pred = net.deform_mesh(topo.verts, z)
            sq[name].append((pred - topo.samples.evaluate(target, model.faces)).square().sum(-1).flatten())
    out = {}
    for name, chunks in sq.items():
        per_vertex = torch.cat(chunks)  # squared distances, m^2
        out[name] = {"mse": float(per_vertex.mean() / 3), "rmse_mm": math.sqrt(float(per_vertex.mean())) * 1000,
                     "vertices": int(len(topologies[name].verts))}
    return out


def displacement_rms_mm(model: MorphableModel, shape: torch.Tensor, expression: torch.Tensor) -> float:
    """RMS distance of the held-out faces from the template, mm: the scale errors compare to."""
    with torch.no_grad():
        d = model(shape, expression) - model.v_template
    return float(np.sqrt(d.square().sum(-1).mean().item())) * 1000


@torch.no_grad()
def stylization_errors(net: SurfaceDeformationNetwork, model: MorphableModel, style: str, *, n: int = 10,
                       seed: int = HELD_OUT_SEED + 1, expression_std: float = 1.0,
                       ds: SurfaceDeformationNetwork | None = None) -> dict[str, float]:
    """Ground-truth error of a stylizing network on held-out identities (procedural styles only).

    Returns millimetre RMS figures over ``n`` unseen identities:
    ``neutral_mm`` / ``expressive_mm``: ``|net(z) - style(FLAME(beta, psi))|`` with psi = 0 / random;
    ``style_rms_mm``: the style's own displacement ``|style(M) - M|`` (what doing nothing costs);
    ``neutral_frac`` / ``expressive_frac``: the errors as fractions of it;
    ``expression_mm``: error of the expression displacement ``net(z_s, z_e(psi)) - net(z_s, z_e(0))``
    against the ground truth's ``style(FLAME(beta, psi)) - style(FLAME(beta, 0))``, and
    ``expression_rms_mm`` the ground truth displacement's own size.

    With ``ds`` (the D_S the method stylizes), also the same errors against
    ``style(D_S(z))`` instead of ``style(FLAME)``: ``neutral_vs_ds_frac`` /
    ``expressive_vs_ds_frac`` (and ``_mm``). They take D_S's own reconstruction
    error out and leave the transfer's; ``floor_neutral_frac`` / ``floor_expressive_frac``
    are that D_S floor itself, ``style(D_S(z))`` against ``style(FLAME)``: what a
    perfect transfer on this D_S would still cost.
    """
    beta, psi = held_out_coefficients(model, n, seed=seed, expression_std=expression_std)
    zero = torch.zeros_like(psi)
    rms = lambda d: float(d.square().sum(-1).mean().sqrt()) * 1000  # noqa: E731
    gt_neutral = apply_style(style, model, model(beta, zero))
    gt_expr = apply_style(style, model, model(beta, psi))
    pred_neutral = net.deform_template(model, net.encode(beta, zero))
    pred_expr = net.deform_template(model, net.encode(beta, psi))
    style_rms = rms(gt_neutral - model(beta, zero))
    out = {
        "neutral_mm": rms(pred_neutral - gt_neutral), "expressive_mm": rms(pred_expr - gt_expr),
        "style_rms_mm": style_rms,
        "expression_mm": rms((pred_expr - pred_neutral) - (gt_expr - gt_neutral)),
        "expression_rms_mm": rms(gt_expr - gt_neutral),
    }
    out["neutral_frac"] = out["neutral_mm"] / style_rms
    out["expressive_frac"] = out["expressive_mm"] / style_rms
    if ds is not None:
        for name, p, pred in (("neutral", zero, pred_neutral), ("expressive", psi, pred_expr)):
            z = ds.encode(beta, p)
            styled_ds = apply_style(style, model, ds.deform_template(model, z))
            out[f"{name}_vs_ds_mm"] = rms(pred - styled_ds)
            out[f"{name}_vs_ds_frac"] = out[f"{name}_vs_ds_mm"] / style_rms
            truth = gt_neutral if name == "neutral" else gt_expr
            out[f"floor_{name}_frac"] = rms(styled_ds - truth) / style_rms
    return out


@torch.no_grad()
def stylization_error_maps(net: SurfaceDeformationNetwork, model: MorphableModel, style: str, *, n: int = 10,
                           seed: int = HELD_OUT_SEED + 1, expression_std: float = 1.0) -> dict[str, torch.Tensor]:
    """Where a stylizing network errs: per-vertex distances to the ground truth, meters.

    The same ``n`` held-out faces as :func:`stylization_errors` (same seed, same draws).
    Returns ``{"neutral": (n, N), "expressive": (n, N)}``: ``|net(z) - style(FLAME(beta, psi))|``
    at every template vertex, with psi = 0 and random. The RMS over a row is that face's
    error; over everything, ``stylization_errors``'s ``neutral_mm`` / ``expressive_mm`` (in m).
    """
    beta, psi = held_out_coefficients(model, n, seed=seed, expression_std=expression_std)
    out = {}
    for name, p in (("neutral", torch.zeros_like(psi)), ("expressive", psi)):
        truth = apply_style(style, model, model(beta, p))
        out[name] = (net.deform_template(model, net.encode(beta, p)) - truth).norm(dim=-1)
    return out


def random_warp(model: MorphableModel, k: int, seed: int = 1000) -> Callable[[torch.Tensor], torch.Tensor]:
    """Warp ``k`` of ``random_warp_errors``: ``lego.styles.random_style_warp`` with generator seed
    ``seed + k``, the same draws for every face, as a function ``(N, 3) -> (N, 3)`` meters."""
    def warp(v: torch.Tensor) -> torch.Tensor:
        return random_style_warp(model, v[None], torch.Generator().manual_seed(seed + k))[0]

    return warp


@torch.no_grad()
def random_warp_errors(model: MorphableModel, n_warps: int = 20, n_faces: int = 10,
                       seed: int = 1000) -> dict[str, list[float]]:
    """The transfers on random warps instead of the named styles: which prior a style follows.

    Warp k of ``lego.styles.random_style_warp`` (generator seed ``seed + k``, the same draws for
    every face, so one warp) turns the exemplar identity into the pair, and held-out neutral faces
    (a seed apart from ``stylization_errors``') into the truth. The true faces are transferred
    directly, with no D_S, so this is the transfer alone.

    Returns:
        ``{"copy M_T - M_S" | "Deformation Transfer" | "landmark field" | "field + DT hybrid": [n_warps
        floats]}``: per warp, the mean over faces of the RMS error as a fraction of that warp's own displacement.
    """
    if n_warps < 1 or n_faces < 1:
        raise ValueError(f"n_warps and n_faces must be >= 1, got {n_warps} and {n_faces}")
    source = model(*exemplar_coefficients(model))[0]
    beta, psi = held_out_coefficients(model, n_faces, seed=HELD_OUT_SEED + 2, expression_std=0.0)
    faces = model(beta, psi)
    out: dict[str, list[float]] = {"copy M_T - M_S": [], "Deformation Transfer": [], "landmark field": [],
                                   "field + DT hybrid": []}
    for k in range(n_warps):
        warp = random_warp(model, k, seed)
        target = warp(source)
        hybrid = HybridTransfer(model, source, target)  # its two parts are the other two transfers
        transfers = {"copy M_T - M_S": CopyTransfer(source, target), "Deformation Transfer": hybrid.dt,
                     "landmark field": hybrid.field, "field + DT hybrid": hybrid}
        truths = [warp(x) for x in faces]
        for name, transfer in transfers.items():
            out[name].append(sum(float((transfer.transfer(x) - t).square().sum(-1).mean().sqrt()
                                       / (t - x).square().sum(-1).mean().sqrt()) for x, t in zip(faces, truths))
                             / n_faces)
    return out


def rigid_residuals(model: MorphableModel, verts: np.ndarray, truth: np.ndarray, region: str = "face") -> np.ndarray:
    """``(R, 3)`` metres: ``region``'s vertices of ``verts`` minus those of ``truth`` (both ``(N, 3)``, the model's
    topology) after the rigid motion that best aligns them (Kabsch, no scale), in ``truth``'s frame."""
    idx = model.regions[region].numpy()
    a, b = np.asarray(verts, np.float64)[idx], np.asarray(truth, np.float64)[idx]
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1.0, 1.0, d]) @ vt
    return (a - ca) @ rot + cb - b


def rigid_error_mm(model: MorphableModel, verts: np.ndarray, truth: np.ndarray, region: str = "face") -> float:
    """The RMS length (mm) of :func:`rigid_residuals`: the error of a face recovered up to where it stands,
    e.g. from a photo whose camera is estimated with it."""
    return float(1000 * np.sqrt(np.mean(np.sum(rigid_residuals(model, verts, truth, region) ** 2, axis=1))))
