"""Choosing a transfer's prior with validation pairs (beyond the paper, and beyond one shot).

One pair cannot tell the copy's prior from the hybrid's, nor one setting of the field from another:
every candidate reproduces it exactly. The same style made on other identities can. ``choose_prior``
carries the first pair onto them with each candidate, and the one closer to their stylized faces
wins; ``lego finetune --preset auto`` (``lego.recipes``) fits D_T to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lego.morphable import MorphableModel
from lego.transfers.base import as_f64
from lego.transfers.deformation import DeformationTransfer
from lego.transfers.field import FIELD_SETTINGS, sharing_designs
from lego.transfers.hybrid import HybridTransfer

__all__ = ["HYBRID_SETTINGS", "PriorChoice", "choose_prior", "settings_label"]


#: The landmark field settings ``choose_prior`` tries for the hybrid: on the default 3x3x3 centres
#: around each landmark, a log grid of four ridges around the default 1e-2 and three Gaussian widths
#: around the default 0.3 eye distances; on 5x5x5 centres reaching 0.5 or 0.75 eye distances, the
#: three lower ridges and the two narrower widths (the wider ones never won on the validation pairs
#: of the named styles), each geometry's ridges in a row: they share one design (``_cached_design_gram``).
HYBRID_SETTINGS: tuple[dict[str, float], ...] = tuple(
    {"ridge": ridge, "width": width} for ridge in (1e-3, 3e-3, 1e-2, 3e-2) for width in (0.25, 0.3, 0.4)) + tuple(
    {"ridge": ridge, "width": width, "grid": grid, "grid_points": 5}
    for grid in (0.5, 0.75) for width in (0.25, 0.3) for ridge in (1e-3, 3e-3, 1e-2))


def settings_label(preset: str, settings: dict[str, float]) -> str:
    """``"copy"``, or ``"hybrid ridge=0.003 width=0.3"``: how ``PriorChoice.errors`` names a candidate."""
    return " ".join([preset] + [f"{k}={v:g}" for k, v in sorted(settings.items())])


@dataclass(frozen=True)
class PriorChoice:
    """What the validation pairs say: the D_T preset whose prior they support, its settings, and the evidence.

    Attributes:
        preset: ``"copy"`` (the style rides on the surface points) or ``"hybrid"`` (it
            follows the face's landmarks and size where the landmark field fits it, and the
            face's own triangles elsewhere: ``HybridTransfer``).
        settings: the landmark field's settings for the hybrid (some of ``FIELD_SETTINGS``; empty for the
            copy): ``FieldSettings(**settings)`` is what ``lego.distill.DistillConfig.field`` takes.
        errors: per candidate (``settings_label``), the RMS error of its transfer of the first
            pair onto each validation identity against that identity's stylized face, as a
            fraction of that pair's own displacement, averaged over the validation pairs.
    """

    preset: str
    settings: dict[str, float]
    errors: dict[str, float]

    @property
    def label(self) -> str:
        """The chosen candidate's key in ``errors``."""
        return settings_label(self.preset, self.settings)


def choose_prior(model: MorphableModel, source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                 second_source: np.ndarray | torch.Tensor, second_target: np.ndarray | torch.Tensor, *,
                 settings: tuple[dict[str, float], ...] = HYBRID_SETTINGS) -> PriorChoice:
    """Choose the copy's prior or the hybrid's, and the hybrid's field settings, with validation pairs
    (beyond the paper).

    One pair cannot tell the candidates apart: every one reproduces it exactly. The same
    style made on other identities can, since each predicts it differently. The candidates
    are the copy and ``HybridTransfer`` with each of ``settings``; the one with the lowest
    mean error over the validation pairs wins. ``benchmarks/priors.py`` measures what it chooses
    on the named styles and on random warps.

    Args:
        model: the morphable model (the field's landmarks).
        source, target: ``(N, 3)`` the pair D_T is fitted to, meters, template topology.
        second_source, second_target: ``(N, 3)`` the same style on another identity, or
            ``(K, N, 3)`` on K other identities.
        settings: the hybrid's ``LandmarkField`` settings to try (at least one), each a dict
            of some of ``FIELD_SETTINGS`` (a missing one is the field's default); ``({},)`` tries
            its defaults only (``benchmarks/field_speed.py`` times them).

    Raises:
        ValueError: shapes or topology, no settings, a validation identity equal to the
            first (every transfer gives the first pair back there), or a validation pair
            with no displacement.
    """
    first = [as_f64(source, "source"), as_f64(target, "target")]
    second = [as_f64(second_source, "second source"), as_f64(second_target, "second target")]
    n = model.v_template.shape[0]
    second = [v[None] if v.ndim == 2 else v for v in second]
    if (any(v.shape != (n, 3) for v in first) or any(v.ndim != 3 or v.shape[1:] != (n, 3) for v in second)
            or len(second[0]) != len(second[1]) or len(second[0]) == 0):
        raise ValueError(f"the pairs must be ({n}, 3) meshes in the model's template topology (the validation "
                         f"pairs (N, 3) or (K, N, 3), as many sources as targets), got "
                         f"{[v.shape for v in first + second]}")
    if len(settings) == 0:
        raise ValueError("settings must name at least one setting of the hybrid ({} for its defaults)")
    unknown = sorted({k for setting in settings for k in setting} - set(FIELD_SETTINGS))
    if unknown:  # FieldSettings carries these, so a choice can be fitted
        raise ValueError(f"a hybrid setting has only {list(FIELD_SETTINGS)}, got {unknown}")
    rms = lambda d: np.sqrt(np.square(d).sum(-1).mean(-1))  # noqa: E731  (K,) per validation pair
    shown = rms(second[1] - second[0])
    if np.any(shown == 0.0):
        raise ValueError("a validation pair shows no style: its two meshes are identical")
    if np.any(rms(second[0] - first[0]) < 1e-3 * shown):
        raise ValueError("the validation pairs must be on other identities: on the first identity every prior gives "
                         "the first pair's target back, so it cannot tell them apart")
    dt = DeformationTransfer(first[0], first[1], model.faces, cache_size=len(second[0]))
    candidates = {settings_label("copy", {}): ("copy", {})}
    candidates.update({settings_label("hybrid", setting): ("hybrid", dict(setting)) for setting in settings})
    errors = {}
    with sharing_designs():
        for name, (preset, setting) in candidates.items():
            if preset == "copy":
                prediction = second[0] + (first[1] - first[0])
            else:
                prediction = HybridTransfer(model, first[0], first[1], dt=dt, **setting).transfer(second[0])
            errors[name] = float(np.mean(rms(prediction - second[1]) / shown))
    return PriorChoice(*candidates[min(errors, key=errors.get)], errors)
