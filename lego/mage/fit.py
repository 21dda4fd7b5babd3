"""Refine MAGE's latent on the input surface itself: a short fit that needs no correspondence.

MAGE predicts ``z`` in one pass; D_S is known and differentiable, so the
prediction can be polished by minimizing how far the input's points are from
the surface ``D_S(template; z)``, whatever the input's topology
(:func:`refine_latent`). This is not in the paper, whose MAGE is feed-forward
only. ``lego.stylize.Stylizer`` (and so ``lego stylize``) refines by default
(``refine_steps``; 0 gives MAGE alone), and ``benchmarks/mage_quality.py``
reports both.

Two distances, in two directions:

* input -> reconstruction, for every input point (a face-mask crop is all
  inside the head): the full distance to its closest point on the
  reconstruction's triangles, re-matched every ``match_every`` steps;
* reconstruction -> input, point-to-plane against the nearest input point, only
  for reconstruction vertices that have an input point within ``coverage``
  meters (so a mask does not pull the back of the head onto its rim).

The closest *point* matters: the distance to the nearest reconstruction
*vertex* is biased by the template's vertex spacing, and with it a Loop-2 mesh
stopped at 0.84 mm where the closest point reaches 0.41 mm; so does re-matching
often: a face-mask crop reached 0.69 mm re-matched every 5 steps, 0.46 mm every
2 (4 held-out faces each).

The learning rate decays to 0 on a half cosine. At a constant rate Adam
overshoots once the fit is close: on the 12,000-step D_S, 250 constant steps at
lr 0.05 ended at 0.34 mm on template meshes after passing 0.19 mm at step 150,
and the loss rose with the error; decayed, the same steps end at 0.19 mm.

The fit starts at MAGE's prediction. An optional prior on ``(z - z0) / z_std``
holds ``z`` near it; it is off by default: measured on 4 held-out template
meshes, a prior of 1e-2 with 60 steps at lr 0.02 (the first version) left
1.58 mm where free steps at lr 0.05 reach 0.33 mm. ``benchmarks/mage_quality.py``
gives the figures of the default for every input kind.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor, nn

from lego.mesh import vertex_normals
from lego.morphable import MorphableModel
from lego.remesh import OneRingClosestPoint, closest_point
from lego.utils import frozen

__all__ = ["refine_latent", "fit_residual_mm", "at_most", "MAX_FIT_POINTS", "DEFAULT_REFINE_STEPS", "DEFAULT_REFINE_LR",
           "MAX_FIT_RESIDUAL_MM"]

#: At most this many input points take part (a random, seeded subset of larger inputs).
MAX_FIT_POINTS = 6000
#: Adam steps of a refinement (the learning rate decays to 0 over them). Measured on 4 held-out
#: neutral faces: 100 steps left 0.22 / 0.33 / 0.56 mm (template / simplified / crop), 150 steps
#: 0.20 / 0.31 / 0.37 mm, 250 steps 0.19 / 0.31 / 0.31 mm for two thirds more time.
DEFAULT_REFINE_STEPS = 150
#: Adam's learning rate of a refinement, in z's units: the tiny head's D_S. A D_S of wider codes
#: takes smaller steps (``lego.assets.Head.refine_lr``: the ICT head's 0.01, measured below).
DEFAULT_REFINE_LR = 0.02


#: A refined fit whose surface lies farther than this (RMS, mm) from the face's points is refused
#: (``lego.stylize.Stylizer.max_fit_mm``): the face is not in the head's frame. Measured by
#: ``benchmarks/frame_check.py`` on the ICT head: held-out faces in four forms (the mesh, a 1.5k
#: decimation, a noisy 3k cloud, the face region alone) lie 0.44-1.09 mm from their fit, faces with all
#: 100 of ICT's identity modes 0.61-1.16 mm; turned 90 or 180 degrees or facing backwards 2.40-10.5 mm
#: (47 of 48 refused), turned 15-30 degrees 1.26-5.85 mm (26 of 32 refused).
MAX_FIT_RESIDUAL_MM = 2.5


def at_most(points: Any, n: int, seed: int = 0) -> np.ndarray:
    """``points (P, 3)`` as float64 numpy, or a seeded subset of ``n`` of them when there are more."""
    p = np.asarray(points.detach().cpu().numpy() if isinstance(points, Tensor) else points, dtype=np.float64)
    return p[np.random.default_rng(seed).choice(len(p), n, replace=False)] if len(p) > n else p


def fit_residual_mm(ds: nn.Module, model: MorphableModel, z: Tensor, points: Any, *,
                    max_points: int = 1000, seed: int = 0) -> float:
    """RMS distance, mm, of ``points (P, 3)`` (meters; a seeded subset of at most ``max_points``) from
    the surface ``D_S(template; z)``: exact closest points on its triangles."""
    p = at_most(points, max_points, seed)
    with torch.no_grad():
        recon = ds.deform_template(model, z)[0].detach().cpu().double().numpy()
    distance = closest_point(recon, model.faces.cpu().numpy(), p)[3]
    return float(np.sqrt(np.mean(distance ** 2)) * 1000)


def _checked_refine_arguments(steps: int, match_every: int, max_points: int, trim: float, z0: Tensor,
                              points: Any) -> np.ndarray:
    """``points`` as a float64 ``(P, 3)`` array, after every check of :func:`refine_latent`'s arguments."""
    if steps < 0:
        raise ValueError(f"refine_latent: steps must be >= 0, got {steps}")
    if not (math.isfinite(trim) and trim >= 0):
        raise ValueError(f"refine_latent: trim must be a finite number >= 0 (0: off), got {trim!r}")
    if match_every < 1 or max_points < 3:
        raise ValueError(f"refine_latent: match_every must be >= 1 and max_points >= 3, got {match_every} and "
                         f"{max_points}")
    if z0.ndim != 2 or len(z0) != 1:
        raise ValueError(f"refine_latent: z0 must be one latent (1, Z), got shape {tuple(z0.shape)}")
    p = np.asarray(points.detach().cpu().numpy() if isinstance(points, Tensor) else points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ValueError(f"refine_latent: points must be a (P, 3) array with P >= 3, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("refine_latent: points contain NaN or infinite values")
    return p


def refine_latent(ds: nn.Module, model: MorphableModel, z0: Tensor, points: Any, *,
                  steps: int = DEFAULT_REFINE_STEPS, lr: float = DEFAULT_REFINE_LR, match_every: int = 2,
                  coverage: float = 0.004, prior: float = 0.0, z_std: Tensor | None = None,
                  seed: int = 0, max_points: int = MAX_FIT_POINTS, trim: float = 0.0) -> Tensor:
    """Polish a latent so that ``D_S(template; z)`` passes through ``points``.

    Args:
        ds: the frozen D_S; model: its morphable model (template and faces).
        z0: ``(1, Z)`` the starting latent (MAGE's prediction).
        points: ``(P, 3)`` meters in the head's frame: a mesh's vertices or a cloud.
            A mesh's faces are not needed: only its vertices are fitted (a coarse
            mesh's triangles cut chords inside the surface, so sampling them
            misleads: measured, 0.54 mm became 1.30 mm on the 25 % simplification).
        steps, lr: Adam steps, and the learning rate on ``z`` (latent units) at
            the first; it decays to 0 over the steps on a half cosine.
        match_every: steps between recomputing each point's closest point on
            the reconstruction (:class:`~lego.remesh.OneRingClosestPoint`).
        coverage: meters; reconstruction vertices farther than this from every
            input point are not pulled (parts the input does not show).
        prior: weight of ``mean(((z - z0) / z_std)^2)`` (``z_std`` default: ones).
        seed: picks the subset of points for inputs over ``max_points``.
        max_points: at most this many input points take part (default :data:`MAX_FIT_POINTS`).
        trim: when > 0, an input point farther from the reconstruction than ``trim`` times the median
            point's distance (measured at each match) is left out of the pull toward the points: a
            scan's outliers and stray parts (0: every point pulls).

    Returns:
        ``(1, Z)`` the refined latent (no gradient).

    Raises:
        ValueError: negative steps, ``match_every < 1``, a ``z0`` that is not
            ``(1, Z)``, points that are not a finite ``(P, 3)`` array with ``P >= 3``,
            a ``trim`` that is not a finite number >= 0.
    """
    p = _checked_refine_arguments(steps, match_every, max_points, trim, z0, points)
    z0 = z0.detach()
    if steps == 0:
        return z0
    device, dtype = z0.device, z0.dtype
    p = at_most(p, max_points, seed)
    target = torch.as_tensor(p, dtype=dtype, device=device)
    input_tree = cKDTree(p)
    template_faces_np = model.faces.cpu().numpy().astype(np.int64)
    template_faces = torch.as_tensor(template_faces_np, device=device)
    matcher = OneRingClosestPoint(template_faces_np, len(model.v_template))
    scale = float(ds.scale)
    z = z0.clone().requires_grad_(True)
    adam = _Adam(z, lr)
    std = (torch.ones_like(z) if z_std is None else z_std.to(z)) if prior else None
    with frozen(ds), torch.enable_grad():  # callers may be inside no_grad (evaluation)
        for step in range(steps):
            recon = ds.deform_template(model, z)[0]
            r_np = recon.detach().cpu().double().numpy()
            if step % match_every == 0:  # which triangle, where on it: held fixed between matches
                _, face_id, bary, _ = matcher.query(r_np, p)
                corners = template_faces[torch.as_tensor(face_id, device=device)]
                weights = torch.as_tensor(bary, dtype=dtype, device=device)[..., None]
                pulled = None
                if trim:
                    gap = np.linalg.norm(p - (r_np[template_faces_np[face_id]] * bary[..., None]).sum(1), axis=1)
                    pulled = torch.as_tensor(gap <= trim * np.median(gap), device=device)
            on_surface = (recon[corners] * weights).sum(1)
            squared = (target - on_surface).square().sum(-1)
            forward = squared.mean() if pulled is None else (squared * pulled).sum() / pulled.sum().clamp_min(1)
            normals = vertex_normals(recon, template_faces, validate=False)
            # Every step: held between matches, a 2k decimation ended 0.72 mm off, not 0.62 (ICT, 75 steps).
            dist_back, nearest_input = input_tree.query(r_np)
            seen = torch.as_tensor(dist_back <= coverage, device=device)
            back = ((recon - target[torch.as_tensor(nearest_input, device=device)]) * normals).sum(-1).square()
            back = (back * seen).sum() / seen.sum().clamp_min(1)
            loss = (forward + back) / scale ** 2
            if prior:
                loss = loss + prior * ((z - z0) / std).square().mean()
            (grad,) = torch.autograd.grad(loss, z)
            adam.lr = 0.5 * lr * (1.0 + math.cos(math.pi * step / steps))
            adam.step(grad)
    return z.detach()


class _Adam:
    """Adam (Kingma & Ba 2015, torch's defaults) on the one latent tensor.

    Written out because constructing the first ``torch.optim`` optimizer of a
    process imports ``torch._dynamo``: measured 1.5-3.5 s, as long as the whole
    fit, and ``lego stylize`` runs one fit per process. Equal to ``torch.optim.Adam``
    to float rounding (``tests/test_mage_files.py``).
    """

    def __init__(self, x: Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.x, self.lr, self.betas, self.eps, self.t = x, lr, betas, eps, 0
        self.m, self.v = torch.zeros_like(x), torch.zeros_like(x)

    @torch.no_grad()
    def step(self, grad: Tensor) -> None:
        b1, b2 = self.betas
        self.t += 1
        self.m.mul_(b1).add_(grad, alpha=1 - b1)
        self.v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        v_hat = (self.v / (1 - b2 ** self.t)).sqrt_().add_(self.eps)
        self.x.addcdiv_(self.m, v_hat, value=-self.lr / (1 - b1 ** self.t))
