"""The landmark field (beyond the paper): the exemplar's displacement refitted as a smooth field of where a
point sits among the face's landmarks, in units of the face's eye distance, plus the part the field
cannot explain, copied.

It assumes another prior than the copy's (``lego.transfers.CopyTransfer``): the copy ties the style to the
surface point, this ties it to the landmarks. One exemplar fits both equally well. ``FieldSettings`` is
the one spelling of its settings.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from scipy.linalg import cho_factor, cho_solve

from lego.morphable import MorphableModel
from lego.styles import Anchors
from lego.transfers.base import ArrayT, Transfer, as_f64, same_type, template_pair

__all__ = ["FIELD_SETTINGS", "FieldSettings", "LandmarkField", "sharing_designs"]


def _landmarks(model: MorphableModel, verts: torch.Tensor) -> tuple[np.ndarray, float]:
    """The 9 landmarks of ``lego.styles.Anchors`` on ``(N, 3)`` verts, ``(9, 3)`` meters, and the eye distance."""
    a = Anchors.of(model, verts)
    names = [f.name for f in fields(Anchors) if f.name != "unit"]
    points = torch.stack([getattr(a, n).reshape(3) for n in names]).detach().double().cpu().numpy()
    return points, float(a.unit.reshape(-1)[0])


#: Inside ``_sharing_designs()``, the last fine design and its Gram matrix by their key; ``None`` outside.
_GRAM_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] | None = None


@contextmanager
def sharing_designs() -> Iterator[None]:
    """Let the fields built inside reuse the last design and Gram matrix (``choose_prior`` tries several
    ridges on one design, and building it and its ``(N, N)`` product is most of a fine grid's fit)."""
    global _GRAM_CACHE
    _GRAM_CACHE = {}
    try:
        yield
    finally:
        _GRAM_CACHE = None  # for the shipped head a 5x5x5 design is 82 MB, its Gram 42 MB


def _cached_design_gram(key: tuple, design: Callable[[], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(design, design @ design.T)``, from ``_sharing_designs``'s one entry when the key is the last one."""
    if _GRAM_CACHE is None:
        d = design()
        return d, d @ d.T
    if key not in _GRAM_CACHE:
        _GRAM_CACHE.clear()
        d = design()
        _GRAM_CACHE[key] = (d, d @ d.T)
    return _GRAM_CACHE[key]


class LandmarkField(Transfer):
    """The exemplar's displacement as a field anchored to the face's landmarks (beyond the paper).

    The displacement of M_S -> M_T is fitted, by ridge regression, as a sum of
    Gaussians with affine terms, ``sum_k g_k(p) (b_k + A_k (p - c_k) / u)``, times
    ``u``. The centres ``c_k`` are a ``grid_points`` x ``grid_points`` x ``grid_points``
    grid around each of the 9 landmarks of ``lego.styles.Anchors``, reaching ``grid`` eye
    distances from it along each axis (the default: 3x3x3, ``grid`` apart). The width is
    ``width`` eye distances, and ``u`` is the eye distance. On a new face the field is
    evaluated at *its* landmarks and size. What the field could not explain on the
    exemplar (the residual) is added vertex by vertex, as the copy would. So the
    transfer onto M_S gives M_T exactly, and ``ridge -> inf`` gives the copy.

    Which prior is right, the copy's or this one, depends on how the style was made, and one
    exemplar cannot tell (``benchmarks/baselines.py --random-warps`` measures both families).

    Args:
        model: the morphable model (regions and landmarks).
        source, target: ``(N, 3)`` M_S and M_T in the model's template topology, meters.
        width: Gaussian width in eye distances (> 0).
        grid: how far the centres around each landmark reach along each axis, eye distances (>= 0).
        ridge: weight of the ridge, relative to the number of vertices (> 0).
        grid_points: centres per axis around each landmark, an odd integer (1: the landmarks alone).
            A finer grid (5) fits more of the styles' landmark-anchored terms; the ridge keeps it smooth.

    Attributes:
        explained: how much of the exemplar's displacement the field carries, ``1 - RMS(residual) /
            RMS(M_T - M_S)`` (the rest is copied).
    """

    def __init__(self, model: MorphableModel, source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                 *, width: float = 0.3, grid: float = 0.5, ridge: float = 1e-2, grid_points: int = 3) -> None:
        src, tgt = template_pair(model, source, target)
        if not width > 0 or not ridge > 0 or not grid >= 0:
            raise ValueError(f"width and ridge must be > 0 and grid >= 0, got {width}, {ridge}, {grid}")
        if isinstance(grid_points, bool) or not isinstance(grid_points, int) or grid_points < 1 or grid_points % 2 == 0:
            raise ValueError(f"grid_points must be an odd integer >= 1 (the landmark is the middle one), "
                             f"got {grid_points!r}")
        self.model, self.width, self.grid, self.ridge = model, float(width), float(grid), float(ridge)
        self.grid_points = grid_points
        self._axis = np.linspace(-self.grid, self.grid, grid_points)  # the offsets along each axis, eye distances
        self._offsets = np.array([(x, y, z) for x in self._axis for y in self._axis for z in self._axis])  # (G^3, 3)
        landmarks, unit = _landmarks(model, torch.as_tensor(src))
        d = (tgt - src) / unit
        lam = self.ridge * len(src)
        if 4 * len(landmarks) * len(self._offsets) <= len(src):
            design = self._design(src, landmarks, unit)
            normal = design.T @ design + lam * np.eye(design.shape[1])
            self.weights = np.linalg.solve(normal, design.T @ d)  # (K * 4, 3), eye-distance units
            fitted = design @ self.weights
        else:  # more terms than vertices: the same ridge solution from the (N, N) system, far cheaper
            key = (src.tobytes(), landmarks.tobytes(), unit, self.width, self.grid, grid_points)
            design, gram = _cached_design_gram(key, lambda: self._design(src, landmarks, unit))
            alpha = cho_solve(cho_factor(gram + lam * np.eye(len(src))), d)
            self.weights, fitted = design.T @ alpha, gram @ alpha
        self.residual = (tgt - src) - fitted * unit  # (N, 3) meters
        total = float(np.square(tgt - src).sum(1).mean())
        self.explained = 1.0 - float(np.sqrt(np.square(self.residual).sum(1).mean() / total)) if total > 0 else 1.0

    def _gaussians(self, p: np.ndarray, landmarks: np.ndarray, unit: float) -> np.ndarray:
        """``(N, K)``: each centre's Gaussian at the points ``p``. The centres around a landmark form an
        axis-aligned grid, so each Gaussian is a product of three 1-D ones: ``N x L x 3G`` exponentials
        instead of ``N x L x G^3`` (``G = grid_points``; 5x fewer for the 5x5x5 grid, and no distances)."""
        along = (p[:, None, :, None] - landmarks[None, :, :, None]) / unit - self._axis  # (N, L, 3, G), eye distances
        e = np.exp(-0.5 * np.square(along) / self.width ** 2)
        g = e[:, :, 0, :, None, None] * e[:, :, 1, None, :, None] * e[:, :, 2, None, None, :]  # (N, L, G, G, G)
        return g.reshape(len(p), -1)  # landmark-major, then the offsets as _offsets orders them

    def _design(self, p: np.ndarray, landmarks: np.ndarray, unit: float) -> np.ndarray:
        """``(N, K * 4)``: each centre's Gaussian and its three affine terms at the points ``p``."""
        centres = (landmarks[:, None] + self._offsets[None] * unit).reshape(-1, 3)
        rel = (p[:, None] - centres[None]) / unit  # (N, K, 3)
        g = self._gaussians(p, landmarks, unit)
        return np.concatenate([g, g * rel[..., 0], g * rel[..., 1], g * rel[..., 2]], 1)

    def _field(self, p: np.ndarray, landmarks: np.ndarray, unit: float) -> np.ndarray:
        """``_design(p) @ weights * unit`` without forming the ``(N, K * 4)`` design: the affine terms
        ``g_k (p - c_k) / u`` factor into ``p / u`` times ``g_k`` less ``g_k c_k / u``, so one
        ``(N, K) @ (K, 12)`` product does (about 10x faster, which the ``field`` preset's warm start needs)."""
        centres = (landmarks[:, None] + self._offsets[None] * unit).reshape(-1, 3) / unit  # (K, 3)
        q = p / unit
        g = self._gaussians(p, landmarks, unit)  # (N, K)
        k = len(centres)
        w0, wa = self.weights[:k], self.weights[k:].reshape(3, k, 3)  # wa[i]: the weights of coordinate i
        constant = w0 - np.einsum("ki,ikd->kd", centres, wa)
        gw = g @ np.concatenate([constant, *wa], 1)  # (N, 12)
        return (gw[:, :3] + q[:, 0:1] * gw[:, 3:6] + q[:, 1:2] * gw[:, 6:9] + q[:, 2:3] * gw[:, 9:12]) * unit

    def displacement(self, verts: ArrayT) -> ArrayT:
        """The style's displacement on ``(N, 3)`` or ``(B, N, 3)`` faces in template topology, meters, same type."""
        v = as_f64(verts, "face")
        if v.shape[-2:] != self.residual.shape:
            raise ValueError(f"the face must be in the exemplar's topology {self.residual.shape}, got {v.shape}")
        out = np.empty_like(v)
        for i, face in enumerate(v.reshape(-1, *self.residual.shape)):
            landmarks, unit = _landmarks(self.model, torch.as_tensor(face))
            out.reshape(-1, *self.residual.shape)[i] = self._field(face, landmarks, unit) + self.residual
        return same_type(out, verts)

    @classmethod
    def of(cls, model: MorphableModel, pair: Any, **settings: Any) -> LandmarkField:
        """From an exemplar (anything with ``source`` and ``target``)."""
        return cls(model, pair.source, pair.target, **settings)


@dataclass(frozen=True)
class FieldSettings:
    """The landmark field's settings (``LandmarkField``'s keyword arguments), checked when made.

    ``ridge`` (> 0, relative to the vertex count), ``width`` (> 0, eye distances), ``grid`` (>= 0, how
    far the centres around each landmark reach, eye distances), ``grid_points`` (an odd integer >= 1).
    """

    ridge: float = 1e-2
    width: float = 0.3
    grid: float = 0.5
    grid_points: int = 3

    def __post_init__(self) -> None:
        if not (self.ridge > 0 and self.width > 0 and self.grid >= 0):
            raise ValueError(f"the field's ridge and width must be > 0 and grid >= 0, got {self.ridge}, "
                             f"{self.width}, {self.grid}")
        points = self.grid_points
        if isinstance(points, bool) or not isinstance(points, int) or points < 1 or points % 2 == 0:
            raise ValueError(f"the field's grid_points must be an odd integer >= 1, got {points!r}")

    def kwargs(self) -> dict[str, float]:
        """The keyword arguments of ``LandmarkField`` and ``HybridTransfer``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: The ``LandmarkField`` settings a hybrid candidate may set (the fields of ``FieldSettings``).
FIELD_SETTINGS = tuple(f.name for f in fields(FieldSettings))
