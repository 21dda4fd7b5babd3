"""The copy: the exemplar's displacement ``M_T - M_S`` added vertex by vertex to every face.

The naive baseline every stylization method must beat, and the transfer whose prior ties a
style to the surface point (the landmark field ties it to the landmarks instead).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from lego.transfers.base import ArrayT, Transfer

__all__ = ["CopyTransfer"]


class CopyTransfer(Transfer):
    """``X + (M_T - M_S)`` for every face X of the pair's topology.

    Args:
        source, target: ``(N, 3)`` M_S and M_T, meters (torch or numpy).

    Raises:
        ValueError: meshes of different shapes, not ``(N, 3)``, or with NaN or infinite coordinates.
    """

    def __init__(self, source: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray) -> None:
        source, target = torch.as_tensor(source), torch.as_tensor(target)
        if source.shape != target.shape or source.ndim != 2 or source.shape[-1] != 3:
            raise ValueError(f"the exemplar pair must be two (N, 3) meshes of one topology, got "
                             f"{tuple(source.shape)} and {tuple(target.shape)}")
        if not (torch.isfinite(source).all() and torch.isfinite(target).all()):
            raise ValueError("the exemplar pair has NaN or infinite coordinates")
        self.offset = (target - source).detach().clone()  # (N, 3) meters

    @classmethod
    def of(cls, pair: Any) -> CopyTransfer:
        """From an exemplar (anything with ``source`` and ``target``)."""
        return cls(pair.source, pair.target)

    def displacement(self, verts: ArrayT) -> ArrayT:
        if verts.shape[-2:] != self.offset.shape:
            raise ValueError(f"the face must be in the exemplar's topology {tuple(self.offset.shape)}, "
                             f"got {tuple(verts.shape)}")
        if isinstance(verts, torch.Tensor):
            return self.offset.to(verts.device).expand_as(verts)
        return np.broadcast_to(self.offset.double().numpy(), verts.shape)

    def transfer(self, verts: ArrayT) -> ArrayT:
        """``verts + (M_T - M_S)``; gradients flow through ``verts``."""
        return verts + self.displacement(verts)
