"""One interface for every transfer of an exemplar's style, and one adapter onto D_S.

A transfer is built once from the exemplar pair (M_S, M_T) in template topology and then
stylizes any face of that topology without learning: ``displacement(verts)`` is the style's
displacement on ``(N, 3)`` or ``(B, N, 3)`` faces, meters, and ``transfer(verts)`` the
stylized faces, both of the input's type (numpy or torch). :class:`TransferNetwork` applies one
to D_S's faces with a network's ``encode`` / ``deform_template`` interface, which is what
``lego.metrics.stylization_errors`` measures and ``lego.distill`` fits D_T to.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork

__all__ = ["ArrayT", "Transfer", "TransferNetwork", "as_f64", "template_pair", "same_type"]

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


def as_f64(x: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise ValueError(f"{name} must hold real numbers, got dtype {x.dtype}")
    x = x.astype(np.float64)
    if not np.isfinite(x).all():
        bad = np.argwhere(~np.isfinite(x))
        first = tuple(int(i) for i in bad[0])
        raise ValueError(f"{name} has {len(bad)} NaN or infinite coordinates, the first at index {first}")
    return x



def template_pair(model: MorphableModel, source: np.ndarray | torch.Tensor,
                  target: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The exemplar pair as two float64 ``(N, 3)`` arrays, meters, checked to be in ``model``'s template topology.

    Raises:
        ValueError: NaN or infinite coordinates, or meshes that are not ``(N, 3)`` with the template's ``N``.
    """
    src, tgt = as_f64(source, "source"), as_f64(target, "target")
    n = model.v_template.shape[0]
    if src.shape != (n, 3) or tgt.shape != (n, 3):
        raise ValueError(f"the exemplar pair must be two ({n}, 3) meshes in the model's template topology, "
                         f"got {src.shape} and {tgt.shape}")
    return src, tgt


def same_type(out: np.ndarray, like: ArrayT) -> ArrayT:
    """``out`` as ``like`` came: a torch tensor of its dtype and device, or the numpy array itself."""
    if isinstance(like, torch.Tensor):
        return torch.as_tensor(out, dtype=like.dtype, device=like.device)
    return out


class Transfer:
    """A style transfer built from one exemplar pair; subclasses give ``displacement`` (and may give a
    ``transfer`` of their own when theirs is not ``verts + displacement(verts)``)."""

    def displacement(self, verts: ArrayT) -> ArrayT:
        """The style's displacement on ``(N, 3)`` or ``(B, N, 3)`` faces in template topology, meters, same type."""
        raise NotImplementedError

    def transfer(self, verts: ArrayT) -> ArrayT:
        """The stylized faces, ``verts + displacement(verts)``: meters, same type. No gradient flows
        through the displacement; it does through ``verts``."""
        return verts + self.displacement(verts.detach() if isinstance(verts, torch.Tensor) else verts)


class TransferNetwork(torch.nn.Module):
    """A transfer applied to ``D_S(z)``, with a network's ``encode`` / ``deform_template`` interface
    (what ``lego.metrics.stylization_errors`` measures).

    Args:
        ds: the D_S whose faces are stylized.
        transfer: any :class:`Transfer` (``lego.transfers.make_transfer``).
    """

    def __init__(self, ds: SurfaceDeformationNetwork, transfer: Transfer) -> None:
        super().__init__()
        self.ds, self.transfer = ds, transfer

    def encode(self, shape: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        return self.ds.encode(shape, expression)

    def deform_template(self, model: MorphableModel, z: torch.Tensor) -> torch.Tensor:
        """``(B, Z) -> (B, N, 3)`` meters."""
        return self.stylize(self.ds.deform_template(model, z))

    def stylize(self, faces: torch.Tensor) -> torch.Tensor:
        """``(B, N, 3)`` D_S faces -> the stylized faces, meters."""
        return self.transfer.transfer(faces)
