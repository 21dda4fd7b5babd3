"""Evaluation: reconstruction error of D_S on held-out faces in several topologies."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork
from lego.remesh import remesh_template
from lego.sampling import SurfaceSamples

#: The four topologies of the paper's Table 2, all lying on the template surface.
TABLE2_TOPOLOGIES = ("original", "simplified", "loop1", "loop2")

#: Seed of the held-out (beta, psi) draws; training draws use other seeds.
HELD_OUT_SEED = 20240617


@dataclass(frozen=True)
class Topology:
    """A mesh on the template surface: its vertices, faces and where each vertex sits."""

    name: str
    verts: torch.Tensor  # (V, 3) meters, on the template surface
    faces: torch.Tensor  # (F, 3)
    face_id: torch.Tensor  # (V,) template face of each vertex
    bary: torch.Tensor  # (V, 3) barycentric coordinates in that face

    def on(self, template_verts: torch.Tensor, template_faces: torch.Tensor) -> torch.Tensor:
        """This topology's vertices on a deformed template ``(B, N, 3) -> (B, V, 3)``."""
        return SurfaceSamples(self.face_id, self.bary, kind=self.name).evaluate(template_verts, template_faces)


def template_topologies(model: MorphableModel, names: tuple[str, ...] = TABLE2_TOPOLOGIES) -> dict[str, Topology]:
    """The template written in each named topology (see ``lego.remesh.remesh_template``)."""
    out = {}
    for name in names:
        v, f, fid, bary = remesh_template(model.v_template.numpy(), model.faces.numpy(), name)
        out[name] = Topology(name, torch.as_tensor(v, dtype=torch.float32), torch.as_tensor(f),
                             torch.as_tensor(fid), torch.as_tensor(bary, dtype=torch.float32))
    return out


def held_out_coefficients(model: MorphableModel, n: int = 32, seed: int = HELD_OUT_SEED,
                          expression_std: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed evaluation faces: ``(beta (n,S), psi (n,E))`` never drawn in training."""
    g = torch.Generator().manual_seed(seed)
    return model.sample_coefficients(n, expression_std=expression_std, generator=g)


@torch.no_grad()
def reconstruction_errors(net: SurfaceDeformationNetwork, model: MorphableModel, topologies: dict[str, Topology],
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
            sq[name].append((pred - topo.on(target, model.faces)).square().sum(-1).flatten())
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
    from lego.styles import apply_style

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
    from lego.styles import apply_style

    beta, psi = held_out_coefficients(model, n, seed=seed, expression_std=expression_std)
    out = {}
    for name, p in (("neutral", torch.zeros_like(psi)), ("expressive", psi)):
        truth = apply_style(style, model, model(beta, p))
        out[name] = (net.deform_template(model, net.encode(beta, p)) - truth).norm(dim=-1)
    return out


def random_warp(model: MorphableModel, k: int, seed: int = 1000) -> Callable[[torch.Tensor], torch.Tensor]:
    """Warp ``k`` of ``random_warp_errors``: ``lego.styles.random_style_warp`` with generator seed
    ``seed + k``, the same draws for every face, as a function ``(N, 3) -> (N, 3)`` meters."""
    from lego.styles import random_style_warp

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
    from lego.exemplar import exemplar_coefficients
    from lego.priors import HybridTransfer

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
        transfers = {"copy M_T - M_S": lambda x: x + (target - source), "Deformation Transfer": hybrid.dt.transfer,
                     "landmark field": lambda x: x + hybrid.field.displacement(x), "field + DT hybrid": hybrid.transfer}
        truths = [warp(x) for x in faces]
        for name, transfer in transfers.items():
            out[name].append(sum(float((transfer(x) - t).square().sum(-1).mean().sqrt()
                                       / (t - x).square().sum(-1).mean().sqrt()) for x, t in zip(faces, truths))
                             / n_faces)
    return out


def __getattr__(name: str):
    # PEP 562: ExemplarOffset moved to lego.baselines (with Deformation Transfer); resolved on
    # first use so importing lego.metrics does not pull in scipy.sparse.
    if name == "ExemplarOffset":
        from lego.baselines import ExemplarOffset

        return ExemplarOffset
    raise AttributeError(f"module 'lego.metrics' has no attribute {name!r}")


# =====================================================================================================
# Image encoders: how well an encoder separates what it should (separation_report).
# Moved here from lego.encoders (which still re-exports it); its imports are local to this section.
# =====================================================================================================

from typing import TYPE_CHECKING, Sequence  # noqa: E402

from lego.styles import WarpConfig  # noqa: E402  (the default warp of the report's signature)

if TYPE_CHECKING:
    from lego.encoders.base import ImageEncoder


@torch.no_grad()
def separation_report(encoder: "ImageEncoder", model: MorphableModel, rig, *, identities: int = 8,
                      seed: int = 12345, warp: WarpConfig = WarpConfig(),
                      styles: Sequence[str] = ()) -> dict[str, float]:
    """Mean cosine similarities, per rig view, of renders that should be close or far.

    Renders ``identities`` fresh faces (seeded away from training), one random
    warp of each, and optionally named styles of ``lego.styles``, each under two
    rig jitters (``rig.render(verts, faces, generator=) -> (B, V, H, W, 3)``), and
    averages over views:

    * ``same_mesh``: the same mesh under the two jitters (should be high),
    * ``other_identity``: two different faces, same jitter (should be lower),
    * ``warp_vs_own``: a warped face against its own unwarped face, same jitter,
    * ``style_vs_own``: likewise for the named styles (if any),
    * ``retrieval``: how often a render's nearest neighbour among all renders of
      its view (other jitter included) is the same mesh's other jitter,
    * ``retrieval_all_views``: the same with each mesh's views concatenated.
    """
    from lego.encoders.train import (  # lazy: metrics stays light
        render_pairs,
        sample_meshes,
        view_info_nce,
    )
    from lego.styles import apply_style

    normalize = torch.nn.functional.normalize
    g = torch.Generator().manual_seed(seed)
    verts, _ = sample_meshes(model, identities, 1, g, warp=warp)  # [id, id-warped] pairs
    base = verts[0::2]
    named = [apply_style(s, model, base) for s in styles]
    allv = torch.cat([verts, *named], 0)
    imgs = render_pairs(rig, allv, model.faces, torch.Generator().manual_seed(seed + 1),
                        torch.Generator().manual_seed(seed + 2))  # (M, 2, V, H, W, 3)
    m, r, v = imgs.shape[:3]
    flat = imgs.reshape(-1, *imgs.shape[3:])
    emb = torch.cat([encoder.encode(flat[i:i + 200]).float() for i in range(0, len(flat), 200)])
    emb = normalize(emb.reshape(m, r, v, -1), dim=-1)
    same = (emb[:, 0] * emb[:, 1]).sum(-1).mean()
    base_idx = torch.arange(0, 2 * identities, 2)
    e0 = emb[base_idx, 0]  # (I, V, D) unwarped faces, jitter 0
    cos = torch.einsum("ivd,jvd->vij", e0, e0)
    off = ~torch.eye(identities, dtype=torch.bool)
    other = cos[:, off].mean()
    warp_own = (emb[base_idx + 1, 0] * e0).sum(-1).mean()
    out = {"same_mesh": float(same), "other_identity": float(other), "warp_vs_own": float(warp_own)}
    if named:
        es = emb[2 * identities:, 0].reshape(len(named), identities, v, -1)
        out["style_vs_own"] = float((es * e0[None]).sum(-1).mean())
    _, acc = view_info_nce(emb, 1.0)
    out["retrieval"] = float(acc)
    # A local warp can be invisible from some views (an ear bump in the mouth close-up), so
    # per-view retrieval has a ceiling below 1; the losses sum over views, and so does this.
    _, acc_all = view_info_nce(normalize(emb.reshape(m, r, 1, -1), dim=-1), 1.0)
    out["retrieval_all_views"] = float(acc_all)
    return out


# ===================================== end of separation_report =====================================


# =====================================================================================================
# Image scores of the paper's Table 1: CLIP-SP (style preservation) and CLIP-IP (identity preservation).
# =====================================================================================================


def _view_cosines(emb_a: torch.Tensor, emb_b: torch.Tensor) -> torch.Tensor:
    """``(B, V, D), (B|1, V, D) -> (B,)``: cosine of the two embeddings per view, mean over views."""
    normalize = torch.nn.functional.normalize
    return (normalize(emb_a.float(), dim=-1) * normalize(emb_b.float(), dim=-1)).sum(-1).mean(-1)


@torch.no_grad()
def clip_scores(encoder: "ImageEncoder", rig, faces: torch.Tensor, stylized: torch.Tensor,
                exemplar_target: torch.Tensor, inputs: torch.Tensor, *, chunk: int = 8) -> dict[str, torch.Tensor]:
    """CLIP-SP and CLIP-IP as LeGO's Table 1 defines them, for any ``ImageEncoder``.

    Every mesh is rendered from the rig's canonical (unjittered) views and embedded:

    * ``clip_sp``: cosine of a stylized face's embedding and the exemplar M_T's
      (does the output look like the style?),
    * ``clip_ip``: cosine of a stylized face's embedding and its own input face's
      (is it still that person?).

    Both are the mean over the rig's views. With the tiny encoder they are the course's
    stand-in; with a real CLIP (``lego.encoders.OpenCLIPEncoder``) the paper's numbers.

    Args:
        encoder: ``encode((B, H, W, 3)) -> (B, D)``.
        rig: ``HierarchicalRig`` (``render(verts, faces, generator=None)`` gives the canonical views).
        faces: ``(F, 3)`` triangles shared by every mesh.
        stylized: ``(B, N, 3)`` stylized faces, meters.
        exemplar_target: ``(N, 3)`` M_T, meters.
        inputs: ``(B, N, 3)`` the faces that were stylized, meters.
    Returns:
        ``{"clip_sp": (B,), "clip_ip": (B,)}`` cosines in [-1, 1].
    Raises:
        ValueError: meshes of different shapes.
    """
    if stylized.ndim != 3 or inputs.shape != stylized.shape or exemplar_target.shape != stylized.shape[1:]:
        raise ValueError(f"stylized and inputs must be (B, N, 3) and exemplar_target (N, 3) of one topology, got "
                         f"{tuple(stylized.shape)}, {tuple(inputs.shape)}, {tuple(exemplar_target.shape)}")
    from lego.finetune import embed_renders

    def embed(verts: torch.Tensor) -> torch.Tensor:
        return torch.cat([embed_renders(encoder, rig.render(verts[i:i + chunk], faces))
                          for i in range(0, len(verts), chunk)])

    e_styl, e_in, e_t = embed(stylized), embed(inputs), embed(exemplar_target[None])
    return {"clip_sp": _view_cosines(e_styl, e_t), "clip_ip": _view_cosines(e_styl, e_in)}


@torch.no_grad()
def stylization_scores(net: SurfaceDeformationNetwork, model: MorphableModel, exemplar, encoder: "ImageEncoder",
                       rig, *, n: int = 10, seed: int = HELD_OUT_SEED + 1) -> dict[str, float]:
    """Mean CLIP-SP, CLIP-IP and their mean over the ``n`` neutral held-out faces of
    :func:`stylization_errors` (the same identities), for a stylizing network.

    Needs no ground truth: it is what the paper reports and what a user's own pair allows.
    """
    beta, psi = held_out_coefficients(model, n, seed=seed)  # the draws stylization_errors makes
    zero = torch.zeros_like(psi)
    faces_in = model(beta, zero)
    stylized = net.deform_template(model, net.encode(beta, zero))
    s = clip_scores(encoder, rig, model.faces, stylized, exemplar.target.to(stylized), faces_in)
    sp, ip = float(s["clip_sp"].mean()), float(s["clip_ip"].mean())
    return {"clip_sp": sp, "clip_ip": ip, "clip_mean": (sp + ip) / 2}
