"""A zoo of procedural styles built by mechanisms other than the five landmark styles' Gaussians.

The five named styles (:mod:`lego.styles`) are sums of Gaussians around landmarks scaled by the eye
distance: the landmark field's own prior, so a transfer built on that field is flattered by them. The
zoo's families each deform a face by a different mechanism, so a method can be chosen on some
families and scored on the others (issue 31's protocol):

========== ==============================================================================================
family     mechanism
========== ==============================================================================================
lattice    free-form deformation: random offsets of a 4x4x4 Bernstein lattice over the face's bounding box
regions    each named region (eyes, nose, mouth, chin, ears, forehead) rescaled about its own centre,
           fading out smoothly over the region's own size
facets     a sculpted low-poly look: each vertex pulled onto the plane of its cell of a coarse Voronoi
           partition of the face (the cell's least-squares plane through its centroid)
smooth     the face's detail melted away: 6-14 rounds of Taubin smoothing, 1.5-2.5 times over
affine     the whole head scaled anisotropically and sheared about the point between the eyes
waves      three plane waves of displacement through space, wavelengths of 1.5-3 eye distances
landmarks  Gaussian bumps and scalings at landmarks (``lego.styles.random_style_warp``): today's kind
========== ==============================================================================================

Every family is a function of the face it is applied to, the style's ``strength`` (0 is the identity)
and its ``seed`` (the random draws, made first and the same for every face). All but ``landmarks``
work in the face's own frame (origin between the eyes, the eye distance as unit), so a style follows
the face: moving or scaling a face moves or scales its stylization with it
(``tests/test_style_zoo.py``). ``python benchmarks/style_zoo.py`` prints each family's size on both
heads and draws them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from lego.morphable import MorphableModel
from lego.styles import Anchors, random_style_warp

__all__ = ["ZooFamily", "FAMILIES", "zoo_style", "FACE_FRAME_FAMILIES"]


@dataclass(frozen=True)
class ZooFamily:
    """One family: ``displacement(model, verts (B, N, 3), origin (B, 1, 3), unit (B, 1, 1), g)`` in meters
    at strength 1, with every random draw made from ``g`` before any face-dependent step."""

    name: str
    summary: str
    displacement: Callable[..., Tensor]


def _bernstein3(s: Tensor) -> Tensor:
    """``(..., 4)`` cubic Bernstein weights of ``s`` in [0, 1]."""
    s = s.clamp(0.0, 1.0)[..., None]
    k = torch.arange(4, dtype=s.dtype, device=s.device)
    binom = torch.tensor([1.0, 3.0, 3.0, 1.0], dtype=s.dtype, device=s.device)
    return binom * s ** k * (1 - s) ** (3 - k)


def _lattice(model: MorphableModel, p: Tensor, origin: Tensor, unit: Tensor, g: torch.Generator) -> Tensor:
    offsets = torch.randn(4, 4, 4, 3, generator=g).to(p) * 0.15  # control-point offsets, eye distances
    q = (p - origin) / unit  # the face frame
    lo, hi = q.amin(-2, keepdim=True), q.amax(-2, keepdim=True)
    s = (q - lo) / (hi - lo).clamp_min(1e-9)  # the lattice spans the face's own bounding box
    bx, by, bz = _bernstein3(s[..., 0]), _bernstein3(s[..., 1]), _bernstein3(s[..., 2])
    return torch.einsum("...i,...j,...k,ijkd->...d", bx, by, bz, offsets) * unit


_ZOO_REGIONS = (("left_eye", "right_eye"), ("nose",), ("mouth",), ("chin",), ("left_ear", "right_ear"),
                ("forehead",))


def _regions(model: MorphableModel, p: Tensor, origin: Tensor, unit: Tensor, g: torch.Generator) -> Tensor:
    gains = 0.6 * (2 * torch.rand(len(_ZOO_REGIONS), generator=g) - 1)  # scale by 1 + gain, gain in +-0.6
    out = torch.zeros_like(p)
    for gain, names in zip(gains.tolist(), _ZOO_REGIONS):
        for name in names:
            if name not in model.regions:
                continue
            idx = model.regions[name].to(p.device)
            centre = p[..., idx, :].mean(-2, keepdim=True)
            radius = (p[..., idx, :] - centre).norm(dim=-1).square().mean(-1).sqrt()[..., None, None]
            fade = torch.exp(-(p - centre).square().sum(-1, keepdim=True) / (2 * (1.5 * radius) ** 2))
            out = out + gain * fade * (p - centre)
    return out


def _facets(model: MorphableModel, p: Tensor, origin: Tensor, unit: Tensor, g: torch.Generator) -> Tensor:
    sites = torch.rand(200, 3, generator=g).to(p) * 4 - 2  # Voronoi sites in the face frame, a 4-unit box
    q = (p - origin) / unit
    out = torch.zeros_like(p)
    for b in range(p.shape[0]):
        cell = torch.cdist(q[b], sites).argmin(-1)  # (N,)
        for c in torch.unique(cell).tolist():
            members = (cell == c).nonzero().squeeze(-1)
            if len(members) < 3:
                continue
            x = p[b, members]
            centre = x.mean(0)
            normal = torch.linalg.svd(x - centre, full_matrices=False).Vh[-1]  # the least-squares plane
            out[b, members] = -((x - centre) @ normal)[:, None] * normal
    # A cell that takes in two parts (an eyelid and the eyeball behind it) would fling one onto the
    # other's plane: each pull saturates smoothly at a tenth of the eye distance.
    reach = 0.1 * unit
    length = out.norm(dim=-1, keepdim=True)
    return out * (reach * torch.tanh(length / reach) / length.clamp_min(1e-12))


def _smooth(model: MorphableModel, p: Tensor, origin: Tensor, unit: Tensor, g: torch.Generator) -> Tensor:
    rounds = int(torch.randint(6, 15, (1,), generator=g))  # how far the detail melts, and how much of it
    gain = 1.5 + float(torch.rand(1, generator=g))
    f = model.faces.to(p.device)
    edges = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges = torch.cat([edges, edges.flip(1)])
    ones = torch.ones(len(edges), dtype=p.dtype, device=p.device)
    degree = torch.zeros(p.shape[-2], dtype=p.dtype, device=p.device).index_add_(0, edges[:, 0], ones)
    # The rim of an open surface (the neck's cut) stays put: its vertices have neighbours on one side only.
    key = torch.sort(edges[: len(edges) // 2], dim=1).values
    _, inverse, counts = torch.unique(key, dim=0, return_inverse=True, return_counts=True)
    rim_edges = key[counts[inverse] == 1]
    interior = torch.ones(p.shape[-2], dtype=p.dtype, device=p.device)
    interior[rim_edges.reshape(-1)] = 0.0
    x = p
    # Taubin's smoothing (a step toward the neighbours' mean, then a slightly larger one away): the
    # detail goes, the volume stays (plain Laplacian steps shrank the ears and the neck's rim 3-4 cm).
    for step in (0.5, -0.53) * rounds:
        mean = torch.zeros_like(x).index_add_(-2, edges[:, 0], x[..., edges[:, 1], :]) / degree[:, None]
        x = x + step * interior[:, None] * (mean - x)
    return (x - p) * gain
def _affine(model: MorphableModel, p: Tensor, origin: Tensor, unit: Tensor, g: torch.Generator) -> Tensor:
    m = 0.18 * (2 * torch.rand(3, 3, generator=g) - 1)  # scalings on the diagonal, shears off it
    return (p - origin) @ m.to(p).T


def _waves(model: MorphableModel, p: Tensor, origin: Tensor, unit: Tensor, g: torch.Generator) -> Tensor:
    direction = torch.nn.functional.normalize(torch.randn(3, 3, generator=g), dim=-1)  # one per wave
    wavelength = 1.5 + 1.5 * torch.rand(3, generator=g)  # eye distances
    phase = 2 * math.pi * torch.rand(3, generator=g)
    amplitude = torch.nn.functional.normalize(torch.randn(3, 3, generator=g), dim=-1) * 0.12
    q = (p - origin) / unit
    angle = 2 * math.pi * (q @ direction.to(p).T) / wavelength.to(p) + phase.to(p)  # (B, N, 3 waves)
    return torch.sin(angle) @ amplitude.to(p) * unit


def _landmarks(model: MorphableModel, p: Tensor, origin: Tensor, unit: Tensor, g: torch.Generator) -> Tensor:
    # random_style_warp draws every parameter first, so one generator state gives each face the same style.
    state = g.get_state()
    out = []
    for b in range(p.shape[0]):
        g.set_state(state)
        out.append(random_style_warp(model, p[b:b + 1], g)[0] - p[b])
    return torch.stack(out)


FAMILIES: dict[str, ZooFamily] = {f.name: f for f in (
    ZooFamily("lattice", "free-form deformation of a 4x4x4 lattice over the face's bounding box", _lattice),
    ZooFamily("regions", "each region rescaled about its own centre, fading out over its own size", _regions),
    ZooFamily("facets", "a sculpted low-poly look: vertices pulled onto the planes of coarse cells", _facets),
    ZooFamily("smooth", "the face's detail melted away by Taubin smoothing", _smooth),
    ZooFamily("affine", "the head scaled anisotropically and sheared about the point between the eyes", _affine),
    ZooFamily("waves", "three plane waves of displacement through space", _waves),
    ZooFamily("landmarks", "Gaussian bumps and scalings at landmarks, the named styles' own kind", _landmarks),
)}

#: The families defined in the face's own frame (they move and scale with the face).
FACE_FRAME_FAMILIES = ("lattice", "regions", "facets", "smooth", "affine", "waves")


def zoo_style(family: str, model: MorphableModel, verts: Tensor, *, strength: float = 1.0, seed: int = 0) -> Tensor:
    """A zoo style applied to faces in the model's topology.

    Args:
        family: one of :data:`FAMILIES`.
        verts: ``(N, 3)`` or ``(B, N, 3)`` meters, any identity and expression.
        strength: the displacement's gain (0: the face itself; 2: twice as strong).
        seed: the style's random draws; the same seed is the same style on every face.
    Returns:
        the stylized vertices, ``verts``' shape.
    Raises:
        ValueError: an unknown family, a non-finite strength, or meshes not in the model's topology.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown zoo family {family!r}; choose from {', '.join(FAMILIES)}")
    if not math.isfinite(float(strength)):
        raise ValueError(f"strength must be a finite number, got {strength!r}")
    verts = torch.as_tensor(verts, dtype=torch.float32)
    if verts.shape[-2:] != model.v_template.shape or verts.ndim not in (2, 3):
        raise ValueError(f"zoo styles take meshes in the model's topology {tuple(model.v_template.shape)}, "
                         f"got {tuple(verts.shape)}")
    p = verts if verts.ndim == 3 else verts[None]
    a = Anchors.of(model, p)
    origin, unit = (a.left_eye + a.right_eye) / 2, a.unit  # (B, 1, 3), (B, 1, 1)
    g = torch.Generator().manual_seed(int(seed))
    out = p + float(strength) * FAMILIES[family].displacement(model, p, origin, unit, g)
    return out if verts.ndim == 3 else out[0]
