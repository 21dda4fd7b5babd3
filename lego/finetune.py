"""One-shot fine-tuning: D_S -> D_T from one exemplar pair (M_S, M_T).

D_T starts as a copy of D_S. D_S and both mapping networks stay frozen, so a
latent keeps its meaning in D_T: the same ``z_e`` still opens the jaw, now on
the stylized face. Each step samples Phi_sample, draws the rig's jitter, and
descends the five losses of ``lego.losses``. Ablations of the paper's Table 1:
``style="none"`` (w/o L_style), ``style="direct"`` (L_style against
D_T(z^samp)), ``hierarchical=False`` (one canonical view).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import torch
from tqdm.auto import tqdm

from lego.checkpoints import save_dt
from lego.encoders.base import ImageEncoder, embed_renders
from lego.exemplar import Exemplar, check_exemplar_scale
from lego.losses import (
    STYLE_MODES,
    LossWeights,
    image_losses,
    style_loss,
    vert_loss,
    weigh,
)
from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork
from lego.pretrain import fit_latent
from lego.render import HierarchicalRig
from lego.utils import check_writable, config_from_dict, config_to_dict, frozen, on_device, step_generator

__all__ = [
    "TRAINABLE", "PRESETS", "ABLATIONS", "FinetuneConfig", "trainable_parameters", "compute_losses",
    "reference_latent", "finetune", "trainable_copy", "finished",
]

TRAINABLE = ("hyper", "hyper_bias", "deform")

#: ``FinetuneConfig.preset`` names and their overrides of the defaults (the ``tiny`` preset).
_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "tiny": dict(),
    # The official recipe for real CLIP on FLAME: the whole hypernetwork, the official weights.
    "paper": dict(steps=2000, samples_per_step=4, lr=5e-5, log_every=20, train="hyper",
                  weights=LossWeights.official()),
}
PRESETS = tuple(_PRESET_OVERRIDES)

#: The paper's Table 1 ablations as ``FinetuneConfig`` overrides.
ABLATIONS: dict[str, dict[str, Any]] = {
    "w/o L_style": {"style": "none"},
    "direct L_style": {"style": "direct"},
    "w/o hierarchical": {"hierarchical": False},
}


@dataclass(frozen=True)
class FinetuneConfig:
    """The paper's fine-tuning: schedule, loss weights and ablation switches. ``preset(name)``, ``name`` in
    ``PRESETS``.

    The defaults are the ``tiny`` preset (CPU, tiny encoder, about two minutes):
    only the hypernetworks' output biases train (``train="hyper_bias"``), the part of
    every generated SIREN weight that is the same for all latents, and the image
    losses weigh a tenth of the official values, L_style far less (``LossWeights.tiny``). The
    ``paper`` preset is the official recipe for CLIP on FLAME: the whole hypernetwork,
    the official weights. Fitting D_T to a geometric transfer instead (beyond the paper)
    is :mod:`lego.distill`; the named recipes of both are :mod:`lego.recipes`.
    """

    steps: int = 300
    samples_per_step: int = 2
    lr: float = 3e-5
    shape_std: float = 1.0
    expression_std: float = 1.0
    train: str = "hyper_bias"  # which part of D_T trains (TRAINABLE); the official code trains "hyper"
    style: str = "reference"  # "reference" (paper), "direct" (ablation), "none" (w/o L_style)
    hierarchical: bool = True  # False: the single canonical view of the ablation
    seed: int = 0
    log_every: int = 5
    fit_steps: int = 300  # fitting z_ref through frozen D_S, for a user's pair (no Phi_ref)
    weights: LossWeights = field(default_factory=LossWeights.tiny)

    def __post_init__(self) -> None:
        if self.style not in STYLE_MODES:
            raise ValueError(f"style must be one of {STYLE_MODES}, got {self.style!r}")
        if self.train not in TRAINABLE:
            raise ValueError(f"train must be one of {TRAINABLE}, got {self.train!r}")
        if self.steps < 1 or self.samples_per_step < 1 or not self.lr > 0 or self.fit_steps < 1:
            raise ValueError("steps, samples_per_step and fit_steps must be >= 1 and lr > 0")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> FinetuneConfig:
        if name not in _PRESET_OVERRIDES:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(_PRESET_OVERRIDES)}")
        return cls(**{**_PRESET_OVERRIDES[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FinetuneConfig:
        return config_from_dict(cls, d)


def trainable_parameters(dt: SurfaceDeformationNetwork, which: str) -> list[torch.nn.Parameter]:
    """The parameters of D_T that fine-tuning updates; everything else is frozen."""
    if which == "deform":
        return list(dt.deform.parameters())
    if not hasattr(dt.deform, "hyper"):
        raise ValueError(f"train={which!r} needs a D_S with hypernetwork conditioning; this one uses FiLM: "
                         "fine-tune its deformation network instead (--train deform, FinetuneConfig(train='deform'))")
    if which == "hyper":
        return list(dt.deform.hyper.parameters())
    # "hyper_bias": the output biases of the hypernetworks, the part of every generated SIREN
    # weight that does not depend on z, so one exemplar changes all faces alike.
    return [net[-1].bias for net in dt.deform.hyper]


def compute_losses(
    ds: SurfaceDeformationNetwork,
    dt: SurfaceDeformationNetwork,
    z_ref: torch.Tensor,
    z_samp: torch.Tensor,
    source: torch.Tensor,
    target: torch.Tensor,
    model: MorphableModel,
    rig: HierarchicalRig,
    encoder: ImageEncoder,
    weights: LossWeights = LossWeights(),
    *,
    style_mode: str = "reference",
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """One fine-tuning step's five losses, weighted, and their sum: deform, render, embed, compare.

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
        names with a ``raw_`` prefix (unweighted), all scalar tensors (see :mod:`lego.losses`).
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
    # One rasterization for every mesh, under one jitter: the differences compare meshes, not cameras.
    meshes = torch.cat([source[None], target[None], mt_ref, ms_samp, mt_samp], 0)
    emb = embed_renders(encoder, rig.render(meshes, faces, generator=generator, shared_jitter=True),
                        weights.normalize_embeddings)
    raw = {"vert": vert_loss(target[None], mt_ref, float(ds.scale)), **image_losses(emb, k)}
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
    return weigh(raw, weights)


def reference_latent(ds: SurfaceDeformationNetwork, model: MorphableModel, exemplar: Exemplar,
                     fit_steps: int = 300) -> torch.Tensor:
    """z_ref: from Phi_ref through the frozen mapping networks, or fitted through frozen D_S."""
    if exemplar.shape is not None and exemplar.expression is not None:
        with torch.no_grad():
            return ds.encode(exemplar.shape.to(ds.centre.device), exemplar.expression.to(ds.centre.device))
    return fit_latent(ds, model, exemplar.source, steps=fit_steps).z


def finetune(
    ds: SurfaceDeformationNetwork,
    exemplar: Exemplar,
    rig: HierarchicalRig,
    encoder: ImageEncoder,
    config: FinetuneConfig = FinetuneConfig(),
    *,
    model: MorphableModel,
    out: str | PathLike | None = None,
    recipe: str | None = None,
    progress: bool = True,
) -> tuple[SurfaceDeformationNetwork, dict[str, list[float]]]:
    """Fine-tune a copy of ``ds`` into the exemplar's style.

    Args:
        ds: the pretrained D_S (not modified: a test checks it stays bit-identical).
        exemplar: the pair (M_S, M_T) and, when known, Phi_ref.
        rig: a ``HierarchicalRig`` (replaced by its single view when ``config.hierarchical`` is False).
        encoder: an ``ImageEncoder``; frozen here.
        out: where to save D_T (atomic, with the D_S id it came from, the config and ``recipe``).
    Returns:
        ``(dt, history)``; history has ``step`` and every raw and weighted loss term.
    """
    if out is not None:  # fail now, not after the last step
        check_writable(out, what="D_T")
    check_exemplar_scale(model, exemplar)
    device = ds.centre.device
    model = on_device(model, device)
    if not config.hierarchical:
        rig = HierarchicalRig.single_view(model, image_size=rig.image_size)
    source, target = exemplar.source.to(device), exemplar.target.to(device)
    with frozen(ds, encoder):  # the caller gets D_S and the encoder back exactly as they were
        dt, params = trainable_copy(ds, config.train)
        z_ref = reference_latent(ds, model, exemplar, fit_steps=config.fit_steps)
        history: dict[str, list[float]] = {"step": []}
        # A fresh optimizer: never a pretraining optimizer's state or learning rate.
        optimizer = torch.optim.Adam(params, lr=config.lr)
        for step in tqdm(range(config.steps), desc=f"fine-tune D_T ({exemplar.style})", disable=not progress,
                         leave=False):
            # Per-step seeds from (seed, step): no epoch replays the same samples, and reruns repeat exactly.
            g = step_generator(config.seed, step + 1)
            beta, psi = model.sample_coefficients(config.samples_per_step, shape_std=config.shape_std,
                                                  expression_std=config.expression_std, generator=g)
            with torch.no_grad():
                z_samp = ds.encode(beta, psi)
            losses = compute_losses(ds, dt, z_ref, z_samp, source, target, model, rig, encoder, config.weights,
                                    style_mode=config.style, generator=g)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            optimizer.step()
            if step % config.log_every == 0 or step == config.steps - 1:
                history["step"].append(step)
                for name, value in losses.items():
                    history.setdefault(name, []).append(float(value.detach()))
    if out is not None:
        save_dt(out, finished(dt), ds, method="finetune", recipe=recipe, config=config.to_dict(), style=exemplar.style,
                history=history, z_ref=z_ref)
    return finished(dt), history


def trainable_copy(ds: SurfaceDeformationNetwork, train: str
                   ) -> tuple[SurfaceDeformationNetwork, list[torch.nn.Parameter]]:
    """D_T's start: a copy of ``ds`` with only the ``train`` part (``TRAINABLE``) requiring gradients,
    and that part's parameters. Call it with ``ds`` frozen (``lego.utils.frozen``)."""
    dt = copy.deepcopy(ds)
    params = trainable_parameters(dt, train)
    for p in params:
        p.requires_grad_(True)
    return dt, params


def finished(dt: SurfaceDeformationNetwork) -> SurfaceDeformationNetwork:
    """``dt`` with no parameter requiring gradients, in eval mode (in place)."""
    for p in dt.parameters():
        p.requires_grad_(False)
    return dt.eval()
