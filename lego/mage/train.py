"""Training MAGE on D_S's own outputs: ``L_enc = ||z - MAGE(D_S(z))||^2`` (LeGO, Sec. 3.3).

Each step draws random ``(beta, psi)``, takes ``z = D_S.encode(beta, psi)``
(no gradient into D_S), deforms the template with it, and shows MAGE the
result in a random topology, so that it learns to ignore the discretization:

* ``"original"``: the template's own mesh;
* ``"loop1"``: one Loop subdivision of a coarse decimation of the template,
  its vertices projected back onto the template (Loop-1 of the full template
  would be ~4x its vertices, too slow per example on a CPU);
* ``"decimated"``: quadric decimation keeping 15-60% of the vertices;
* ``"crop"``: the face mask (``model.regions["face"]``) cut further by a random sphere;
* ``"cloud"``: 1k-3k area-uniform surface samples, with Gaussian noise (a few tenths of a mm).

The topologies are built once, as a pool (:func:`topology_pool`): each is a
sparse ``(M, N)`` map ``W`` from the template's vertices to its own, so a step
evaluates D_S only at the template's vertices and gets any topology's vertices
as ``W @ verts``. The operators depend on the deformed geometry, so they are
recomputed for every example (not cached: new geometry never hits a cache);
they dominate the step time, which ``history["step_time"]`` records.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lego.mage.model import MAGE
from lego.mage.operators import surface_operators
from lego.remesh import closest_point, crop, decimate, loop_subdivide, vertex_face_barycentrics
from lego.sampling import sample_point_cloud
from lego.utils import frozen, step_generator

__all__ = ["MAGETrainConfig", "Topology", "topology_pool", "train_mage", "evaluate_mage", "MAGE_REMESH_KINDS"]

#: The topology kinds :class:`MAGETrainConfig.kinds` may name.
MAGE_REMESH_KINDS = ("original", "loop1", "decimated", "crop", "cloud")


@dataclass(frozen=True)
class MAGETrainConfig:
    """How :func:`train_mage` trains.

    Attributes:
        steps, lr: Adam steps and learning rate.
        batch: surfaces per step (each a new random ``(beta, psi)`` and topology).
        kinds: topology kinds, from :data:`MAGE_REMESH_KINDS`.
        pool_per_kind: topologies built per kind (random kinds get several variants).
        decimate_range: fraction of the template's vertices a decimation keeps.
        loop_base: vertices of the decimation that "loop1" subdivides (about 4x after).
        cloud_points: ``(lo, hi)`` points of a cloud.
        cloud_noise: standard deviation of the clouds' Gaussian noise, meters.
        shape_std, expression_std: scale of the random coefficients.
        seed: seeds the pool and every step (:func:`lego.utils.step_generator`).
        grad_clip: max gradient norm (None: no clipping).
    """

    steps: int = 2000
    lr: float = 1e-3
    batch: int = 4
    kinds: tuple[str, ...] = MAGE_REMESH_KINDS
    pool_per_kind: int = 3
    decimate_range: tuple[float, float] = (0.15, 0.6)
    loop_base: int = 600
    cloud_points: tuple[int, int] = (1000, 3000)
    cloud_noise: float = 3e-4
    shape_std: float = 1.0
    expression_std: float = 1.0
    seed: int = 0
    grad_clip: float | None = 1.0

    def __post_init__(self) -> None:
        bad = [k for k in self.kinds if k not in MAGE_REMESH_KINDS]
        if bad or not self.kinds:
            raise ValueError(f"MAGETrainConfig.kinds: unknown {bad} (or none given); valid: {MAGE_REMESH_KINDS}")
        for name in ("steps", "batch", "pool_per_kind", "loop_base"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MAGETrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        lo, hi = self.decimate_range
        if not 0 < lo <= hi < 1:
            raise ValueError(f"MAGETrainConfig.decimate_range must be 0 < lo <= hi < 1, got {self.decimate_range}")
        if not 0 < self.cloud_points[0] <= self.cloud_points[1]:
            raise ValueError(f"MAGETrainConfig.cloud_points must be 0 < lo <= hi, got {self.cloud_points}")

    @classmethod
    def tiny(cls, **overrides: Any) -> MAGETrainConfig:
        """A few minutes on 2 CPU cores: 300 steps of 2 surfaces, small decimations and clouds."""
        return replace(cls(steps=300, lr=2e-3, batch=2, pool_per_kind=2, decimate_range=(0.15, 0.3),
                           loop_base=300, cloud_points=(1000, 1500)), **overrides)


@dataclass(frozen=True)
class Topology:
    """One training topology on the template.

    ``W``: ``(M, N)`` sparse COO float tensor, its vertices from the template's
    (barycentric rows); ``faces``: ``(F, 3)`` int64 array, or None for a cloud
    (then ``noise`` meters of Gaussian noise are added to each point).
    """

    kind: str
    W: Tensor
    faces: np.ndarray | None
    noise: float = 0.0

    @property
    def n_verts(self) -> int:
        return int(self.W.shape[0])


def _bary_map(tfaces: np.ndarray, n: int, face_id: np.ndarray, bary: np.ndarray) -> Tensor:
    rows = np.repeat(np.arange(len(face_id)), 3)
    cols = tfaces[face_id].reshape(-1)
    w = torch.sparse_coo_tensor(torch.from_numpy(np.stack([rows, cols])),
                                torch.from_numpy(np.asarray(bary, np.float64).reshape(-1)),
                                (len(face_id), n), check_invariants=True)
    return w.coalesce().float()


def topology_pool(model: Any, config: MAGETrainConfig) -> list[Topology]:
    """The pool of :class:`Topology` for ``config.kinds``, ``config.pool_per_kind`` each, deterministic in the seed."""
    v = model.v_template.detach().double().cpu().numpy()
    f = model.faces.cpu().numpy().astype(np.int64)
    n = len(v)
    rng = np.random.default_rng(config.seed)
    pool: list[Topology] = []
    for kind in config.kinds:
        for i in range(1 if kind == "original" else config.pool_per_kind):
            if kind == "original":
                fid, bary = vertex_face_barycentrics(f, n)
                pool.append(Topology(kind, _bary_map(f, n, fid, bary), f.copy()))
            elif kind in ("decimated", "loop1"):
                count = (int(rng.uniform(*config.decimate_range) * n) if kind == "decimated"
                         else int(config.loop_base * rng.uniform(0.9, 1.1)))
                new_v, new_f = decimate(v, f, vertex_count=count)
                if kind == "loop1":
                    new_v, new_f = loop_subdivide(new_v, new_f, levels=1)
                _, fid, bary, _ = closest_point(v, f, new_v)  # back onto the template surface
                pool.append(Topology(kind, _bary_map(f, n, fid, bary), new_f))
            elif kind == "crop":
                face = model.regions["face"].cpu().numpy()
                pick = v[face[rng.integers(len(face))]]
                radius = np.linalg.norm(v[face] - pick, axis=1).max() * rng.uniform(0.6, 1.0)
                mask = np.zeros(n, bool)
                mask[face[np.linalg.norm(v[face] - pick, axis=1) <= radius]] = True
                _, new_f, kept = crop(v, f, mask)
                fid, bary = vertex_face_barycentrics(f, n)
                pool.append(Topology(kind, _bary_map(f, n, fid[kept], bary[kept]), new_f))
            else:  # cloud
                count = int(rng.integers(config.cloud_points[0], config.cloud_points[1] + 1))
                _, fid, bary = sample_point_cloud(v, f, count, seed=int(rng.integers(2**31)))
                pool.append(Topology(kind, _bary_map(f, n, fid, bary), None, config.cloud_noise))
    return pool


def _latents(ds: nn.Module, model: Any, config: MAGETrainConfig, batch: int,
             g: torch.Generator) -> tuple[Tensor, Tensor]:
    """``z (B, Z)`` of random coefficients and the deformed template ``(B, N, 3)`` meters (no grad)."""
    beta, psi = model.sample_coefficients(batch, shape_std=config.shape_std,
                                          expression_std=config.expression_std, generator=g)
    device = next(ds.parameters()).device
    with torch.no_grad():
        z = ds.encode(beta.to(device), psi.to(device))
        return z, ds.deform_template(model, z)


def _example_loss(mage: MAGE, topo: Topology, template_verts: Tensor, z: Tensor,
                  g: torch.Generator) -> tuple[Tensor, float]:
    """``||z - MAGE(verts)||^2`` of one example and the seconds its operators took."""
    verts = (topo.W @ template_verts.detach().cpu().float()).double()
    if topo.noise:
        verts = verts + topo.noise * torch.randn(verts.shape, generator=g, dtype=verts.dtype)
    t0 = time.perf_counter()
    ops = surface_operators(verts.numpy(), topo.faces, k=mage.config.k, cache=False)
    p = next(mage.parameters())
    tops = ops.to_torch(p.device, p.dtype)
    ops_time = time.perf_counter() - t0
    z_hat = mage.encode_surface(verts.to(p.device, p.dtype), tops)
    return (z_hat - z.to(z_hat)).square().sum(), ops_time


def evaluate_mage(mage: MAGE, ds: nn.Module, model: Any, pool: list[Topology], *, count: int = 8,
                  seed: int = 12345, config: MAGETrainConfig | None = None) -> float:
    """Mean ``L_enc`` over ``count`` examples of held-out latents (seed ``seed``), cycling through ``pool``."""
    config = config or MAGETrainConfig()
    g = step_generator(seed, 0)
    z, verts = _latents(ds, model, config, count, g)
    was_training = mage.training
    mage.eval()
    try:
        with torch.no_grad():
            losses = [_example_loss(mage, pool[i % len(pool)], verts[i], z[i], g)[0] for i in range(count)]
    finally:
        mage.train(was_training)
    return float(torch.stack(losses).mean())


def train_mage(mage: MAGE, ds: nn.Module, model: Any, config: MAGETrainConfig | None = None,
               progress: bool = True, pool: list[Topology] | None = None) -> dict[str, list[float]]:
    """Train ``mage`` in place to invert D_S: minimize ``L_enc = ||z - MAGE(D_S(z))||^2``.

    Args:
        mage: the encoder (sized for ``ds``: :meth:`MAGE.for_network`).
        ds: the frozen D_S; model: its morphable model (template, faces, regions).
        config: :class:`MAGETrainConfig` (default: its defaults).
        progress: a ``tqdm.auto`` bar.
        pool: topologies to use (default: :func:`topology_pool` of ``config``).

    Returns:
        History: ``"loss"`` (per step, ``L_enc`` averaged over the batch,
        squared latent units), ``"step_time"`` and ``"ops_time"`` (seconds per
        step, total and in the operators).
    """
    from tqdm.auto import tqdm

    config = config or MAGETrainConfig()
    if mage.z_shape != ds.cfg.z_shape or mage.z_expr != ds.cfg.z_expr:
        raise ValueError(f"MAGE outputs z_s {mage.z_shape} + z_e {mage.z_expr}, D_S has "
                         f"{ds.cfg.z_shape} + {ds.cfg.z_expr}; build it with MAGE.for_network(ds, model)")
    pool = pool if pool is not None else topology_pool(model, config)
    optimizer = torch.optim.Adam(mage.parameters(), lr=config.lr)
    history: dict[str, list[float]] = {"loss": [], "step_time": [], "ops_time": []}
    mage.train()
    bar = tqdm(range(config.steps), desc="MAGE", disable=not progress)
    with frozen(ds):
        for step in bar:
            t0 = time.perf_counter()
            g = step_generator(config.seed, step)
            z, verts = _latents(ds, model, config, config.batch, g)
            picks = torch.randint(len(pool), (config.batch,), generator=g).tolist()
            losses, ops_time = [], 0.0
            for b, i in enumerate(picks):
                loss_b, t_ops = _example_loss(mage, pool[i], verts[b], z[b], g)
                losses.append(loss_b)
                ops_time += t_ops
            loss = torch.stack(losses).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(mage.parameters(), config.grad_clip)
            optimizer.step()
            history["loss"].append(float(loss.detach()))
            history["step_time"].append(time.perf_counter() - t0)
            history["ops_time"].append(ops_time)
            bar.set_postfix(loss=f"{history['loss'][-1]:.4g}")
    return history
