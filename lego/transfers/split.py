"""The split transfer (beyond the paper): the exemplar's smooth deformation carried by Deformation Transfer,
its detail copied.

The copy and Deformation Transfer assume two different things of a style. The copy ties each point's
displacement to the surface point; Deformation Transfer ties the exemplar's stretch and turn to the
new face's own triangles and integrates them, so a local bump's gradients, met on a face of another
shape, drift over the whole solve. Each wins on some kinds of style and loses on others
(``benchmarks/zoo_table.py``): Deformation Transfer on lattice warps, region rescalings and shears,
the copy on smoothed detail and landmark bumps. The split gives each the part it carries well: the
exemplar's displacement ``d = M_T - M_S`` is smoothed over the exemplar's surface,

    (M + (s u)^2 L) d_smooth = M d        (L, M: the cotangent Laplacian and mass of M_S; u its eye distance)

and a new face X becomes ``DT_smooth(X) + (d - d_smooth)``, with ``DT_smooth`` the Deformation
Transfer of the pair ``(M_S, M_S + d_smooth)``. ``s`` (``smoothing``, eye distances) is the length
below which a displacement counts as detail. ``s -> 0`` is Deformation Transfer, ``s -> inf``
the copy (the smooth part tends to a translation); the default is what the style zoo's
leave-one-family-out protocol chose (``lego.protocol``). On the exemplar it gives M_T exactly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import robust_laplacian
import torch
from scipy.sparse.linalg import factorized

from lego.morphable import MorphableModel
from lego.styles import Anchors
from lego.transfers.base import ArrayT, Transfer, as_f64, same_type, template_pair
from lego.transfers.deformation import DeformationTransfer

__all__ = ["SPLIT_SMOOTHING", "SplitTransfer"]

#: The detail length ``s`` of the split, eye distances: what ``benchmarks/zoo_table.py``'s protocol chose
#: among 0.15, 0.25, 0.35 and 0.5 on the style zoo's families.
SPLIT_SMOOTHING = 0.25


class SplitTransfer(Transfer):
    """Deformation Transfer of the exemplar's smooth part, plus its detail copied (beyond the paper).

    Args:
        model: the morphable model (triangles, and the landmarks that give the eye distance).
        source, target: ``(N, 3)`` M_S and M_T in the model's template topology, meters.
        smoothing: the detail length ``s`` in eye distances (> 0): displacements that vary over less
            than about ``s`` are copied, the rest is transferred as deformation.

    Attributes:
        smooth: ``(N, 3)`` meters, the smooth part of the exemplar's displacement.
        detail: ``(N, 3)`` meters, the rest, copied onto every face.
        dt: the Deformation Transfer of ``(M_S, M_S + smooth)``.

    Raises:
        ValueError: a pair not in the model's topology, NaN or infinite coordinates, a smoothing
            that is not a finite number > 0, or zero-area triangles in M_S.
    """

    def __init__(self, model: MorphableModel, source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                 *, smoothing: float = SPLIT_SMOOTHING) -> None:
        src, tgt = template_pair(model, source, target)
        if isinstance(smoothing, bool) or not (isinstance(smoothing, (int, float)) and math.isfinite(smoothing)
                                                and smoothing > 0):
            raise ValueError(f"smoothing must be a finite number of eye distances > 0, got {smoothing!r}")
        self.smoothing = float(smoothing)
        faces = model.faces.cpu().numpy()
        unit = float(Anchors.of(model, torch.as_tensor(src, dtype=torch.float32)).unit.reshape(-1)[0])
        laplacian, mass = robust_laplacian.mesh_laplacian(src, faces)
        solve = factorized((mass + (self.smoothing * unit) ** 2 * laplacian).tocsc())
        d = tgt - src
        rhs = mass @ d
        self.smooth = np.stack([solve(rhs[:, c]) for c in range(3)], 1)
        self.detail = d - self.smooth
        self.dt = DeformationTransfer(src, src + self.smooth, faces)

    def transfer(self, verts: ArrayT) -> ArrayT:
        """The stylized ``(N, 3)`` or ``(B, N, 3)`` faces in template topology, meters, same type."""
        v = as_f64(verts, "face")
        if v.shape[-2:] != self.detail.shape:
            raise ValueError(f"the face must be in the exemplar's topology {self.detail.shape}, got {v.shape}")
        return same_type(self.dt.transfer(v) + self.detail, verts)

    def displacement(self, verts: ArrayT) -> ArrayT:
        """``transfer(verts) - verts``: the style's displacement on those faces, meters, same type."""
        return self.transfer(verts) - verts

    @classmethod
    def of(cls, model: MorphableModel, pair: Any, **kwargs: Any) -> SplitTransfer:
        """From an exemplar (anything with ``source`` and ``target``)."""
        return cls(model, pair.source, pair.target, **kwargs)
