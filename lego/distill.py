"""Beyond the paper: D_T fitted to a geometric transfer of the exemplar (a distillation).

The paper fine-tunes D_T with image losses (:mod:`lego.finetune`). Here, instead,
a transfer of the exemplar's style (the copy of its displacement, the landmark
field, the field blended with Deformation Transfer, or the split of Deformation
Transfer and the copy; :mod:`lego.transfers`) is
applied to sampled faces F, and D_T is fitted so that ``D_T(z) = F + displacement(F)``
and ``D_T(z_ref) = M_T``. D_S and the mapping networks stay frozen, so a latent
keeps its meaning in D_T, as in the paper.

    config = DistillConfig(transfer="hybrid", field=FieldSettings(ridge=3e-3))
    dt, history = distill(ds, exemplar, config, model=model, out="dt_goblin_hybrid.pt")

The faces F are D_S's reconstructions (``faces="ds"``) or the morphable model's
own faces of the same coefficients (``faces="model"``, so that D_T also makes up
for part of D_S's error); drawn fresh at every step, or, with ``pool`` > 0, drawn
and transferred once (Deformation Transfer's solves are the cost) and sampled
from at every step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import torch
from torch import Tensor
from tqdm.auto import tqdm

from lego.checkpoints import save_dt
from lego.exemplar import Exemplar, check_exemplar_scale
from lego.finetune import TRAINABLE, finished, reference_latent, trainable_copy
from lego.losses import vert_loss
from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork
from lego.transfers import SPLIT_SMOOTHING, FieldSettings, make_transfer
from lego.utils import (
    check_writable,
    config_from_dict,
    config_to_dict,
    frozen,
    on_device,
    step_generator,
    warmup_cosine_lr,
)

__all__ = ["DistillConfig", "TRANSFERS", "FACES", "distill", "fit_to_transfer", "transfer_displacement",
           "pool_coefficients"]

#: The transfers D_T can be fitted to: the exemplar's displacement copied onto every face, the landmark
#: field (``lego.transfers.LandmarkField``), the field blended with Deformation Transfer (``HybridTransfer``),
#: and Deformation Transfer of the exemplar's smooth part with its detail copied (``SplitTransfer``).
TRANSFERS = ("copy", "field", "hybrid", "split")
#: The faces the transfer is applied to: D_S's reconstruction D_S(z), or the morphable model's own face.
FACES = ("ds", "model")
#: Offset of the fit's random stream from the seed: its draws are apart from the paper's loop's.
_STREAM = 7919


@dataclass(frozen=True)
class DistillConfig:
    """How D_T is fitted to a transfer: which transfer, on which faces, for how long.

    ``steps`` Adam steps at ``lr`` (cosine to zero), ``samples_per_step`` faces each, drawn
    at ``shape_std`` / ``expression_std`` with seeds from ``seed``; ``train`` names the part of
    D_T that learns (``lego.finetune.TRAINABLE``); ``fit_steps`` fits z_ref through D_S for a
    user's pair (no coefficients). ``faces`` and ``pool``: see the module's docstring.
    ``field``: the landmark field's settings (``transfer`` ``"field"`` and ``"hybrid"``).
    ``smoothing``: the split's detail length, eye distances (``transfer`` ``"split"``).
    """

    transfer: str = "copy"
    steps: int = 1500
    lr: float = 1e-4
    samples_per_step: int = 4
    shape_std: float = 1.0
    expression_std: float = 1.0
    train: str = "hyper"
    seed: int = 0
    fit_steps: int = 300
    faces: str = "ds"
    pool: int = 0
    field: FieldSettings = field(default_factory=FieldSettings)
    smoothing: float = SPLIT_SMOOTHING

    def __post_init__(self) -> None:
        if self.transfer not in TRANSFERS:
            raise ValueError(f"transfer must be one of {TRANSFERS}, got {self.transfer!r}")
        if self.train not in TRAINABLE:
            raise ValueError(f"train must be one of {TRAINABLE}, got {self.train!r}")
        if self.steps < 1 or not self.lr > 0 or self.samples_per_step < 1 or self.fit_steps < 1:
            raise ValueError(f"steps, samples_per_step and fit_steps must be >= 1 and lr > 0, got {self.steps}, "
                             f"{self.samples_per_step}, {self.fit_steps} and {self.lr}")
        if self.faces not in FACES:
            raise ValueError(f"faces must be one of {FACES}, got {self.faces!r}")
        if isinstance(self.pool, bool) or not isinstance(self.pool, int) or self.pool < 0:
            raise ValueError(f"pool must be an integer >= 0 (0: fresh faces every step), got {self.pool!r}")
        if not isinstance(self.field, FieldSettings):
            raise ValueError(f"field must be a lego.transfers.FieldSettings, got {type(self.field).__name__}")
        if isinstance(self.smoothing, bool) or not (isinstance(self.smoothing, (int, float)) and self.smoothing > 0):
            raise ValueError(f"smoothing must be a number of eye distances > 0, got {self.smoothing!r}")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DistillConfig:
        return config_from_dict(cls, d)


def transfer_displacement(config: DistillConfig, model: MorphableModel, source: Tensor,
                          target: Tensor) -> Callable[[Tensor], Tensor]:
    """The chosen transfer, built once from the pair: ``(B, N, 3)`` faces -> their ``(B, N, 3)`` displacement, m."""
    field = config.field if config.transfer in ("field", "hybrid") else None
    smoothing = config.smoothing if config.transfer == "split" else None
    return make_transfer(config.transfer, model, source, target, field, smoothing).displacement


def pool_coefficients(model: MorphableModel, config: DistillConfig) -> tuple[Tensor, Tensor]:
    """The coefficients ``(beta (P, S), psi (P, E))`` of the pool (``config.pool`` > 0): step 0 of the
    fit's stream, never more faces than its steps draw in all."""
    n = min(config.pool, config.steps * config.samples_per_step)
    return model.sample_coefficients(n, shape_std=config.shape_std, expression_std=config.expression_std,
                                     generator=step_generator(config.seed + _STREAM, 0))


@torch.no_grad()
def _transferred(ds: SurfaceDeformationNetwork, model: MorphableModel, beta: Tensor, psi: Tensor,
                 displacement: Callable[[Tensor], Tensor], faces_from: str) -> tuple[Tensor, Tensor]:
    """The latents ``(B, Z)`` of the coefficients and their transferred faces ``(B, N, 3)``, meters."""
    z = ds.encode(beta, psi)
    faces = ds.deform_template(model, z) if faces_from == "ds" else model(beta, psi)
    return z, faces + displacement(faces)


def _transferred_pool(ds: SurfaceDeformationNetwork, model: MorphableModel, config: DistillConfig,
                      displacement: Callable[[Tensor], Tensor], *, progress: bool,
                      chunk: int = 50) -> tuple[Tensor, Tensor]:
    """The pool's latents and transferred faces, transferred once, in chunks."""
    beta, psi = pool_coefficients(model, config)
    parts = [_transferred(ds, model, beta[i:i + chunk], psi[i:i + chunk], displacement, config.faces)
             for i in tqdm(range(0, len(beta), chunk), desc=f"transfer pool ({config.transfer})",
                           disable=not progress, leave=False)]
    return torch.cat([z for z, _ in parts]), torch.cat([w for _, w in parts])


def fit_to_transfer(dt: SurfaceDeformationNetwork, ds: SurfaceDeformationNetwork, model: MorphableModel,
                    target: Tensor, z_ref: Tensor, params: list[torch.nn.Parameter], config: DistillConfig,
                    displacement: Callable[[Tensor], Tensor], progress: bool = False) -> list[float]:
    """Fit ``D_T(z)`` to ``F + displacement(F)`` on sampled faces F and ``D_T(z_ref)`` to M_T, in place.

    ``displacement`` maps ``(B, N, 3)`` faces to the style's ``(B, N, 3)`` displacement, meters
    (:func:`transfer_displacement`). Returns the loss (normalized frame, mean squared distance)
    of every step.
    """
    pool = _transferred_pool(ds, model, config, displacement, progress=progress) if config.pool else None
    optimizer = torch.optim.Adam(params, lr=config.lr)
    history = []
    scale = float(ds.scale)
    for step in tqdm(range(config.steps), desc=f"fit D_T ({config.transfer})", disable=not progress, leave=False):
        for group in optimizer.param_groups:
            group["lr"] = warmup_cosine_lr(step, config.steps, 0, config.lr, 0.0)
        g = step_generator(config.seed + _STREAM, step + 1)
        if pool is None:
            beta, psi = model.sample_coefficients(config.samples_per_step, shape_std=config.shape_std,
                                                  expression_std=config.expression_std, generator=g)
            z, want = _transferred(ds, model, beta, psi, displacement, config.faces)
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


def distill(ds: SurfaceDeformationNetwork, exemplar: Exemplar, config: DistillConfig = DistillConfig(), *,
            model: MorphableModel, out: str | PathLike | None = None, recipe: str | None = None,
            progress: bool = True) -> tuple[SurfaceDeformationNetwork, dict[str, list[float]]]:
    """A D_T fitted to ``config.transfer`` of the exemplar, starting from a copy of ``ds``.

    Args:
        ds: the pretrained D_S (left exactly as it was).
        exemplar: the pair (M_S, M_T) and, when known, Phi_ref.
        out: where to save D_T (atomic, with the D_S id it came from, the config and ``recipe``).
    Returns:
        ``(dt, history)``; history has ``loss``, one value a step.
    """
    if out is not None:  # fail now, not after the last step
        check_writable(out, what="D_T")
    check_exemplar_scale(model, exemplar)
    device = ds.centre.device
    model = on_device(model, device)
    source, target = exemplar.source.to(device), exemplar.target.to(device)
    with frozen(ds):
        dt, params = trainable_copy(ds, config.train)
        z_ref = reference_latent(ds, model, exemplar, fit_steps=config.fit_steps)
        displacement = transfer_displacement(config, model, source, target)
        history = {"loss": fit_to_transfer(dt, ds, model, target, z_ref, params, config, displacement,
                                           progress=progress)}
    if out is not None:
        save_dt(out, finished(dt), ds, method="distill", recipe=recipe or config.transfer, config=config.to_dict(),
                style=exemplar.style, history=history, z_ref=z_ref)
    return finished(dt), history
