"""Transfers of an exemplar's style onto other faces, without learning: one interface, one adapter onto D_S.

Every transfer is built once from the exemplar pair (M_S, M_T) in template topology, and has
``displacement(verts)`` and ``transfer(verts)`` for ``(N, 3)`` or ``(B, N, 3)`` faces, meters
(:class:`~lego.transfers.base.Transfer`):

* :class:`CopyTransfer` (``"copy"``): the exemplar's displacement added vertex by vertex (the naive baseline);
* :class:`DeformationTransfer` (``"dt"``): Sumner & Popovic 2004, the paper's baseline;
* :class:`LandmarkField` (``"field"``, beyond the paper): the displacement anchored to the face's landmarks;
* :class:`HybridTransfer` (``"hybrid"``, beyond the paper): the field where it fits, DT elsewhere;
* :class:`SplitTransfer` (``"split"``, beyond the paper): DT of the exemplar's smooth part, its detail copied
  (the one-shot default: ``lego.recipes``'s ``oneshot``).

:class:`TransferNetwork` applies any of them to D_S's faces (what the metrics measure and
``lego.distill`` fits D_T to); :func:`choose_prior` lets validation pairs choose between the
copy and the hybrid and the hybrid's :class:`FieldSettings`.

    transfer = make_transfer("hybrid", model, exemplar.source, exemplar.target, FieldSettings(ridge=3e-3))
    stylized = transfer.transfer(face_verts)
"""

from __future__ import annotations

import numpy as np
import torch

from lego.morphable import MorphableModel
from lego.transfers.base import Transfer, TransferNetwork
from lego.transfers.choice import HYBRID_SETTINGS, PriorChoice, choose_prior, settings_label
from lego.transfers.deformation import DeformationTransfer
from lego.transfers.field import FIELD_SETTINGS, FieldSettings, LandmarkField
from lego.transfers.hybrid import HybridTransfer
from lego.transfers.offset import CopyTransfer
from lego.transfers.split import SPLIT_SMOOTHING, SplitTransfer

__all__ = ["Transfer", "TransferNetwork", "CopyTransfer", "DeformationTransfer", "LandmarkField", "HybridTransfer",
           "SplitTransfer", "SPLIT_SMOOTHING", "FieldSettings", "FIELD_SETTINGS", "HYBRID_SETTINGS", "PriorChoice", "choose_prior", "settings_label",
           "TRANSFER_NAMES", "make_transfer"]

#: The names :func:`make_transfer` knows.
TRANSFER_NAMES = ("copy", "dt", "field", "hybrid", "split")


def make_transfer(name: str, model: MorphableModel, source: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray,
                  field: FieldSettings | None = None, smoothing: float | None = None) -> Transfer:
    """The transfer ``name`` (one of ``TRANSFER_NAMES``) of the pair ``source -> target`` in ``model``'s topology.

    ``field``: the landmark field's settings (``"field"`` and ``"hybrid"``; default ``FieldSettings()``).
    ``smoothing``: the split's detail length in eye distances (``"split"``; default ``SPLIT_SMOOTHING``).

    Raises:
        ValueError: an unknown name, settings given to a transfer without a field, or a bad pair.
    """
    if name not in TRANSFER_NAMES:
        raise ValueError(f"unknown transfer {name!r}: choose from {', '.join(TRANSFER_NAMES)}")
    if field is not None and name not in ("field", "hybrid"):
        raise ValueError(f"the {name!r} transfer has no landmark field to set")
    if smoothing is not None and name != "split":
        raise ValueError(f"the {name!r} transfer has no detail length to set (only 'split' does)")
    if name == "copy":
        return CopyTransfer(source, target)
    if name == "dt":
        return DeformationTransfer(source, target, model.faces)
    if name == "split":
        return SplitTransfer(model, source, target, smoothing=SPLIT_SMOOTHING if smoothing is None else smoothing)
    settings = (field or FieldSettings()).kwargs()
    kind = LandmarkField if name == "field" else HybridTransfer
    return kind(model, source, target, **settings)
