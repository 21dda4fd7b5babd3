"""The five losses of LeGO's one-shot fine-tuning, and their weights, as pure functions.

Every loss here is a function of vertices or embeddings only; rendering and
encoding happen in the fine-tuning step (:func:`lego.finetune.compute_losses`).

Notation: ``M_S``, ``M_T`` the exemplar pair (identity and
its stylized version, template topology); ``z_ref`` the exemplar's latent;
``z_samp = [z_s^samp; z_e^samp]`` sampled latents; ``R`` the hierarchical rig's
renders and ``E`` the image encoder, both summed over the rig's views:

    L_vert   = || M_T - D_T(z_ref) ||^2
    L_CLIP   = || E(R(M_T)) - E(R(D_T(z_ref))) ||^2
    L_in     = || (E(R(M_S^samp)) - E(R(M_S))) - (E(R(M_T^samp)) - E(R(M_T))) ||^2
    L_across = || (E(R(M_T)) - E(R(M_S))) - (E(R(M_T^samp)) - E(R(M_S^samp))) ||^2
    L_style  = mean_f 1 - cos(n_f(M_T), n_f(D_T([z_s^samp; z_e^ref])))

with ``M_S^samp = D_S(z_samp)`` and ``M_T^samp = D_T(z_samp)``.

Units and normalization: ``L_vert`` is the mean squared vertex distance in
D's normalized frame (meters / ``net.scale``), so its weight does not depend
on the head's size. Embeddings are L2-normalized before any difference is
taken (``LossWeights.normalize_embeddings``): CLIP's embedding norm carries
no meaning, and on the unit sphere the image losses are bounded (each term
at most 4 per view for ``L_CLIP``), which keeps one set of weights usable for
the tiny encoder and for CLIP. ``L_style`` is averaged over faces, as the official
code does (``oneshot_train.py``: ``(1 - cos) * 0.004``, then ``.mean()`` over the faces),
so it does not scale with the mesh's resolution; the paper writes it as a sum over
faces, ``F`` times the mean (``FLAME_FACES`` on FLAME).
The official weights, ``LossWeights.official()``, are the official code's numbers as
it uses them.

Note: in this squared-L2 form ``L_in`` and ``L_across`` are the same number,
both are ``|| E(M_S^samp) - E(M_T^samp) - E(M_S) + E(M_T) ||^2``. They differ
only under a direction (cosine) distance, as in StyleGAN-NADA-like losses.
Both are kept, as written, with their own weights; their weights simply add.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from torch import Tensor

from lego.mesh import face_normals

__all__ = [
    "STYLE_MODES", "FLAME_FACES", "LossWeights", "vert_loss", "clip_loss", "within_loss", "across_loss",
    "style_loss", "image_losses", "weigh",
]

STYLE_MODES = ("reference", "direct", "none")

#: FLAME's face count: the paper's L_style is a sum over these faces, the official code's (and ours) a mean.
FLAME_FACES = 9976


@dataclass(frozen=True)
class LossWeights:
    """Weights of the five losses; the defaults (``official()``) are the official code's
    values (``configs/fine-tuning.yml``: lrecon 80, l1 0.002, l2 and l3 0.006, lreg 0.004), the
    starting point for CLIP-scale embeddings (retune them for the tiny encoder).

    ``style`` weighs the *mean* over faces, as in the official code. (Until December 2026 this
    course read the official 0.004 as the weight of a sum over FLAME's 9,976 faces and used
    ``0.004 * FLAME_FACES``, about 39.9, here: 10^4 times the official pull.)
    """

    vert: float = 80.0
    clip: float = 0.002
    within: float = 0.006
    across: float = 0.006
    style: float = 0.004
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
        - ``style`` 0.0004 on the mean, also a tenth of the official weight: the normals of one
          exemplar identity are the wrong target for other identities; with L_vert alone, weights
          up to 0.004 (the official one) change nothing measurable, 0.04 adds 0.04 and 0.4 adds 0.29
          to the error.
        """
        return cls(vert=80.0, clip=0.0002, within=0.0006, across=0.0006, style=0.0004)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _sq(x: Tensor) -> Tensor:
    """Squared L2 norm over the embedding, summed over views, mean over the batch."""
    return x.square().sum(-1).sum(-1).mean()


def vert_loss(target: Tensor, pred: Tensor, scale: float) -> Tensor:
    """``L_vert``: mean squared vertex distance between an ``(N, 3)`` or ``(B, N, 3)`` target and a
    ``(B, N, 3)`` prediction, in the network's normalized frame (meters / ``scale``)."""
    return ((target - pred) / scale).square().sum(-1).mean()


def clip_loss(e_t: Tensor, e_tref: Tensor) -> Tensor:
    """``L_CLIP`` from embeddings ``(1, V, D)`` of M_T and of D_T(z_ref)."""
    return _sq(e_t - e_tref)


def within_loss(e_s: Tensor, e_t: Tensor, e_ssamp: Tensor, e_tsamp: Tensor) -> Tensor:
    """``L_in``: the change from the exemplar to a sample is the same with and without the style.

    ``e_s, e_t (1, V, D)`` embed M_S, M_T; ``e_ssamp, e_tsamp (K, V, D)`` embed D_S(z_samp), D_T(z_samp).
    """
    return _sq((e_ssamp - e_s) - (e_tsamp - e_t))


def across_loss(e_s: Tensor, e_t: Tensor, e_ssamp: Tensor, e_tsamp: Tensor) -> Tensor:
    """``L_across``: the style's direction is the same for the exemplar and for a sample (shapes as in
    :func:`within_loss`)."""
    return _sq((e_t - e_s) - (e_tsamp - e_ssamp))


def style_loss(target: Tensor, pred: Tensor, faces: Tensor) -> Tensor:
    """``mean_f 1 - cos(n_f(target), n_f(pred))`` for ``(N,3)|(B,N,3)`` meshes of one topology."""
    nt, npred = face_normals(target, faces), face_normals(pred, faces)
    return (1.0 - (nt * npred).sum(-1)).mean()


def image_losses(embeddings: Tensor, k: int) -> dict[str, Tensor]:
    """The three image losses from the embeddings of one step's renders.

    Args:
        embeddings: ``(3 + 2k, V, D)`` in the order [M_S, M_T, D_T(z_ref), k x D_S(z_samp), k x D_T(z_samp)].
        k: the number of sampled latents.
    """
    if embeddings.ndim != 3 or embeddings.shape[0] != 3 + 2 * k:
        raise ValueError(f"embeddings must be (3 + 2k, V, D) = ({3 + 2 * k}, V, D), got {tuple(embeddings.shape)}")
    e_s, e_t, e_tref = embeddings[0:1], embeddings[1:2], embeddings[2:3]
    e_ssamp, e_tsamp = embeddings[3:3 + k], embeddings[3 + k:3 + 2 * k]
    return {"clip": clip_loss(e_t, e_tref), "within": within_loss(e_s, e_t, e_ssamp, e_tsamp),
            "across": across_loss(e_s, e_t, e_ssamp, e_tsamp)}


def weigh(raw: dict[str, Tensor], weights: LossWeights) -> dict[str, Tensor]:
    """Weighted terms, their ``total``, and the unweighted ones with a ``raw_`` prefix."""
    w = {"vert": weights.vert, "clip": weights.clip, "within": weights.within, "across": weights.across,
         "style": weights.style}
    out = {name: w[name] * value for name, value in raw.items()}
    out["total"] = sum(out.values())
    out.update({f"raw_{name}": value for name, value in raw.items()})
    return out
