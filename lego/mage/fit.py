"""Refine MAGE's latent on the input surface itself: a short fit that needs no correspondence.

MAGE predicts ``z`` in one pass; D_S is known and differentiable, so the
prediction can be polished by minimizing how far the input's points are from
the surface ``D_S(template; z)``, whatever the input's topology
(:func:`refine_latent`). This is not in the paper, whose MAGE is feed-forward
only; it is an option (``lego.mage.encode_face(..., refine_steps=...)``) and
the benchmark reports both.

The distance is point-to-plane against the nearest vertex of the current
reconstruction (found by a k-d tree each step, without gradient), which,
unlike the distance to the nearest vertex, is not biased by the template's
vertex spacing. Two directions:

* input -> reconstruction, for every input point (a face-mask crop is all inside the head);
* reconstruction -> input, only for reconstruction vertices that have an
  input point within ``coverage`` meters (so a mask does not pull the back
  of the head onto its rim).

A prior on ``(z - z0) / z_std`` keeps ``z`` near MAGE's prediction: the
surface distance cannot see the faces' sliding along themselves, which MAGE's
prediction fixes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor, nn

from lego.mesh import vertex_normals
from lego.utils import frozen

__all__ = ["refine_latent", "MAX_FIT_POINTS"]

#: At most this many input points take part (a random, seeded subset of larger inputs).
MAX_FIT_POINTS = 6000


def refine_latent(ds: nn.Module, model: Any, z0: Tensor, points: Any, *, steps: int = 60, lr: float = 0.02,
                  coverage: float = 0.004, prior: float = 1e-2, z_std: Tensor | None = None,
                  seed: int = 0) -> Tensor:
    """Polish a latent so that ``D_S(template; z)`` passes through ``points``.

    Args:
        ds: the frozen D_S; model: its morphable model (template and faces).
        z0: ``(1, Z)`` the starting latent (MAGE's prediction).
        points: ``(P, 3)`` meters in the head's frame: a mesh's vertices or a cloud.
        steps, lr: Adam steps and learning rate on ``z`` (latent units).
        coverage: meters; reconstruction vertices farther than this from every
            input point are not pulled (parts the input does not show).
        prior: weight of ``mean(((z - z0) / z_std)^2)`` (``z_std`` default: ones).
        seed: picks the subset of points for inputs over :data:`MAX_FIT_POINTS`.

    Returns:
        ``(1, Z)`` the refined latent (no gradient).
    """
    if steps < 0:
        raise ValueError(f"refine_latent: steps must be >= 0, got {steps}")
    z0 = z0.detach()
    if steps == 0:
        return z0
    device, dtype = z0.device, z0.dtype
    p = np.asarray(points.detach().cpu().numpy() if isinstance(points, Tensor) else points, dtype=np.float64)
    if len(p) > MAX_FIT_POINTS:
        p = p[np.random.default_rng(seed).choice(len(p), MAX_FIT_POINTS, replace=False)]
    target = torch.as_tensor(p, dtype=dtype, device=device)
    input_tree = cKDTree(p)
    faces = model.faces.to(device).long()
    scale = float(ds.scale)
    z = z0.clone().requires_grad_(True)
    optimizer = torch.optim.Adam([z], lr=lr)
    with frozen(ds):
        for _ in range(steps):
            recon = ds.deform_template(model, z)[0]
            normals = vertex_normals(recon, faces, validate=False)
            r_np = recon.detach().cpu().double().numpy()
            _, nearest_recon = cKDTree(r_np).query(p)
            dist_back, nearest_input = input_tree.query(r_np)
            i = torch.as_tensor(nearest_recon, device=device)
            forward = ((target - recon[i]) * normals[i]).sum(-1).square().mean()
            seen = torch.as_tensor(dist_back <= coverage, device=device)
            j = torch.as_tensor(nearest_input, device=device)
            back = ((recon - target[j]) * normals).sum(-1).square()
            back = (back * seen).sum() / seen.sum().clamp_min(1)
            loss = (forward + back) / scale ** 2
            if prior:
                std = torch.ones_like(z) if z_std is None else z_std.to(z)
                loss = loss + prior * ((z - z0) / std).square().mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    return z.detach()
