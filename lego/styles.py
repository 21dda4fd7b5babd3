"""Named procedural styles: the stand-in for an artist's stylized exemplar.

Each style is a smooth, non-linear warp of a face mesh in template topology,
anchored to the mesh's own landmarks (region centroids measured on the mesh it
is applied to), so it applies to *any* identity and expression of the model:
``apply_style(name, FLAME(beta, psi))`` is the ground truth a perfect
stylization method would output for that face. The warps are built from
Gaussian falloffs around the anchors, with gains small enough that no warp
folds the surface, and they are deliberately outside the model's linear span
(``linear_fit_residual`` measures how far).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from lego.morphable import MorphableModel


@dataclass(frozen=True)
class Anchors:
    """Landmarks measured on the mesh being stylized, ``(..., 3)`` meters each."""

    left_eye: Tensor
    right_eye: Tensor
    nose: Tensor
    nose_tip: Tensor
    mouth: Tensor
    chin: Tensor
    forehead: Tensor
    left_ear: Tensor
    right_ear: Tensor
    unit: Tensor  # (..., 1, 1) the eye distance: radii scale with the face

    @classmethod
    def of(cls, model: MorphableModel, verts: Tensor) -> "Anchors":
        c = lambda name: model.region_centre(name, verts)[..., None, :]  # noqa: E731
        tip = verts[..., model.landmarks["nose_tip"], :][..., None, :]
        left, right = c("left_eye"), c("right_eye")
        unit = (left - right).norm(dim=-1, keepdim=True)
        return cls(left, right, c("nose"), tip, c("mouth"), c("chin"), c("forehead"), c("left_ear"),
                   c("right_ear"), unit)


def _gauss(p: Tensor, centre: Tensor, sigma: Tensor) -> Tensor:
    """``(..., N, 1)`` Gaussian falloff around ``centre (..., 1, 3)``."""
    return torch.exp(-0.5 * (p - centre).square().sum(-1, keepdim=True) / sigma.square())


def _radial(p: Tensor, centre: Tensor, sigma: Tensor, gain: float) -> Tensor:
    """Scale space around ``centre`` by ``1 + gain`` at the centre, fading out (no fold for |gain| < 2)."""
    return gain * _gauss(p, centre, sigma) * (p - centre)


def _ears_pointed(p: Tensor, a: Anchors, height: float, back: float) -> Tensor:
    """Pull the upper half of each ear up and back, more the higher the point: a tip."""
    out = torch.zeros_like(p)
    for ear in (a.left_ear, a.right_ear):
        w = _gauss(p, ear, 0.35 * a.unit)
        above = torch.relu(p[..., 1:2] - ear[..., 1:2]) / (0.4 * a.unit)
        out = out + w * above.square() * torch.tensor([0.0, height, -back], dtype=p.dtype, device=p.device) * a.unit
    return out


def big_eyed_cartoon(p: Tensor, a: Anchors) -> Tensor:
    """Huge eyes, a small nose, a rounder cranium."""
    d = _radial(p, a.left_eye, 0.36 * a.unit, 1.3) + _radial(p, a.right_eye, 0.36 * a.unit, 1.3)
    d = d + _radial(p, a.nose, 0.3 * a.unit, -0.5)
    # softplus, not relu: a kink in the gain would crease the forehead.
    top = 0.3 * torch.nn.functional.softplus((p[..., 1:2] - a.forehead[..., 1:2] + 0.2 * a.unit) / (0.3 * a.unit))
    return d + 0.4 * top * (p - a.forehead) * torch.tensor([1.0, 0.6, 0.3], dtype=p.dtype, device=p.device)


def long_nosed_goblin(p: Tensor, a: Anchors) -> Tensor:
    """A long, drooping, pointed nose and pointed ears."""
    w = _gauss(p, a.nose_tip, 0.45 * a.unit)
    forward = torch.relu(p[..., 2:3] - a.nose[..., 2:3]) / (0.3 * a.unit)  # grows toward the tip
    d = w * forward.square() * torch.tensor([0.0, -0.12, 0.35], dtype=p.dtype, device=p.device) * a.unit
    return d + _ears_pointed(p, a, height=0.55, back=0.35)


def broad_ogre(p: Tensor, a: Anchors) -> Tensor:
    """A wide, heavy jaw, a jutting brow and small eyes."""
    d = torch.zeros_like(p)
    for s in (1.0, -1.0):  # heavy jaw corners bulging out and down
        corner = a.mouth + torch.tensor([0.75 * s, -0.45, -0.55], dtype=p.dtype, device=p.device) * a.unit
        d = d + _gauss(p, corner, 0.38 * a.unit) * torch.tensor([0.22 * s, -0.08, 0.0], dtype=p.dtype, device=p.device) * a.unit
    brow = 0.5 * (a.left_eye + a.right_eye) + torch.tensor([0.0, 1.0, 0.6], dtype=p.dtype, device=p.device) * 0.35 * a.unit
    d = d + _gauss(p, brow, 0.45 * a.unit) * torch.tensor([0.0, 0.0, 0.16], dtype=p.dtype, device=p.device) * a.unit
    d = d + _radial(p, a.left_eye, 0.3 * a.unit, -0.4) + _radial(p, a.right_eye, 0.3 * a.unit, -0.4)
    # A flat, broad nose: widen only across, more at the base than at the bridge.
    base = a.nose_tip + torch.tensor([0.0, -0.1, -0.25], dtype=p.dtype, device=p.device) * a.unit
    across = (p - base) * torch.tensor([1.0, 0.0, -0.5], dtype=p.dtype, device=p.device)
    return d + 0.7 * _gauss(p, base, 0.3 * a.unit) * across


def tall_alien(p: Tensor, a: Anchors) -> Tensor:
    """A tall, bulbous cranium, large eyes and a narrow chin."""
    top = torch.relu(p[..., 1:2] - a.forehead[..., 1:2] + 0.3 * a.unit) / a.unit
    d = top.square() * torch.tensor([0.0, 0.5, -0.12], dtype=p.dtype, device=p.device) * a.unit
    crown = a.forehead + torch.tensor([0.0, 0.9, -1.2], dtype=p.dtype, device=p.device) * a.unit
    d = d + _gauss(p, crown, 0.6 * a.unit) * torch.tensor([0.0, 0.2, -0.15], dtype=p.dtype, device=p.device) * a.unit
    d = d + _radial(p, a.left_eye, 0.3 * a.unit, 0.9) + _radial(p, a.right_eye, 0.3 * a.unit, 0.9)
    below = torch.sigmoid((a.mouth[..., 1:2] - p[..., 1:2]) / (0.12 * a.unit))
    narrow = (p - a.chin) * torch.tensor([-0.45, 0.0, 0.0], dtype=p.dtype, device=p.device)
    return d + below * _gauss(p, a.chin, 0.8 * a.unit) * narrow


def sharp_chinned_elf(p: Tensor, a: Anchors) -> Tensor:
    """A long pointed chin, tall pointed ears and high cheekbones."""
    w = _gauss(p, a.chin, 0.45 * a.unit)
    down = torch.relu(a.mouth[..., 1:2] - p[..., 1:2]) / (0.6 * a.unit)
    d = w * down.square() * torch.tensor([0.0, -0.12, 0.1], dtype=p.dtype, device=p.device) * a.unit
    d = d + w * (p - a.chin) * torch.tensor([-0.25, 0.0, 0.0], dtype=p.dtype, device=p.device)
    d = d + _ears_pointed(p, a, height=0.65, back=0.2)
    for s, eye in ((1.0, a.left_eye), (-1.0, a.right_eye)):
        cheek = eye + torch.tensor([0.2 * s, -0.45, 0.0], dtype=p.dtype, device=p.device) * a.unit
        d = d + _gauss(p, cheek, 0.3 * a.unit) * torch.tensor([0.1 * s, 0.06, 0.05], dtype=p.dtype, device=p.device) * a.unit
    return d


@dataclass(frozen=True)
class Style:
    name: str
    description: str
    displacement: Callable[[Tensor, Anchors], Tensor]


STYLES: dict[str, Style] = {s.name: s for s in (
    Style("cartoon", "big-eyed cartoon: huge eyes, small nose, round cranium", big_eyed_cartoon),
    Style("goblin", "long-nosed goblin: long drooping nose, pointed ears", long_nosed_goblin),
    Style("ogre", "broad ogre: wide heavy jaw, jutting brow, small eyes", broad_ogre),
    Style("alien", "tall-craniumed alien: tall cranium, large eyes, narrow chin", tall_alien),
    Style("elf", "sharp-chinned elf: pointed chin, tall pointed ears, high cheekbones", sharp_chinned_elf),
)}


def apply_style(name: str, model: MorphableModel, verts: Tensor) -> Tensor:
    """The ground-truth stylization of meshes in template topology.

    Args:
        name: one of ``STYLES``.
        verts: ``(N, 3)`` or ``(B, N, 3)`` meters (any identity, expression, pose).
    Returns:
        the stylized vertices, same shape.
    """
    if name not in STYLES:
        raise ValueError(f"unknown style {name!r}; choose from {sorted(STYLES)}")
    verts = torch.as_tensor(verts, dtype=torch.float32)
    if verts.shape[-2:] != model.v_template.shape:
        raise ValueError(f"style needs meshes in template topology {tuple(model.v_template.shape)}, got {tuple(verts.shape)}")
    return verts + STYLES[name].displacement(verts, Anchors.of(model, verts))


def linear_fit_residual(model: MorphableModel, source: Tensor, stylized: Tensor) -> float:
    """How far a stylization is beyond the 3DMM: ``|r| / |d|`` where ``d = stylized - source``
    and ``r`` is what the least-squares fit of ``d`` by the identity+expression basis leaves."""
    d = (stylized - source).reshape(-1).double()
    basis = model.shapedirs.reshape(-1, model.shapedirs.shape[2]).double()
    coef = torch.linalg.lstsq(basis, d[:, None]).solution
    return float((d - (basis @ coef)[:, 0]).norm() / d.norm())
