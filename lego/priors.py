"""Transfers beyond the paper: a landmark-anchored field, its hybrid with Deformation Transfer, and
choosing between priors with validation pairs.

* ``LandmarkField``: the exemplar's displacement refitted as a smooth field of where a
  point sits among the face's landmarks, in units of the face's eye distance, plus the
  part the field cannot explain, copied. It assumes another prior than the copy's
  (``lego.baselines.ExemplarOffset``): the copy ties the style to the surface point, this
  ties it to the landmarks. One exemplar fits both equally well.
* ``HybridTransfer`` blends the field and Deformation Transfer (``lego.baselines``) per
  vertex: the field where its Gaussians fit the exemplar's displacement, Deformation
  Transfer where the field would only copy.
* ``choose_prior`` settles between the copy's prior and the hybrid's, and the hybrid's
  field settings, with validation pairs: the same style on other identities. Each
  candidate transfers the first pair onto them, and the one closer to their stylized
  faces wins. ``lego finetune --preset auto`` fits D_T to it.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import scipy.sparse as sp
import torch
from scipy.linalg import cho_factor, cho_solve

from lego.baselines import ArrayT, DeformationTransfer, _as_f64, _OnDS, frames
from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork

__all__ = ["FIELD_SETTINGS", "HYBRID_SETTINGS", "HybridTransfer", "HybridTransferNetwork", "LandmarkField",
           "LandmarkFieldNetwork", "PriorChoice", "choose_prior", "settings_label"]


def _landmarks(model: MorphableModel, verts: torch.Tensor) -> tuple[np.ndarray, float]:
    """The 9 landmarks of ``lego.styles.Anchors`` on ``(N, 3)`` verts, ``(9, 3)`` meters, and the eye distance."""
    from dataclasses import fields

    from lego.styles import Anchors

    a = Anchors.of(model, verts)
    names = [f.name for f in fields(Anchors) if f.name != "unit"]
    points = torch.stack([getattr(a, n).reshape(3) for n in names]).detach().double().cpu().numpy()
    return points, float(a.unit.reshape(-1)[0])


#: Inside ``_sharing_designs()``, the last fine design and its Gram matrix by their key; ``None`` outside.
_GRAM_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] | None = None


@contextmanager
def _sharing_designs() -> Iterator[None]:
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


class LandmarkField:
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

    Measured on the true faces against style(X), 10 held-out faces, neutral: the
    five named styles leave 0.143 on average (the copy 0.179), and no style is
    worse than the copy. On 20 random warps of ``lego.styles.random_style_warp``
    (mostly bumps that ride on a vertex) it leaves 0.236 against the copy's 0.154,
    and it loses on every warp. Which prior is right depends on how the style was
    made, and one exemplar cannot tell (``benchmarks/baselines.py --random-warps``).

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
            RMS(M_T - M_S)`` (the rest is copied): 0.19 for the alien, 0.35-0.64 for the other styles.
    """

    def __init__(self, model: MorphableModel, source: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor,
                 *, width: float = 0.3, grid: float = 0.5, ridge: float = 1e-2, grid_points: int = 3) -> None:
        src, tgt = _as_f64(source, "source"), _as_f64(target, "target")
        n = model.v_template.shape[0]
        if src.shape != (n, 3) or tgt.shape != (n, 3):
            raise ValueError(f"the exemplar pair must be two ({n}, 3) meshes in the model's template topology, "
                             f"got {src.shape} and {tgt.shape}")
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
        as_tensor = isinstance(verts, torch.Tensor)
        v = _as_f64(verts, "face")
        if v.shape[-2:] != self.residual.shape:
            raise ValueError(f"the face must be in the exemplar's topology {self.residual.shape}, got {v.shape}")
        out = np.empty_like(v)
        for i, face in enumerate(v.reshape(-1, *self.residual.shape)):
            landmarks, unit = _landmarks(self.model, torch.as_tensor(face))
            out.reshape(-1, *self.residual.shape)[i] = self._field(face, landmarks, unit) + self.residual
        if as_tensor:
            return torch.as_tensor(out, dtype=verts.dtype, device=verts.device)
        return out


class LandmarkFieldNetwork(_OnDS):
    """``LandmarkField`` on ``D_S(z)``, with the network interface of ``lego.metrics.stylization_errors``."""

    def __init__(self, ds: SurfaceDeformationNetwork, model: MorphableModel, exemplar, **kwargs) -> None:
        super().__init__(ds)
        self.field = LandmarkField(model, exemplar.source, exemplar.target, **kwargs)

    def stylize(self, faces: torch.Tensor) -> torch.Tensor:
        """No gradient through the field."""
        return faces + self.field.displacement(faces.detach())


def _neighbour_average(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """``(n, n)`` row-stochastic: each vertex's value becomes the mean over itself and its edge neighbours."""
    a = sp.coo_matrix((np.ones(faces.size), (faces.ravel(), np.roll(faces, 1, 1).ravel())), shape=(n, n))
    a = ((a + a.T + sp.eye(n)) > 0).astype(np.float64).tocsr()  # each edge both ways, and the vertex itself
    return sp.diags(1.0 / np.asarray(a.sum(1)).ravel()) @ a


class HybridTransfer:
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

    Measured on the true faces (``benchmarks/priors.py``, 10 held-out faces): it beats
    both the copy and Deformation Transfer on all five named styles, neutral and with
    expressions (mean 0.140 / 0.160; the field 0.143 / 0.159, DT 0.178 / 0.208). On the
    alien, whose cranium term the field hardly fits, it leaves 0.105 (DT 0.108, the copy
    and the field 0.126). On random surface-riding warps it loses to the copy, as the field does.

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
        src, tgt = _as_f64(source, "source"), _as_f64(target, "target")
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
        v = _as_f64(verts, "face")
        if v.shape[-2:] != self.weight.shape[:1] + (3,):
            raise ValueError(f"the face must be in the exemplar's topology ({len(self.weight)}, 3), got {v.shape}")
        out = self.weight * (v + self.field.displacement(v)) + (1.0 - self.weight) * self.dt.transfer(v)
        if isinstance(verts, torch.Tensor):
            return torch.as_tensor(out, dtype=verts.dtype, device=verts.device)
        return out

    def displacement(self, verts: ArrayT) -> ArrayT:
        """``transfer(verts) - verts``: the style's displacement on those faces, meters, same type."""
        return self.transfer(verts) - verts


class HybridTransferNetwork(_OnDS):
    """``HybridTransfer`` on ``D_S(z)``, with the network interface of ``lego.metrics.stylization_errors``."""

    def __init__(self, ds: SurfaceDeformationNetwork, model: MorphableModel, exemplar, **kwargs) -> None:
        super().__init__(ds)
        self.hybrid = HybridTransfer(model, exemplar.source, exemplar.target, **kwargs)

    def stylize(self, faces: torch.Tensor) -> torch.Tensor:
        """No gradient through the transfers."""
        return self.hybrid.transfer(faces.detach())


#: The landmark field settings ``choose_prior`` tries for the hybrid: on the default 3x3x3 centres
#: around each landmark, a log grid of four ridges around the default 1e-2 and three Gaussian widths
#: around the default 0.3 eye distances; on 5x5x5 centres reaching 0.5 or 0.75 eye distances, the
#: three lower ridges and the two narrower widths (the wider ones never won on the validation pairs
#: of the named styles), each geometry's ridges in a row: they share one design (``_cached_design_gram``).
HYBRID_SETTINGS: tuple[dict[str, float], ...] = tuple(
    {"ridge": ridge, "width": width} for ridge in (1e-3, 3e-3, 1e-2, 3e-2) for width in (0.25, 0.3, 0.4)) + tuple(
    {"ridge": ridge, "width": width, "grid": grid, "grid_points": 5}
    for grid in (0.5, 0.75) for width in (0.25, 0.3) for ridge in (1e-3, 3e-3, 1e-2))


#: The ``LandmarkField`` settings a hybrid candidate may set; ``FinetuneConfig`` carries each as ``field_NAME``.
FIELD_SETTINGS = ("ridge", "width", "grid", "grid_points")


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
        settings: the landmark field's settings for the hybrid (``FIELD_SETTINGS``; empty for the copy):
            ``FinetuneConfig``'s ``field_ridge``, ``field_width``, ``field_grid`` and ``field_grid_points``.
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
    mean error over the validation pairs wins. Measured with ``benchmarks/priors.py`` on
    ``lego.exemplar.validation_exemplars``'s three identities, then on 10 held-out faces:
    it chose the hybrid for all five named styles (the 5x5x5 grid of centres for all but the
    alien), at settings that leave 0.109 / 0.127 of the style (neutral / with expressions) where
    the field's defaults leave 0.140 / 0.160, and the copy for 19 of the 20 random warps (there
    the chosen transfer leaves 0.155, the copy 0.154).

    Args:
        model: the morphable model (the field's landmarks).
        source, target: ``(N, 3)`` the pair D_T is fitted to, meters, template topology.
        second_source, second_target: ``(N, 3)`` the same style on another identity, or
            ``(K, N, 3)`` on K other identities.
        settings: the hybrid's ``LandmarkField`` settings to try (at least one), each a dict
            of some of ``FIELD_SETTINGS`` (a missing one is the field's default); ``({},)`` tries
            its defaults only. About 7 s on one core for ``HYBRID_SETTINGS`` and three pairs,
            most of it the 5x5x5 grids (the 3x3x3 ones alone: 1.4 s; ``benchmarks/field_speed.py``).

    Raises:
        ValueError: shapes or topology, no settings, a validation identity equal to the
            first (every transfer gives the first pair back there), or a validation pair
            with no displacement.
    """
    first = [_as_f64(source, "source"), _as_f64(target, "target")]
    second = [_as_f64(second_source, "second source"), _as_f64(second_target, "second target")]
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
    if unknown:  # FinetuneConfig carries these (field_ridge, field_width, ...), so a choice can be fitted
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
    with _sharing_designs():
        for name, (preset, setting) in candidates.items():
            if preset == "copy":
                prediction = second[0] + (first[1] - first[0])
            else:
                prediction = HybridTransfer(model, first[0], first[1], dt=dt, **setting).transfer(second[0])
            errors[name] = float(np.mean(rms(prediction - second[1]) / shown))
    return PriorChoice(*candidates[min(errors, key=errors.get)], errors)
