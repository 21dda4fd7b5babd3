"""Scores on encoder embeddings of renders: the paper's CLIP-SP and CLIP-IP (Table 1), and how well an
image encoder separates what it should (``separation_report``).

Every score takes any :class:`~lego.encoders.base.ImageEncoder`: the tiny one is the course's
stand-in, a real CLIP (``lego.encoders.OpenCLIPEncoder``) gives the paper's numbers.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from lego.encoders.base import ImageEncoder, embed_renders
from lego.encoders.train import render_pairs, sample_meshes, view_info_nce
from lego.exemplar import Exemplar
from lego.metrics import HELD_OUT_SEED, held_out_coefficients
from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork
from lego.render import HierarchicalRig
from lego.styles import WarpConfig, apply_style

__all__ = ["clip_scores", "stylization_scores", "separation_report"]


@torch.no_grad()
def separation_report(encoder: ImageEncoder, model: MorphableModel, rig: HierarchicalRig, *, identities: int = 8,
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


def _view_cosines(emb_a: torch.Tensor, emb_b: torch.Tensor) -> torch.Tensor:
    """``(B, V, D), (B|1, V, D) -> (B,)``: cosine of the two embeddings per view, mean over views."""
    normalize = torch.nn.functional.normalize
    return (normalize(emb_a.float(), dim=-1) * normalize(emb_b.float(), dim=-1)).sum(-1).mean(-1)


@torch.no_grad()
def clip_scores(encoder: ImageEncoder, rig: HierarchicalRig, faces: torch.Tensor, stylized: torch.Tensor,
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
    def embed(verts: torch.Tensor) -> torch.Tensor:
        return torch.cat([embed_renders(encoder, rig.render(verts[i:i + chunk], faces))
                          for i in range(0, len(verts), chunk)])

    e_styl, e_in, e_t = embed(stylized), embed(inputs), embed(exemplar_target[None])
    return {"clip_sp": _view_cosines(e_styl, e_t), "clip_ip": _view_cosines(e_styl, e_in)}


@torch.no_grad()
def stylization_scores(net: SurfaceDeformationNetwork, model: MorphableModel, exemplar: Exemplar,
                       encoder: ImageEncoder, rig: HierarchicalRig, *, n: int = 10, seed: int = HELD_OUT_SEED + 1) -> dict[str, float]:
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
