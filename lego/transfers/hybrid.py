"""The hybrid (beyond the paper): the landmark field where it explains the exemplar, Deformation Transfer
where it would only copy, blended per vertex without seams."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from lego.morphable import MorphableModel
from lego.transfers.base import ArrayT, Transfer, as_f64, same_type
from lego.transfers.deformation import DeformationTransfer, frames
from lego.transfers.field import LandmarkField

__all__ = ["HybridTransfer"]


def _neighbour_average(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """``(n, n)`` row-stochastic: each vertex's value becomes the mean over itself and its edge neighbours."""
    a = sp.coo_matrix((np.ones(faces.size), (faces.ravel(), np.roll(faces, 1, 1).ravel())), shape=(n, n))
    a = ((a + a.T + sp.eye(n)) > 0).astype(np.float64).tocsr()  # each edge both ways, and the vertex itself
    return sp.diags(1.0 / np.asarray(a.sum(1)).ravel()) @ a


class HybridTransfer(Transfer):
    """The landmark field where it explains the exemplar, Deformation Transfer where it only copies (beyond the paper).

    ``LandmarkField`` carries what its Gaussians fit of M_T - M_S by the new face's
    landmarks, and copies the rest (its residual) vertex by vertex. Where the
    residual is most of the displacement, the field is the copy's prior; there
    Deformation Transfer, which carries the exemplar's stretch on the new face's own
    triangles, is the other candidate. Per vertex,
    ``out = w * field(X) + (1 - w) * DT(X)``, with ``w`` the share of the exemplar's
    squared displacement there that the field's Gaussians fit,
    ``|field part|^2 / (|field part|^2 + |residual|^2)``, averaged ``smoothing`` times
    over each vertex and its neighbours so the blend has no seams. Both transfers give
    M_T on M_S, so the hybrid does too; a neutral pair changes nothing.

    ``benchmarks/priors.py`` measures it against the copy, Deformation Transfer and the field.

    Args:
        model: the morphable model (landmarks, triangles).
        source, target: ``(N, 3)`` M_S and M_T in the model's template topology, meters.
        smoothing: rounds of neighbour averaging of the weight (>= 0).
        dt: a ``DeformationTransfer`` of this same pair to reuse (its factorizations are cached
            per face, so hybrids of one pair with different field settings share them).
        **field_kwargs: ``LandmarkField``'s settings (``ridge``, ``width``, ``grid``, ``grid_points``).

    Attributes:
        field, dt: the two transfers.
        weight: ``(N, 1)`` the field's share per vertex, in ``[0, 1]``.
    """

    def __init__(self, model: MorphableModel, source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                 *, smoothing: int = 5, dt: DeformationTransfer | None = None, **field_kwargs) -> None:
        if not (isinstance(smoothing, int) and smoothing >= 0):
            raise ValueError(f"smoothing must be an integer >= 0, got {smoothing!r}")
        self.field = LandmarkField(model, source, target, **field_kwargs)
        src, tgt = as_f64(source, "source"), as_f64(target, "target")
        if dt is None:
            dt = DeformationTransfer(src, tgt, model.faces)
        elif not (dt.n_verts == len(src) and np.array_equal(dt.faces, np.asarray(model.faces))
                  and np.allclose(dt.gradients, frames(tgt, dt.faces) @ np.linalg.inv(frames(src, dt.faces)))):
            raise ValueError("dt must be a DeformationTransfer of this same pair, in the model's topology")
        self.dt = dt
        fitted = np.square(tgt - src - self.field.residual).sum(1)
        rest = np.square(self.field.residual).sum(1)
        total = fitted + rest
        # Where the exemplar does not move, neither transfer has anything to carry: DT's share (0) is as good.
        share = np.divide(fitted, total, out=np.zeros_like(total), where=total > 0)
        average = _neighbour_average(self.dt.faces, len(src))
        for _ in range(smoothing):
            share = average @ share
        self.weight = share[:, None]

    def transfer(self, verts: ArrayT) -> ArrayT:
        """The stylized ``(N, 3)`` or ``(B, N, 3)`` faces in template topology, meters, same type."""
        v = as_f64(verts, "face")
        if v.shape[-2:] != self.weight.shape[:1] + (3,):
            raise ValueError(f"the face must be in the exemplar's topology ({len(self.weight)}, 3), got {v.shape}")
        out = self.weight * (v + self.field.displacement(v)) + (1.0 - self.weight) * self.dt.transfer(v)
        return same_type(out, verts)

    def displacement(self, verts: ArrayT) -> ArrayT:
        """``transfer(verts) - verts``: the style's displacement on those faces, meters, same type."""
        return self.transfer(verts) - verts

    @classmethod
    def of(cls, model: MorphableModel, pair: Any, **kwargs: Any) -> HybridTransfer:
        """From an exemplar (anything with ``source`` and ``target``)."""
        return cls(model, pair.source, pair.target, **kwargs)
