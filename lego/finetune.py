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
import time
from dataclasses import asdict, dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any, Callable

import torch
from tqdm.auto import tqdm

from lego.checkpoints import load_network, read_checkpoint, save_checkpoint, weights_id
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
from lego.utils import (
    check_new_output,
    check_writable,
    data_dir,
    frozen,
    on_device,
    resolve_device,
    seed_everything,
    step_generator,
    warmup_cosine_lr,
)

TRAINABLE = ("hyper", "hyper_bias", "hyper_last", "deform")
INITS = ("ds", "copy", "field", "hybrid")
#: Which faces a warm start transfers: D_S's reconstruction D_S(z), or the morphable model's own face.
INIT_FACES = ("ds", "model")

#: ``FinetuneConfig.preset`` names and their overrides of the defaults (the ``tiny`` preset).
_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "tiny": dict(),
    # The official recipe for real CLIP on FLAME: the whole hypernetwork, the official weights.
    "paper": dict(steps=2000, samples_per_step=4, lr=5e-5, log_every=20, train="hyper",
                  weights=LossWeights.official()),
    # Beyond the paper: the copied offset as a network, no image losses (measured in FinetuneConfig).
    "copy": dict(init="copy", init_steps=1500, init_lr=1e-4, samples_per_step=4, train="hyper", steps=0),
    # Beyond the paper: the same fit to the landmark field's transfer (lego.priors.LandmarkField).
    "field": dict(init="field", init_steps=1500, init_lr=1e-4, samples_per_step=4, train="hyper", steps=0),
    # Beyond the paper: the same fit to the field blended with Deformation Transfer (lego.priors.HybridTransfer).
    "hybrid": dict(init="hybrid", init_steps=1500, init_lr=1e-4, samples_per_step=4, train="hyper", steps=0),
}
PRESETS = tuple(_PRESET_OVERRIDES)
#: The presets whose D_T ships for every named style (``data/synthetic/styles/dt_STYLE_PRESET.pt``);
#: ``auto`` is ``lego finetune --preset auto``'s choice of preset and field settings.
SHIPPED_PRESETS = ("auto", "copy", "field", "hybrid", "tiny")

#: What ``lego finetune --preset auto`` adds to the preset it chooses (beyond the paper): a longer
#: warm start, on a pool of the morphable model's faces transferred once (``FinetuneConfig.init_pool``).
AUTO_WARM_START: dict[str, Any] = dict(init_steps=6000, samples_per_step=8, init_lr=3e-4, init_pool=3000,
                                       init_faces="model")

#: The paper's Table 1 ablations as ``FinetuneConfig`` overrides.
ABLATIONS: dict[str, dict[str, Any]] = {
    "w/o L_style": {"style": "none"},
    "direct L_style": {"style": "direct"},
    "w/o hierarchical": {"hierarchical": False},
}


@dataclass(frozen=True)
class FinetuneConfig:
    """Fine-tuning schedule, loss weights and ablation switches. ``preset(name)``, ``name`` in ``PRESETS``.

    The defaults are the ``tiny`` preset (CPU, tiny encoder, about two minutes):
    only the hypernetworks' output biases train (``train="hyper_bias"``), the part of
    every generated SIREN weight that is the same for all latents, and the image
    losses weigh a tenth of the official values, L_style far less (``LossWeights.tiny``). The
    ``paper`` preset is the official recipe for CLIP on FLAME: the whole hypernetwork,
    the official weights.

    The ``copy`` preset (beyond the paper) has no
    image losses: the whole hypernetwork is fitted so that D_T(z_ref) is M_T and every
    sampled face carries the exemplar's displacement, D_T(z) = D_S(z) + (M_T - M_S)
    (``warm_start_from_offset``, 1,500 steps of 4 faces, about 100 s on one core). That is
    where the paper's L_in and L_across reach zero when the embedding is the vertices
    themselves. Over the shipped styles it leaves 0.20 of the style's displacement, at most
    0.007 behind the copy baseline on any style, where the ``tiny`` preset, whose tiny-encoder
    losses pull the other faces off, leaves 0.30 (``benchmarks/table1.py``). It does not beat
    the copy.

    The ``field`` preset (beyond the paper) is the same fit to another transfer: the
    exemplar's displacement as a field anchored to each face's landmarks
    (``lego.priors.LandmarkField``), a prior that beats the copy on the shipped styles
    and loses to it on random surface-riding warps (``benchmarks/baselines.py --random-warps``).

    The ``hybrid`` preset (beyond the paper) fits D_T the same way to
    ``lego.priors.HybridTransfer``: the field where its Gaussians fit the exemplar's
    displacement, Deformation Transfer where the field would only copy (the alien's
    cranium). Deformation Transfer solves a sparse system per sampled face, so its warm
    start takes about 150-190 s on one core. It leaves 0.16 / 0.19 of the style (neutral /
    with expressions) and beats the copy and Deformation Transfer on all five shipped
    styles, the alien narrowly (``benchmarks/table1.py``).

    ``lego finetune --preset auto`` (beyond the paper, and beyond one shot) lets validation
    pairs, the same style on other identities, choose between the ``copy`` and the ``hybrid``
    preset and the hybrid's field settings (``field_ridge``, ``field_width``, ``field_grid``,
    ``field_grid_points``; ``lego.priors.choose_prior``), then fits longer than either preset
    (``AUTO_WARM_START``): 6,000 steps of 8 faces drawn from 3,000 of the morphable model's
    own faces, each transferred once (``init_pool``, ``init_faces="model"``), so that D_T
    learns the stylized true face and makes up for part of D_S's own error. About 6 minutes
    a style on one core with the 3x3x3 field; with the finer 5x5x5 field that four of the five
    shipped styles chose, 7.5 minutes (the ogre: 430 s on one core of a quiet machine). Its
    D_T, ``dt_STYLE_auto.pt``, is what ``lego stylize`` loads: at the settings three validation
    pairs of each shipped style chose, it leaves 0.121 / 0.144 of the style and beats the copy
    and Deformation Transfer on all five shipped styles (``benchmarks/table1.py``).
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
    # Beyond the paper: "copy" first fits D_T(z) to D_S(z) + (M_T - M_S) on sampled faces
    # (warm_start_from_offset), so the losses start from the exemplar's displacement on every
    # face instead of from no style at all; "field" fits it to the landmark field's transfer
    # (lego.priors.LandmarkField), "hybrid" to lego.priors.HybridTransfer's. "ds" is the
    # paper's start, D_T = D_S.
    init: str = "ds"
    init_steps: int = 400
    init_lr: float = 1e-4
    # The landmark field's settings (lego.priors.LandmarkField: ridge, Gaussian width, how far
    # and how finely its centres surround each landmark) for init="field" and "hybrid"; lego
    # finetune --preset auto sets them to what its validation pairs choose.
    field_ridge: float = 1e-2
    field_width: float = 0.3
    field_grid: float = 0.5
    field_grid_points: int = 3
    # The warm start's faces: "ds" transfers D_S(z) (the paper's sampled faces); "model" transfers
    # the morphable model's face of the same coefficients, so D_T also makes up for D_S's own
    # reconstruction error where it can. init_pool = 0 draws fresh faces every step and
    # transfers them there; P > 0 draws and transfers P faces once (Deformation Transfer's
    # solves are the warm start's cost) and every step draws its batch from them.
    init_faces: str = "ds"
    init_pool: int = 0

    def __post_init__(self) -> None:
        if self.style not in STYLE_MODES:
            raise ValueError(f"style must be one of {STYLE_MODES}, got {self.style!r}")
        if self.train not in TRAINABLE:
            raise ValueError(f"train must be one of {TRAINABLE}, got {self.train!r}")
        if self.steps < 0 or self.samples_per_step < 1 or not self.lr > 0 or self.fit_steps < 1:
            raise ValueError("steps must be >= 0, samples_per_step and fit_steps >= 1 and lr > 0")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        if self.init != "ds" and (self.init_steps < 1 or not self.init_lr > 0):
            raise ValueError(f"init={self.init!r} needs init_steps >= 1 and init_lr > 0")
        if self.init_faces not in INIT_FACES:
            raise ValueError(f"init_faces must be one of {INIT_FACES}, got {self.init_faces!r}")
        if not (isinstance(self.init_pool, int) and self.init_pool >= 0):
            raise ValueError(f"init_pool must be an integer >= 0 (0: fresh faces every step), got {self.init_pool!r}")
        if not (self.field_ridge > 0 and self.field_width > 0 and self.field_grid >= 0):
            raise ValueError(f"field_ridge and field_width must be > 0 and field_grid >= 0, got {self.field_ridge}, "
                             f"{self.field_width}, {self.field_grid}")
        points = self.field_grid_points
        if isinstance(points, bool) or not isinstance(points, int) or points < 1 or points % 2 == 0:
            raise ValueError(f"field_grid_points must be an odd integer >= 1, got {points!r}")
        if self.init == "ds" and self.steps < 1:
            raise ValueError("steps must be >= 1 (only a warm start, init='copy' or 'field', may skip the losses' steps)")

    @property
    def field_settings(self) -> dict[str, Any]:
        """The keyword arguments of ``lego.priors.LandmarkField`` (and ``HybridTransfer``) this config names."""
        return dict(ridge=self.field_ridge, width=self.field_width, grid=self.field_grid,
                    grid_points=self.field_grid_points)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "FinetuneConfig":
        if name not in _PRESET_OVERRIDES:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(_PRESET_OVERRIDES)}")
        return cls(**{**_PRESET_OVERRIDES[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["weights"] = self.weights.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FinetuneConfig":
        d = dict(d)
        d["weights"] = LossWeights(**d.get("weights", {}))
        return cls(**d)


def trainable_parameters(dt: SurfaceDeformationNetwork, which: str) -> list[torch.nn.Parameter]:
    """The parameters of D_T that fine-tuning updates; everything else is frozen."""
    if which == "deform":
        return list(dt.deform.parameters())
    if not hasattr(dt.deform, "hyper"):
        raise ValueError(f"train={which!r} needs a D_S with hypernetwork conditioning; this one uses FiLM: "
                         "fine-tune its deformation network instead (--train deform, FinetuneConfig(train='deform'))")
    if which == "hyper":
        return list(dt.deform.hyper.parameters())
    if which == "hyper_bias":
        # The output biases of the hypernetworks: the part of every generated SIREN weight
        # that does not depend on z, so one exemplar changes all faces alike.
        return [net[-1].bias for net in dt.deform.hyper]
    return [p for net in dt.deform.hyper for p in net[-1].parameters()]  # "hyper_last"


def embed_renders(encoder, images: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """``(B, V, H, W, 3) -> (B, V, D)``: one encoder call for all renders, L2-normalized by default."""
    b, v = images.shape[:2]
    e = encoder.encode(images.reshape(b * v, *images.shape[2:])).reshape(b, v, -1)
    return torch.nn.functional.normalize(e, dim=-1) if normalize else e


def compute_losses(
    ds: SurfaceDeformationNetwork,
    dt: SurfaceDeformationNetwork,
    z_ref: torch.Tensor,
    z_samp: torch.Tensor,
    source: torch.Tensor,
    target: torch.Tensor,
    model: MorphableModel,
    rig,
    encoder,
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


def warm_start_from_offset(dt: SurfaceDeformationNetwork, ds: SurfaceDeformationNetwork, model: MorphableModel,
                           source: torch.Tensor, target: torch.Tensor, z_ref: torch.Tensor,
                           params: list[torch.nn.Parameter], config: FinetuneConfig,
                           progress: bool = False) -> list[float]:
    """Fit ``D_T(z)`` to ``D_S(z) + (M_T - M_S)`` on sampled faces and ``D_T(z_ref)`` to M_T (in place).

    The exemplar's displacement copied onto every face is the best guess before any
    loss has looked at another face (``lego.baselines.ExemplarOffset``); starting the
    fine-tuning there, the losses only have to correct how the style changes with the
    face. Returns the loss of every step (``warm_start_from_transfer``).
    """
    offset = (target - source)[None]
    return warm_start_from_transfer(dt, ds, model, target, z_ref, params, config, lambda faces: offset,
                                    progress=progress, label="copy")


def warm_start_from_transfer(dt: SurfaceDeformationNetwork, ds: SurfaceDeformationNetwork, model: MorphableModel,
                             target: torch.Tensor, z_ref: torch.Tensor, params: list[torch.nn.Parameter],
                             config: FinetuneConfig, displacement: Callable[[torch.Tensor], torch.Tensor],
                             progress: bool = False, label: str = "transfer") -> list[float]:
    """Fit ``D_T(z)`` to ``F + displacement(F)`` on sampled faces F and ``D_T(z_ref)`` to M_T.

    ``displacement`` maps ``(B, N, 3)`` faces to the style's ``(B, N, 3)`` displacement, meters
    (the copy's offset, or ``lego.priors.LandmarkField.displacement``). F is ``D_S(z)`` or,
    with ``config.init_faces="model"``, the morphable model's face of the same coefficients.
    ``config.init_steps`` Adam steps at ``config.init_lr`` (cosine to zero), ``config.samples_per_step``
    faces per step, drawn with seeds apart from the main loop's: fresh each step, or with
    ``config.init_pool`` > 0 from that many faces transferred once. Returns the loss
    (normalized frame, mean squared distance) of every step.
    """
    pool = (_transferred_pool(ds, model, config, displacement, progress=progress, label=label)
            if config.init_pool else None)
    optimizer = torch.optim.Adam(params, lr=config.init_lr)
    history = []
    scale = float(ds.scale)
    for step in tqdm(range(config.init_steps), desc=f"warm start D_T ({label})", disable=not progress, leave=False):
        for group in optimizer.param_groups:
            group["lr"] = warmup_cosine_lr(step, config.init_steps, 0, config.init_lr, 0.0)
        g = step_generator(config.seed + 7919, step + 1)  # a stream apart from the main loop's draws
        if pool is None:
            beta, psi = model.sample_coefficients(config.samples_per_step, shape_std=config.shape_std,
                                                  expression_std=config.expression_std, generator=g)
            z, want = _transferred(ds, model, beta, psi, displacement, config.init_faces)
        else:
            pick = torch.randint(len(pool[0]), (config.samples_per_step,), generator=g).to(pool[0].device)
            z, want = pool[0][pick], pool[1][pick]
        loss = vert_loss(target, dt.deform_template(model, z_ref), scale) + \
            vert_loss(want, dt.deform_template(model, z), scale)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        history.append(float(loss.detach()))
    return history


@torch.no_grad()
def _transferred(ds: SurfaceDeformationNetwork, model: MorphableModel, beta: torch.Tensor, psi: torch.Tensor,
                 displacement: Callable[[torch.Tensor], torch.Tensor], faces_from: str
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The latents ``(B, Z)`` of the coefficients and their transferred faces ``(B, N, 3)``, meters."""
    z = ds.encode(beta, psi)
    faces = ds.deform_template(model, z) if faces_from == "ds" else model(beta, psi)
    return z, faces + displacement(faces)


def warm_start_pool_coefficients(model: MorphableModel, config: FinetuneConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The coefficients ``(beta (P, S), psi (P, E))`` of the warm start's pool (``config.init_pool`` > 0):
    step 0 of the warm start's stream, never more faces than its steps draw in all."""
    n = min(config.init_pool, config.init_steps * config.samples_per_step)
    return model.sample_coefficients(n, shape_std=config.shape_std, expression_std=config.expression_std,
                                     generator=step_generator(config.seed + 7919, 0))


def _transferred_pool(ds: SurfaceDeformationNetwork, model: MorphableModel, config: FinetuneConfig,
                      displacement: Callable[[torch.Tensor], torch.Tensor], *, progress: bool, label: str,
                      chunk: int = 50) -> tuple[torch.Tensor, torch.Tensor]:
    """The pool's latents and transferred faces, transferred once, in chunks."""
    beta, psi = warm_start_pool_coefficients(model, config)
    parts = [_transferred(ds, model, beta[i:i + chunk], psi[i:i + chunk], displacement, config.init_faces)
             for i in tqdm(range(0, len(beta), chunk), desc=f"transfer pool ({label})",
                           disable=not progress, leave=False)]
    return torch.cat([z for z, _ in parts]), torch.cat([w for _, w in parts])


def reference_latent(ds: SurfaceDeformationNetwork, model: MorphableModel, exemplar: Exemplar,
                     fit_steps: int = 300) -> torch.Tensor:
    """z_ref: from Phi_ref through the frozen mapping networks, or fitted through frozen D_S."""
    if exemplar.shape is not None and exemplar.expression is not None:
        with torch.no_grad():
            return ds.encode(exemplar.shape.to(ds.centre.device), exemplar.expression.to(ds.centre.device))
    from lego.pretrain import fit_latent

    return fit_latent(ds, model, exemplar.source, steps=fit_steps).z


def finetune(
    ds: SurfaceDeformationNetwork,
    exemplar: Exemplar,
    rig,
    encoder,
    config: FinetuneConfig = FinetuneConfig(),
    *,
    model: MorphableModel,
    out: str | PathLike | None = None,
    progress: bool = True,
) -> tuple[SurfaceDeformationNetwork, dict[str, list[float]]]:
    """Fine-tune a copy of ``ds`` into the exemplar's style.

    Args:
        ds: the pretrained D_S (not modified: a test checks it stays bit-identical).
        exemplar: the pair (M_S, M_T) and, when known, Phi_ref.
        rig: a ``HierarchicalRig`` (replaced by its single view when ``config.hierarchical`` is False).
        encoder: an ``ImageEncoder``; frozen here.
        out: where to save D_T (atomic, with the D_S id it came from).
    Returns:
        ``(dt, history)``; history has ``step`` and every raw and weighted loss term.
    """
    if out is not None:  # fail now, not after the last step
        check_writable(out, what="D_T")
    check_exemplar_scale(model, exemplar)
    device = ds.centre.device
    model = on_device(model, device)
    if not config.hierarchical:
        from lego.render import HierarchicalRig

        rig = HierarchicalRig.single_view(model, image_size=rig.image_size)
    source, target = exemplar.source.to(device), exemplar.target.to(device)
    with frozen(ds, encoder):  # the caller gets D_S and the encoder back exactly as they were
        dt = copy.deepcopy(ds)
        params = trainable_parameters(dt, config.train)
        for p in params:
            p.requires_grad_(True)
        z_ref = reference_latent(ds, model, exemplar, fit_steps=config.fit_steps)
        history: dict[str, list[float]] = {"step": []}
        if config.init == "copy":
            history["warm_start"] = warm_start_from_offset(dt, ds, model, source, target, z_ref, params, config,
                                                           progress=progress)
        elif config.init in ("field", "hybrid"):
            from lego.priors import HybridTransfer, LandmarkField

            kind, label = ((LandmarkField, "landmark field") if config.init == "field"
                           else (HybridTransfer, "field + DT hybrid"))
            transfer = kind(model, source, target, **config.field_settings)
            history["warm_start"] = warm_start_from_transfer(dt, ds, model, target, z_ref, params, config,
                                                             transfer.displacement, progress=progress, label=label)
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
    for p in dt.parameters():
        p.requires_grad_(False)
    dt.eval()
    if out is not None:
        save_finetuned(out, dt, ds, config=config, style=exemplar.style, history=history, z_ref=z_ref)
    return dt, history


def save_finetuned(path: str | PathLike, dt: SurfaceDeformationNetwork, ds: SurfaceDeformationNetwork, *,
                   config: FinetuneConfig, style: str, history: dict[str, list[float]], z_ref: torch.Tensor) -> Path:
    """Save D_T as its difference from D_S, with D_S's id: it cannot be loaded against another D_S."""
    return save_checkpoint(path, dt, kind="D_T", base=ds, extra={
        "source_id": weights_id(ds), "finetune_config": config.to_dict(), "style": style, "history": history,
        "z_ref": z_ref.detach().cpu()})


def load_finetuned(path: str | PathLike, ds: SurfaceDeformationNetwork) -> tuple[SurfaceDeformationNetwork, dict]:
    """Load a D_T checked against the D_S it must have come from."""
    kind = read_checkpoint(path)["kind"]
    if kind != "D_T":
        raise ValueError(f"{path} holds a {kind}, not a fine-tuned D_T: load a D_S with "
                         "lego.checkpoints.load_network, or make a D_T with lego finetune")
    dt, payload = load_network(path, expect_config=ds.cfg, expect_source_id=weights_id(ds), base=ds)
    return dt.to(ds.centre.device), payload


def finetuned_path(style: str, preset: str = "tiny") -> Path:
    from lego.utils import data_dir

    return data_dir() / "styles" / f"dt_{style}_{preset}.pt"


def run_finetuning(style: str | None, exemplar: list[Path] | None, preset: str, steps: int | None, seed: int,
                   out: Path | None, image_size: int, *, ds_path: Path | None = None, clip_model: str | None = None,
                   clip_weights: Path | None = None, clip_config: Path | None = None, device: str = "cpu",
                   force: bool = False, train: str | None = None, model_spec: str = "tiny",
                   fit_steps: int | None = None, second_exemplars: list[list[Path]] | None = None) -> dict:
    """Fine-tune a D_S (the shipped one by default) on a procedural style or a user's OBJ pair.

    ``preset="auto"`` (beyond the paper) fits the ``copy`` preset, or the ``hybrid`` preset
    with the field settings, whichever validation pairs of the same style support, with the
    longer warm start of ``AUTO_WARM_START``
    (``lego.priors.choose_prior``): the user's ``second_exemplars``, each an
    ``[IDENTITY.obj, STYLE.obj]`` pair, or for a procedural style that style on
    ``lego.exemplar.validation_exemplars``'s three identities. The D_T is written as
    ``dt_STYLE_auto.pt``, and the report has ``prior_choice``.

    The image encoder is the shipped tiny one, or a CLIP from ``clip_model`` with local
    ``clip_weights`` (never downloaded). Reports the ground truth for the shipped styles
    only (a user's pair has none, whatever its file is called). An existing ``out`` is
    replaced only with ``force``; every check runs before the first step.
    """
    from lego.encoders import load_tiny_encoder
    from lego.exemplar import load_exemplar, load_exemplar_pair, validation_exemplars
    from lego.metrics import stylization_errors
    from lego.morphable import load_model
    from lego.priors import choose_prior
    from lego.render import HierarchicalRig
    from lego.styles import STYLES

    if (style is None) == (exemplar is None):
        raise ValueError("give exactly one of --style NAME or --exemplar IDENTITY.obj STYLE.obj")
    if (clip_weights is not None or clip_config is not None) and clip_model is None:
        raise ValueError("--clip-weights/--clip-config need --clip-model NAME (e.g. ViT-B-32-quickgelu)")
    if clip_model is not None and clip_weights is None:
        raise ValueError("--clip-model needs --clip-weights FILE: a CLIP with random weights stylizes nothing")
    if clip_weights is not None and not Path(clip_weights).is_file():
        raise FileNotFoundError(f"--clip-weights {clip_weights} does not exist (a local CLIP checkpoint expected)")
    torch_device = resolve_device(device)
    if model_spec != "tiny" and style is not None:
        raise ValueError("--style NAME is a procedural style of the tiny head; with --model give your pair "
                         "with --exemplar IDENTITY.obj STYLE.obj")
    if model_spec != "tiny" and ds_path is None:
        raise ValueError("--model needs --ds: the D_S pretrained on that model (lego pretrain --model ...)")
    if second_exemplars is not None and preset != "auto":
        raise ValueError("--second-exemplar is read only by --preset auto, which it decides")
    if preset == "auto" and style is None and not second_exemplars:
        raise ValueError("--preset auto needs --second-exemplar IDENTITY2.obj STYLE2.obj (repeat it for more pairs), "
                         "the same style on another identity: one pair cannot tell the copy's prior from the hybrid's")
    if second_exemplars is not None and any(len(p) != 2 for p in second_exemplars):
        raise ValueError("each --second-exemplar is two OBJ files, IDENTITY.obj STYLE.obj")
    seed_everything(seed)
    model = load_model(model_spec)
    pair = load_exemplar(style) if style is not None else load_exemplar_pair(model, exemplar[0], exemplar[1])
    choice, asked = None, preset
    field_settings: dict[str, float] = {}
    if preset == "auto":
        validation = (validation_exemplars(model, style) if not second_exemplars
                      else [load_exemplar_pair(model, a, b) for a, b in second_exemplars])
        choice = choose_prior(model, pair.source, pair.target, torch.stack([v.source for v in validation]),
                              torch.stack([v.target for v in validation]))
        preset = choice.preset
        field_settings = {f"field_{k}": v for k, v in choice.settings.items()}
    # The copy preset has no loss steps: its --steps is the length of its warm start.
    steps_field = "init_steps" if FinetuneConfig.preset(preset).steps == 0 else "steps"
    overrides = {**(AUTO_WARM_START if asked == "auto" else {}), "seed": seed,
                 **({} if steps is None else {steps_field: steps}),
                 **({} if train is None else {"train": train}),
                 **({} if fit_steps is None else {"fit_steps": fit_steps}), **field_settings}
    config = FinetuneConfig.preset(preset, **overrides)
    ds_path = ds_path or data_dir() / "ds_tiny.pt"
    ds, _ = load_network(ds_path)
    if (ds.cfg.n_shape, ds.cfg.n_expr) != (model.n_shape, model.n_expr):
        raise ValueError(f"{ds_path}: D_S takes {ds.cfg.n_shape}/{ds.cfg.n_expr} coefficients, the model "
                         f"{model.name} has {model.n_shape}/{model.n_expr}")
    # Shipped styles go next to the shipped D_S; a user's pair into the working folder.
    out = out or (finetuned_path(pair.style, asked) if style is not None else Path(f"dt_{pair.style}_{asked}.pt"))
    check_new_output(out, force=force, what="D_T")
    trainable_parameters(ds, config.train)  # a FiLM D_S with a hypernetwork-only recipe fails here, not later
    ds = ds.to(torch_device)
    if clip_model is not None:
        from lego.encoders import OpenCLIPEncoder

        encoder = OpenCLIPEncoder(clip_model, pretrained=clip_weights, model_config=clip_config, device=device)
    else:
        encoder = load_tiny_encoder().to(torch_device)
    start = time.perf_counter()
    dt, history = finetune(ds, pair, HierarchicalRig.default(model, image_size=image_size), encoder,
                           config, model=model, out=out)
    report = {"checkpoint": str(out), "seconds": round(time.perf_counter() - start, 1),
              "final_losses": {k: history[k][-1] for k in history if k.startswith("raw_") or k == "warm_start"}}
    report["model"] = model.name
    if choice is not None:
        report["prior_choice"] = {"preset": choice.preset, "settings": choice.settings, "label": choice.label,
                                  "errors": choice.errors}
    if style is not None and pair.style in STYLES:  # a user's "elf.obj" is not the procedural elf
        dt, ds, model = dt.cpu(), ds.cpu(), model.cpu()
        report["ground_truth"] = stylization_errors(dt, model, pair.style)
        report["ground_truth_ds"] = stylization_errors(ds, model, pair.style)
    return report
