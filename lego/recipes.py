"""The named ways to make a D_T: one table for the paper's fine-tuning and the fits to a transfer.

``lego finetune --preset NAME`` runs ``RECIPES[NAME]``; a shipped style's D_T of a recipe
is ``styles/dt_STYLE_NAME.pt`` (``lego.assets``). Each recipe is one method and its config:

* ``tiny``: the paper's losses at CPU size (:mod:`lego.finetune`);
* ``paper``: the official recipe, for real CLIP on FLAME and a GPU (not shipped);
* ``copy``: D_T fitted so that every face carries the exemplar's displacement
  (:mod:`lego.distill`, beyond the paper; where L_in and L_across reach zero when the
  embedding is the vertices themselves);
* ``hybrid``: the same fit to the landmark field blended with Deformation Transfer
  (``lego.transfers.HybridTransfer``);
* ``oneshot``: the same fit to the split of Deformation Transfer (the exemplar's smooth part) and
  the copy (its detail) (``lego.transfers.SplitTransfer``), on a pool of faces transferred once:
  the one-shot recipe that the style zoo's leave-one-family-out protocol chose
  (``benchmarks/zoo_table.py``), and ``lego finetune``'s default;
* ``auto``: validation pairs (the same style on other identities) choose the copy or the
  hybrid and the hybrid's field settings (``lego.transfers.choose_prior``), and the fit runs
  longer, on a pool of the morphable model's own faces transferred once: the D_T that
  ``lego stylize`` loads by default. Beyond one shot: it needs the validation pairs.

What each recipe scores is measured by ``benchmarks/table1.py`` (``data/synthetic/table1.json``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from os import PathLike
from typing import Any

import torch

from lego.distill import DistillConfig, distill
from lego.encoders.base import ImageEncoder
from lego.exemplar import Exemplar
from lego.finetune import FinetuneConfig, finetune
from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork
from lego.render import HierarchicalRig
from lego.transfers import FieldSettings, PriorChoice, choose_prior

__all__ = ["Recipe", "RECIPES", "DEFAULT_RECIPE", "recipe", "SHIPPED_RECIPES", "run_recipe"]


@dataclass(frozen=True)
class Recipe:
    """A named way to make a D_T.

    Attributes:
        name: the ``--preset`` name, and the suffix of its D_T files.
        config: a :class:`FinetuneConfig` (the paper's losses) or a :class:`DistillConfig` (a fit to a transfer).
        shipped: whether every shipped style comes with its D_T.
        validated: the transfer and its field settings are chosen by validation pairs (``auto``).
        summary: one line for ``--help``.
    """

    name: str
    config: FinetuneConfig | DistillConfig
    shipped: bool
    summary: str
    validated: bool = False

    @property
    def method(self) -> str:
        """``"finetune"`` (the paper's image losses) or ``"distill"`` (a fit to a transfer)."""
        return "finetune" if isinstance(self.config, FinetuneConfig) else "distill"


#: Every recipe, by name.
RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("tiny", FinetuneConfig.preset("tiny"), True, "the paper's losses at CPU size"),
    Recipe("paper", FinetuneConfig.preset("paper"), False, "the official recipe (real CLIP, a GPU)"),
    Recipe("copy", DistillConfig(transfer="copy"), True, "the exemplar's displacement carried to every face"),
    Recipe("hybrid", DistillConfig(transfer="hybrid"), True,
           "fitted to the landmark field blended with Deformation Transfer"),
    Recipe("oneshot", DistillConfig(transfer="split", pool=512), False,
           "fitted to Deformation Transfer of the exemplar's smooth part plus its detail copied: the one-shot "
           "default, chosen on the style zoo by leave-one-family-out"),
    Recipe("auto", DistillConfig(transfer="hybrid", steps=6000, samples_per_step=8, lr=3e-4, pool=3000,
                                 faces="model"), True,
           "copy or hybrid and the field's settings, as validation pairs choose, fitted longer on the "
           "model's own faces (what lego stylize loads)", validated=True),
)}
#: The recipe ``lego finetune`` runs when no ``--preset`` is given: one shot, chosen by the zoo's protocol.
DEFAULT_RECIPE = "oneshot"
#: The recipes whose D_T ships for every named style.
SHIPPED_RECIPES = tuple(name for name, r in RECIPES.items() if r.shipped)


def recipe(name: str) -> Recipe:
    """The recipe of a name; a clear error listing them for any other."""
    if name not in RECIPES:
        raise ValueError(f"unknown preset {name!r}: choose from {', '.join(sorted(RECIPES))}")
    return RECIPES[name]


def run_recipe(name: str, ds: SurfaceDeformationNetwork, exemplar: Exemplar, *, model: MorphableModel,
               rig: HierarchicalRig | None = None, encoder: ImageEncoder | None = None,
               validation: Sequence[Exemplar] = (), overrides: dict[str, Any] | None = None,
               out: str | PathLike | None = None, progress: bool = True,
               ) -> tuple[SurfaceDeformationNetwork, dict[str, list[float]], PriorChoice | None]:
    """Make the D_T of recipe ``name`` from ``ds`` and the exemplar; save it to ``out`` if given.

    Args:
        rig, encoder: what the paper's losses render and embed with (``finetune`` recipes only).
        validation: the same style on other identities (``auto`` only; at least one pair).
        overrides: config fields to change (``steps``, ``train``, ``seed``, ``fit_steps``, ...).
    Returns:
        ``(dt, history, choice)``; ``choice`` is what the validation pairs chose (``auto``), else None.
    Raises:
        ValueError: an unknown recipe or field, a missing rig or encoder, validation pairs where
            none are read or none where they are needed.
    """
    entry = recipe(name)
    config = dataclasses.replace(entry.config, **(overrides or {}))
    if entry.method == "finetune":
        if rig is None or encoder is None:
            raise ValueError(f"the {name!r} recipe fine-tunes with the paper's image losses: give a rig and an encoder")
        dt, history = finetune(ds, exemplar, rig, encoder, config, model=model, out=out, recipe=name,
                               progress=progress)
        return dt, history, None
    choice = None
    if entry.validated:
        if not validation:
            raise ValueError(f"the {name!r} recipe needs validation pairs: the same style on other identities")
        choice = choose_prior(model, exemplar.source, exemplar.target, torch.stack([v.source for v in validation]),
                              torch.stack([v.target for v in validation]))
        config = dataclasses.replace(config, transfer=choice.preset, field=FieldSettings(**choice.settings))
    elif validation:
        raise ValueError(f"validation pairs are read only by a validated recipe (auto), not {name!r}")
    dt, history = distill(ds, exemplar, config, model=model, out=out, recipe=name, progress=progress)
    return dt, history, choice
