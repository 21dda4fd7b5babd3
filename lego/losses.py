"""The five losses of LeGO's one-shot fine-tuning, and their weights.

Notation (DESIGN.md point 6): ``M_S``, ``M_T`` the exemplar pair (identity and
its stylized version, template topology); ``z_ref`` the exemplar's latent;
``z_samp = [z_s^samp; z_e^samp]`` sampled latents; ``R`` the hierarchical rig's
renders and ``E`` the image encoder, both summed over the rig's views:

    L_vert   = || M_T - D_T(z_ref) ||^2
    L_CLIP   = || E(R(M_T)) - E(R(D_T(z_ref))) ||^2
    L_in     = || (E(R(M_S^samp)) - E(R(M_S))) - (E(R(M_T^samp)) - E(R(M_T))) ||^2
    L_across = || (E(R(M_T)) - E(R(M_S))) - (E(R(M_T^samp)) - E(R(M_S^samp))) ||^2
    L_style  = sum_f 1 - cos(n_f(M_T), n_f(D_T([z_s^samp; z_e^ref])))

with ``M_S^samp = D_S(z_samp)`` and ``M_T^samp = D_T(z_samp)``.

Units and normalization: ``L_vert`` is the mean squared vertex distance in
D's normalized frame (meters / ``net.scale``), so its weight does not depend
on the head's size. Embeddings are L2-normalized before any difference is
taken (``LossWeights.normalize_embeddings``): CLIP's embedding norm carries
no meaning, and on the unit sphere the image losses are bounded (each term
at most 4 per view for ``L_CLIP``), which keeps one set of weights usable for
the tiny encoder and for CLIP. ``L_style`` is averaged over faces rather
than summed so that it does not scale with the mesh's resolution; the paper's
sum is ``F`` times it, and ``LossWeights.official()`` scales the official weight
by FLAME's face count accordingly.

Note: in this squared-L2 form ``L_in`` and ``L_across`` are the same number,
both are ``|| E(M_S^samp) - E(M_T^samp) - E(M_S) + E(M_T) ||^2``. They differ
only under a direction (cosine) distance, as in StyleGAN-NADA-like losses.
Both are kept, as written, with their own weights; their weights simply add.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor

from lego.mesh import face_normals
from lego.nets import SurfaceDeformationNetwork

STYLE_MODES = ("reference", "direct", "none")

#: FLAME's face count: the official L_style is a sum over these faces, ours a mean.
FLAME_FACES = 9976


@dataclass(frozen=True)
class LossWeights:
    """Weights of the five losses; the defaults (``official()``) are the official code's
    values, the starting point for CLIP-scale embeddings (retune them for the tiny encoder).

    ``style`` weighs the *mean* over faces; the official 0.004 weighs a sum over FLAME's
    9,976 faces, so the same pull on FLAME is ``0.004 * FLAME_FACES`` here (about 39.9).
    """

    vert: float = 80.0
    clip: float = 0.002
    within: float = 0.006
    across: float = 0.006
    style: float = 0.004 * FLAME_FACES
    normalize_embeddings: bool = True

    @classmethod
    def official(cls) -> "LossWeights":
        return cls()

    @classmethod
    def tiny(cls) -> "LossWeights":
        """The course's weights for the tiny encoder on the tiny head, chosen by measuring the
        ground-truth error of unseen faces (goblin, 300 steps, ``hyper_bias``, lr 3e-5):

        - image terms at a tenth of the official values: with the official ones the image
          losses pull D_T(z_samp) toward renders the tiny CNN scores like the style but that
          are not the style, and the error rises (0.41 -> 0.44 of the style displacement);
        - ``style`` 0.0004 on the mean: the normals of one exemplar identity are the wrong
          target for other identities; with L_vert alone, weights up to 0.004 change nothing
          measurable, 0.04 adds 0.04 and 0.4 adds 0.29 to the error.
        """
        return cls(vert=80.0, clip=0.0002, within=0.0006, across=0.0006, style=0.0004)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _embed(encoder, images: Tensor, normalize: bool) -> Tensor:
    """``(B, V, H, W, 3) -> (B, V, D)``: one encoder call for all renders."""
    b, v = images.shape[:2]
    e = encoder.encode(images.reshape(b * v, *images.shape[2:])).reshape(b, v, -1)
    return torch.nn.functional.normalize(e, dim=-1) if normalize else e


def _sq(x: Tensor) -> Tensor:
    """Squared L2 norm over the embedding, summed over views, mean over the batch."""
    return x.square().sum(-1).sum(-1).mean()


def style_loss(target: Tensor, pred: Tensor, faces: Tensor) -> Tensor:
    """``mean_f 1 - cos(n_f(target), n_f(pred))`` for ``(N,3)|(B,N,3)`` meshes of one topology."""
    nt, npred = face_normals(target, faces), face_normals(pred, faces)
    return (1.0 - (nt * npred).sum(-1)).mean()


def compute_losses(
    ds: SurfaceDeformationNetwork,
    dt: SurfaceDeformationNetwork,
    z_ref: Tensor,
    z_samp: Tensor,
    source: Tensor,
    target: Tensor,
    model,
    rig,
    encoder,
    weights: LossWeights = LossWeights(),
    *,
    style_mode: str = "reference",
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """All five losses, weighted, and their sum.

    Args:
        ds, dt: the frozen source network D_S and the network being fine-tuned D_T.
        z_ref: ``(1, Z)`` the exemplar's latent.
        z_samp: ``(K, Z)`` sampled latents.
        source, target: ``(N, 3)`` the exemplar pair M_S, M_T in template topology, meters.
        model: the MorphableModel (template vertices and faces).
        rig: renders ``(B, N, 3)`` meshes to ``(B, V, H, W, 3)`` (``rig.render(verts, faces, generator=,
            shared_jitter=True)``: every mesh of a step is seen from the same jittered views).
        encoder: ``encode((B, H, W, 3)) -> (B, D)``.
        style_mode: ``"reference"`` (the paper: D_T([z_s^samp; z_e^ref])), ``"direct"``
            (the ablation: D_T(z_samp)) or ``"none"`` (w/o L_style).
        generator: the rig's jitter for this step (all meshes share the same views).
    Returns:
        ``{"vert", "clip", "within", "across", "style", "total"}`` (weighted terms) and the same
        names with a ``raw_`` prefix (unweighted), all scalar tensors.
    """
    if style_mode not in STYLE_MODES:
        raise ValueError(f"style_mode must be one of {STYLE_MODES}, got {style_mode!r}")
    if z_ref.ndim != 2 or z_ref.shape[0] != 1:
        raise ValueError(f"z_ref must be (1, Z), got {tuple(z_ref.shape)}")
    faces = model.faces
    if source.shape != model.v_template.shape or target.shape != model.v_template.shape:
        raise ValueError(f"exemplar meshes must be in template topology {tuple(model.v_template.shape)}")
    k = z_samp.shape[0]
    with torch.no_grad():
        ms_samp = ds.deform_template(model, z_samp)  # (K, N, 3), frozen
    mt_ref = dt.deform_template(model, z_ref)  # (1, N, 3)
    mt_samp = dt.deform_template(model, z_samp)  # (K, N, 3)

    # One rasterization for every mesh: [M_S, M_T, D_T(z_ref), M_S^samp, M_T^samp].
    meshes = torch.cat([source[None], target[None], mt_ref, ms_samp, mt_samp], 0)
    # One jitter for all of them: the differences compare meshes, not cameras.
    emb = _embed(encoder, rig.render(meshes, faces, generator=generator, shared_jitter=True),
                 weights.normalize_embeddings)
    e_s, e_t, e_tref = emb[0:1], emb[1:2], emb[2:3]
    e_ssamp, e_tsamp = emb[3:3 + k], emb[3 + k:3 + 2 * k]

    scale = float(ds.scale)
    raw = {
        "vert": ((target[None] - mt_ref) / scale).square().sum(-1).mean(),
        "clip": _sq(e_t - e_tref),
        "within": _sq((e_ssamp - e_s) - (e_tsamp - e_t)),
        "across": _sq((e_t - e_s) - (e_tsamp - e_ssamp)),
    }
    if style_mode == "none":
        raw["style"] = torch.zeros((), device=target.device)
    else:
        if style_mode == "reference":
            z_s, _ = dt.split(z_samp)
            _, z_e_ref = dt.split(z_ref)
            styled = dt.deform_template(model, torch.cat([z_s, z_e_ref.expand(k, -1)], -1))
        else:
            styled = mt_samp
        raw["style"] = style_loss(target.expand(k, -1, -1), styled, faces)
    w = {"vert": weights.vert, "clip": weights.clip, "within": weights.within, "across": weights.across,
         "style": weights.style}
    out = {name: w[name] * value for name, value in raw.items()}
    out["total"] = sum(out.values())
    out.update({f"raw_{name}": value for name, value in raw.items()})
    return out
