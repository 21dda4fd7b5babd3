"""Smooth non-3DMM shape warps: the named procedural styles and the random training warps.

Each named style is a smooth, non-linear warp of a face mesh in template
topology, anchored to the mesh's own landmarks (region centroids measured on
the mesh it is applied to), so it applies to *any* identity and expression of
the model: ``apply_style(name, FLAME(beta, psi))`` is the ground truth a
perfect stylization method would output for that face. They are deliberately
outside the model's linear span (``linear_fit_residual`` measures how far).
The stand-in for an artist's stylized exemplar.

``random_style_warp`` draws random warps of the same kind (Gaussian bumps and
landmark-anchored scalings, ``WarpConfig``): the "style" changes the tiny
image encoder is trained to notice (``lego.encoders.train``).

Both are built from one Gaussian-falloff toolkit (``gaussian_falloff``,
``radial_scaling``, ``gaussian_bumps``), with gains small enough that no warp
folds the surface. (``lego.heads.tiny`` has its own NumPy float64 falloff: it
generates the shipped head, whose numbers must not move.)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from lego.mesh import vertex_normals
from lego.morphable import MorphableModel

__all__ = [
    "gaussian_falloff", "radial_scaling", "gaussian_bumps", "ANCHOR_REGIONS", "Anchors", "big_eyed_cartoon",
    "long_nosed_goblin", "broad_ogre", "tall_alien", "sharp_chinned_elf", "Style", "STYLES", "STYLE_STRENGTHS",
    "apply_style",
    "linear_fit_residual", "WarpConfig", "random_style_warp",
]

# -- the Gaussian-falloff toolkit ------------------------------------------------------------------


def gaussian_falloff(p: Tensor, centre: Tensor, sigma: Tensor | float) -> Tensor:
    """``exp(-|p - centre|^2 / (2 sigma^2))``, keeping a trailing axis: ``(..., N, 1)``.

    Args:
        p: ``(..., N, 3)`` points, meters.
        centre: ``(..., 1, 3)`` (or anything broadcasting against ``p``), meters.
        sigma: the width, meters, broadcasting against ``(..., N, 1)``.
    """
    if not isinstance(sigma, Tensor):  # a tensor is used as given: promotion as in plain arithmetic
        sigma = torch.tensor(sigma, dtype=p.dtype, device=p.device)
    return torch.exp(-0.5 * (p - centre).square().sum(-1, keepdim=True) / sigma.square())


def radial_scaling(p: Tensor, centre: Tensor, sigma: Tensor | float, gain: Tensor | float) -> Tensor:
    """Displacement ``(..., N, 3)`` scaling space around ``centre`` by ``1 + gain`` at the
    centre, fading out over ``sigma`` (meters); no fold for ``|gain| < 2``."""
    return gain * gaussian_falloff(p, centre, sigma) * (p - centre)


def gaussian_bumps(p: Tensor, centres: Tensor, sigma: Tensor, amplitude: Tensor, directions: Tensor) -> Tensor:
    """The sum of K Gaussian displacement fields per mesh: ``(B, N, 3)`` meters.

    Args:
        p: ``(B, N, 3)`` points, meters.
        centres: ``(B, K, 3)`` bump centres, meters.
        sigma: ``(B, K)`` widths, meters.
        amplitude: ``(B, K)`` signed peak displacements, meters (0 switches a bump off).
        directions: ``(B, K, 3)`` unit directions of the displacements.
    """
    w = gaussian_falloff(p[:, :, None], centres[:, None], sigma[:, None, :, None])[..., 0]  # (B, N, K)
    return torch.einsum("bnk,bkd->bnd", w * amplitude[:, None], directions)


# -- the named styles ------------------------------------------------------------------------------


def _vec(p: Tensor, x: float, y: float, z: float) -> Tensor:
    """A ``(3,)`` vector (an offset, a direction or per-axis weights) in ``p``'s dtype and device."""
    return torch.tensor([x, y, z], dtype=p.dtype, device=p.device)


#: The regions whose centres ``Anchors`` measures (the nose tip is a landmark of its own).
ANCHOR_REGIONS = ("left_eye", "right_eye", "nose", "mouth", "chin", "forehead", "left_ear", "right_ear")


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
        """The landmarks on ``verts``; ``model`` must name the regions and a ``nose_tip`` landmark."""
        missing = [n for n in ANCHOR_REGIONS if n not in model.regions]
        if missing:
            raise ValueError(f"the named styles and the landmark field measure the regions {list(ANCHOR_REGIONS)}; "
                             f"model {model.name!r} lacks {missing} (pass regions= with vertex indices for them)")
        c = lambda name: model.region_centre(name, verts)[..., None, :]  # noqa: E731
        tip = verts[..., model.landmarks["nose_tip"], :][..., None, :]
        left, right = c("left_eye"), c("right_eye")
        unit = (left - right).norm(dim=-1, keepdim=True)
        return cls(left, right, c("nose"), tip, c("mouth"), c("chin"), c("forehead"), c("left_ear"),
                   c("right_ear"), unit)


def _ears_pointed(p: Tensor, a: Anchors, height: float, back: float) -> Tensor:
    """Pull the upper half of each ear up and back, more the higher the point: a tip."""
    out = torch.zeros_like(p)
    for ear in (a.left_ear, a.right_ear):
        w = gaussian_falloff(p, ear, 0.35 * a.unit)
        above = torch.relu(p[..., 1:2] - ear[..., 1:2]) / (0.4 * a.unit)
        out = out + w * above.square() * _vec(p, 0.0, height, -back) * a.unit
    return out


def big_eyed_cartoon(p: Tensor, a: Anchors) -> Tensor:
    """Huge eyes, a small nose, a rounder cranium (no strengths: it reads at its one size on every head)."""
    d = radial_scaling(p, a.left_eye, 0.36 * a.unit, 1.3) + radial_scaling(p, a.right_eye, 0.36 * a.unit, 1.3)
    d = d + radial_scaling(p, a.nose, 0.3 * a.unit, -0.5)
    # softplus, not relu: a kink in the gain would crease the forehead.
    top = 0.3 * torch.nn.functional.softplus((p[..., 1:2] - a.forehead[..., 1:2] + 0.2 * a.unit) / (0.3 * a.unit))
    return d + 0.4 * top * (p - a.forehead) * _vec(p, 1.0, 0.6, 0.3)


def long_nosed_goblin(p: Tensor, a: Anchors, nose: float = 1.0, root: float = 0.0, ears: float = 1.0) -> Tensor:
    """A long, drooping, pointed nose and pointed ears.

    Strengths: ``nose`` scales the nose's growth, which starts ``root`` eye distances behind the
    nose region's centre (a real nose's centre sits close to its tip); ``ears`` the ears' tips.
    """
    w = gaussian_falloff(p, a.nose_tip, 0.45 * a.unit)
    forward = torch.relu(p[..., 2:3] - (a.nose[..., 2:3] - root * a.unit)) / (0.3 * a.unit)  # grows toward the tip
    d = nose * w * forward.square() * _vec(p, 0.0, -0.12, 0.35) * a.unit
    return d + _ears_pointed(p, a, height=0.55 * ears, back=0.35 * ears)


def broad_ogre(p: Tensor, a: Anchors, jaw: float = 1.0, brow: float = 1.0) -> Tensor:
    """A wide, heavy jaw, a jutting brow and small eyes (strengths ``jaw`` and ``brow``)."""
    d = torch.zeros_like(p)
    for s in (1.0, -1.0):  # heavy jaw corners bulging out and down
        corner = a.mouth + _vec(p, 0.75 * s, -0.45, -0.55) * a.unit
        d = d + jaw * gaussian_falloff(p, corner, 0.38 * a.unit) * _vec(p, 0.22 * s, -0.08, 0.0) * a.unit
    centre = 0.5 * (a.left_eye + a.right_eye) + _vec(p, 0.0, 1.0, 0.6) * 0.35 * a.unit
    d = d + brow * gaussian_falloff(p, centre, 0.45 * a.unit) * _vec(p, 0.0, 0.0, 0.16) * a.unit
    d = d + radial_scaling(p, a.left_eye, 0.3 * a.unit, -0.4) + radial_scaling(p, a.right_eye, 0.3 * a.unit, -0.4)
    # A flat, broad nose: widen only across, more at the base than at the bridge.
    base = a.nose_tip + _vec(p, 0.0, -0.1, -0.25) * a.unit
    across = (p - base) * _vec(p, 1.0, 0.0, -0.5)
    return d + 0.7 * gaussian_falloff(p, base, 0.3 * a.unit) * across


def tall_alien(p: Tensor, a: Anchors) -> Tensor:
    """A tall, bulbous cranium, large eyes and a narrow chin."""
    top = torch.relu(p[..., 1:2] - a.forehead[..., 1:2] + 0.3 * a.unit) / a.unit
    d = top.square() * _vec(p, 0.0, 0.5, -0.12) * a.unit
    crown = a.forehead + _vec(p, 0.0, 0.9, -1.2) * a.unit
    d = d + gaussian_falloff(p, crown, 0.6 * a.unit) * _vec(p, 0.0, 0.2, -0.15) * a.unit
    d = d + radial_scaling(p, a.left_eye, 0.3 * a.unit, 0.9) + radial_scaling(p, a.right_eye, 0.3 * a.unit, 0.9)
    below = torch.sigmoid((a.mouth[..., 1:2] - p[..., 1:2]) / (0.12 * a.unit))
    narrow = (p - a.chin) * _vec(p, -0.45, 0.0, 0.0)
    return d + below * gaussian_falloff(p, a.chin, 0.8 * a.unit) * narrow


def sharp_chinned_elf(p: Tensor, a: Anchors, chin: float = 1.0, ears: float = 1.0) -> Tensor:
    """A long pointed chin, tall pointed ears and high cheekbones (strengths ``chin`` and ``ears``)."""
    w = gaussian_falloff(p, a.chin, 0.45 * a.unit)
    down = torch.relu(a.mouth[..., 1:2] - p[..., 1:2]) / (0.6 * a.unit)
    d = chin * w * down.square() * _vec(p, 0.0, -0.12, 0.1) * a.unit
    d = d + w * (p - a.chin) * _vec(p, -0.25, 0.0, 0.0)
    d = d + _ears_pointed(p, a, height=0.65 * ears, back=0.2 * ears)
    for s, eye in ((1.0, a.left_eye), (-1.0, a.right_eye)):
        cheek = eye + _vec(p, 0.2 * s, -0.45, 0.0) * a.unit
        d = d + gaussian_falloff(p, cheek, 0.3 * a.unit) * _vec(p, 0.1 * s, 0.06, 0.05) * a.unit
    return d


@dataclass(frozen=True)
class Style:
    name: str
    description: str
    displacement: Callable[..., Tensor]  # (p, anchors, **strengths) -> displacement


STYLES: dict[str, Style] = {s.name: s for s in (
    Style("cartoon", "big-eyed cartoon: huge eyes, small nose, round cranium", big_eyed_cartoon),
    Style("goblin", "long-nosed goblin: long drooping nose, pointed ears", long_nosed_goblin),
    Style("ogre", "broad ogre: wide heavy jaw, jutting brow, small eyes", broad_ogre),
    Style("alien", "tall-craniumed alien: tall cranium, large eyes, narrow chin", tall_alien),
    Style("elf", "sharp-chinned elf: pointed chin, tall pointed ears, high cheekbones", sharp_chinned_elf),
)}


#: Each style's strengths on a head whose proportions the defaults (the tiny head's) under-read, by
#: the model's name. A real face (ICT) has a shorter nose, smaller ears and a flatter jaw than the
#: procedural head, so the same gains move it 1 to 2 mm and the style is hard to see; these make
#: each style as readable on it (README's "The five styles on the ICT head" gives the sizes).
STYLE_STRENGTHS: dict[str, dict[str, dict[str, float]]] = {
    "ict-face-model-light": {
        "goblin": {"nose": 1.3, "root": 0.2, "ears": 2.2},
        "ogre": {"jaw": 2.0, "brow": 1.8},
        "elf": {"chin": 2.2, "ears": 2.6},
    },
}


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
        raise ValueError(f"style needs meshes in template topology {tuple(model.v_template.shape)}, "
                         f"got {tuple(verts.shape)}")
    strengths = STYLE_STRENGTHS.get(model.name, {}).get(name, {})
    return verts + STYLES[name].displacement(verts, Anchors.of(model, verts), **strengths)


def linear_fit_residual(model: MorphableModel, source: Tensor, stylized: Tensor) -> float:
    """How far a stylization is beyond the 3DMM: ``|r| / |d|`` where ``d = stylized - source``
    and ``r`` is what the least-squares fit of ``d`` by the identity+expression basis leaves."""
    d = (stylized - source).reshape(-1).double()
    basis = model.shapedirs.reshape(-1, model.shapedirs.shape[2]).double()
    coef = torch.linalg.lstsq(basis, d[:, None]).solution
    return float((d - (basis @ coef)[:, 0]).norm() / d.norm())


# -- random "style" warps (training the image encoder) ---------------------------------------------

# Regions a stylization changes; the neck is left alone (it is cut off in most views).
_WARP_REGIONS = ("face", "forehead", "nose", "left_eye", "right_eye", "mouth", "chin", "left_cheek",
                 "right_cheek", "left_ear", "right_ear")
# Landmarks scaled by landmark-anchored warps; pairs are scaled together (styles are symmetric).
_SCALE_ANCHORS = (("left_eye", "right_eye"), ("nose",), ("mouth",), ("chin",), ("left_ear", "right_ear"),
                  ("forehead",), ("left_cheek", "right_cheek"))


@dataclass(frozen=True)
class WarpConfig:
    """Random smooth non-3DMM warps (meters): Gaussian RBF bumps plus landmark-anchored scalings.

    Each warp sums ``bumps`` Gaussian displacement fields (peak ``amplitude``,
    width ``radius``, around random surface points of the face, half of them
    mirrored across x = 0) and, with probability ``scale_prob`` each, up to
    ``scalings`` landmark-anchored scalings by ``1 + gain`` fading out over
    ``scale_radius``. Widths are kept at least 1.3x the amplitude so that no
    bump folds the surface.
    """

    bumps: tuple[int, int] = (1, 4)
    amplitude: tuple[float, float] = (0.005, 0.02)
    radius: tuple[float, float] = (0.015, 0.04)
    mirror_prob: float = 0.5
    normal_weight: float = 0.7
    scalings: int = 2
    scale_prob: float = 0.5
    gain: tuple[float, float] = (-0.4, 0.8)
    scale_radius: tuple[float, float] = (0.015, 0.03)

    def __post_init__(self) -> None:
        if not 0 <= self.bumps[0] <= self.bumps[1] or self.scalings < 0:
            raise ValueError(f"bumps must be 0 <= lo <= hi and scalings >= 0, got {self.bumps}, {self.scalings}")
        for name in ("amplitude", "radius", "scale_radius"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi or (name != "amplitude" and lo <= 0):
                raise ValueError(f"{name} must be an increasing (lo, hi) of positive meters, got {(lo, hi)}")
        if self.gain[0] <= -1 or self.gain[0] > self.gain[1]:
            raise ValueError(f"gain must be (lo, hi) with -1 < lo <= hi (1 + gain is a scale), got {self.gain}")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "WarpConfig":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _uniform(lo: float, hi: float, shape: tuple[int, ...], g: torch.Generator) -> Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=g)


def random_style_warp(model: MorphableModel, verts: Tensor, generator: torch.Generator,
                      config: WarpConfig = WarpConfig()) -> Tensor:
    """Randomly warp meshes in template topology with smooth non-3DMM displacements.

    Args:
        model: the ``MorphableModel`` (faces, regions, landmarks).
        verts: ``(B, N, 3)`` meters.
        generator: CPU generator; the warp is a function of its state only.
    Returns:
        ``(B, N, 3)`` warped vertices (each mesh gets its own random warp).
    """
    if verts.ndim != 3 or verts.shape[1:] != model.v_template.shape:
        raise ValueError(f"verts must be (B, {model.n_verts}, 3), got {tuple(verts.shape)}")
    b, dev = verts.shape[0], verts.device
    g = generator
    # Every draw first, on the CPU generator, in a fixed order: the warp depends on its state only.
    pool = torch.unique(torch.cat([model.regions[r] for r in _WARP_REGIONS if r in model.regions]).cpu())
    k_max = config.bumps[1]
    n_bumps = torch.randint(config.bumps[0], config.bumps[1] + 1, (b,), generator=g)
    active = (torch.arange(k_max)[None] < n_bumps[:, None]).float()  # (B, K)
    centre_idx = pool[torch.randint(len(pool), (b, k_max), generator=g)]
    amp = _uniform(*config.amplitude, (b, k_max), g) * torch.where(torch.rand(b, k_max, generator=g) < 0.5, -1.0, 1.0)
    sigma = torch.maximum(_uniform(*config.radius, (b, k_max), g), 1.3 * amp.abs())
    rand_dir = F.normalize(torch.randn(b, k_max, 3, generator=g), dim=-1)
    mirror = (torch.rand(b, k_max, generator=g) < config.mirror_prob).float()
    n_scale = config.scalings
    which = torch.randint(len(_SCALE_ANCHORS), (b, n_scale), generator=g)
    on = (torch.rand(b, n_scale, generator=g) < config.scale_prob).float()
    gain = _uniform(*config.gain, (b, n_scale), g)
    s_sigma = _uniform(*config.scale_radius, (b, n_scale), g)

    p = verts
    normals = vertex_normals(p, model.faces.to(dev))  # (B, N, 3)
    bi = torch.arange(b)[:, None]
    c = p[bi, centre_idx.to(dev)]  # (B, K, 3)
    nc = normals[bi, centre_idx.to(dev)]
    direction = F.normalize(config.normal_weight * nc + (1 - config.normal_weight) * rand_dir.to(dev), dim=-1)
    amp, sigma, active, mirror = amp.to(dev), sigma.to(dev), active.to(dev), mirror.to(dev)
    flip = torch.tensor([-1.0, 1.0, 1.0], device=dev)
    disp = (gaussian_bumps(p, c, sigma, amp * active, direction)
            + gaussian_bumps(p, c * flip, sigma, amp * (active * mirror), direction * flip))
    for j in range(n_scale):
        for r, names in enumerate(_SCALE_ANCHORS):
            sel = ((which[:, j] == r).float() * on[:, j]).to(dev)  # (B,)
            if not bool(sel.any()):
                continue
            for name in names:
                if name not in model.regions:
                    continue
                centre = model.region_centre(name, p)[:, None]  # (B, 1, 3)
                s = s_sigma[:, j].to(dev)[:, None, None]
                disp = disp + radial_scaling(p, centre, s, (gain[:, j].to(dev) * sel)[:, None, None])
    return p + disp
