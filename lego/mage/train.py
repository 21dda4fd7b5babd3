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
as ``W @ verts``.

The operators (eigenbasis, gradients) depend on the geometry and cost 5-10x a
forward-backward pass on this size of mesh. Training therefore computes them
once, on an *operator bank* (:func:`operator_bank`): ``bank_faces`` random
faces per topology. A step pairs a bank entry's operators with a *fresh*
random face in the same topology: the network always sees new xyz inputs,
while its diffusion and gradients use the operators of another face of that
mesh (faces differ by millimetres, their Laplacians little). At test time the
operators are the input's own. ``bank_faces=0`` computes exact operators for
every example instead (slower; the benchmark compares both).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lego.mage.model import MAGE
from lego.mage.operator_store import TorchOperators
from lego.mage.operators import lumped_mass, surface_operators
from lego.morphable import MorphableModel
from lego.remesh import (
    closest_point,
    crop,
    decimate,
    loop_subdivide,
    vertex_face_barycentrics,
)
from lego.sampling import sample_point_cloud
from lego.utils import frozen, step_generator

__all__ = ["PoolConfig", "MAGETrainConfig", "PoolTopology", "topology_pool", "operator_bank", "train_mage", "evaluate_mage",
           "warm_start_projection", "MAGE_REMESH_KINDS"]

#: The topology kinds :class:`MAGETrainConfig.kinds` may name.
MAGE_REMESH_KINDS = ("original", "loop1", "decimated", "crop", "cloud")


@dataclass(frozen=True)
class PoolConfig:
    """The pool of random topologies MAGE trains on (:func:`topology_pool`).

    Attributes:
        kinds: topology kinds, from :data:`MAGE_REMESH_KINDS`.
        per_kind: topologies built per kind (random kinds get several variants).
        decimate_range: fraction of the template's vertices a decimation keeps.
        loop_base: vertices of the decimation that "loop1" subdivides (about 4x after).
        cloud_points: ``(lo, hi)`` points of a cloud.
        cloud_noise: standard deviation of the clouds' Gaussian noise, meters.
    """

    kinds: tuple[str, ...] = MAGE_REMESH_KINDS
    per_kind: int = 3
    decimate_range: tuple[float, float] = (0.15, 0.6)
    loop_base: int = 600
    cloud_points: tuple[int, int] = (1000, 3000)
    cloud_noise: float = 3e-4

    def __post_init__(self) -> None:
        bad = [k for k in self.kinds if k not in MAGE_REMESH_KINDS]
        if bad or not self.kinds:
            raise ValueError(f"PoolConfig.kinds: unknown {bad} (or none given); valid: {MAGE_REMESH_KINDS}")
        for name in ("per_kind", "loop_base"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PoolConfig.{name} must be >= 1, got {getattr(self, name)}")
        lo, hi = self.decimate_range
        if not 0 < lo <= hi < 1:
            raise ValueError(f"PoolConfig.decimate_range must be 0 < lo <= hi < 1, got {self.decimate_range}")
        if not 0 < self.cloud_points[0] <= self.cloud_points[1]:
            raise ValueError(f"PoolConfig.cloud_points must be 0 < lo <= hi, got {self.cloud_points}")


#: The tiny preset's pool: smaller decimations and clouds than the defaults.
_TINY_POOL = PoolConfig(per_kind=2, decimate_range=(0.15, 0.3), loop_base=300, cloud_points=(1000, 1500))


@dataclass(frozen=True)
class MAGETrainConfig:
    """How :func:`train_mage` trains.

    Attributes:
        steps, lr: Adam steps and learning rate.
        batch: surfaces per step (each a new random ``(beta, psi)`` and topology).
        pool: the random topologies (:class:`PoolConfig`).
        shape_std, expression_std: scale of the random coefficients.
        seed: seeds the pool and every step (:func:`lego.utils.step_generator`).
        grad_clip: max gradient norm (None: no clipping).
        bank_faces: random faces per topology whose operators the bank holds
            (0: exact operators for every example, several times slower).
        recon_weight: weight of a reconstruction term through the frozen D_S,
            ``mean ||D_S(z_hat) - D_S(z)||^2`` in units of D_S's frame scale
            (0: the paper's ``L_enc`` alone).
        lr_final: the learning rate decays by cosine to ``lr * lr_final``.
        warm_start: random faces (in random pool topologies) on which the
            projection head is fitted by ridge regression before training
            (0: none; ignored for a MAGE without the projection head).
        ridge: the ridge penalty of that fit (on standardized latents).
    """

    steps: int = 2000
    lr: float = 1e-3
    batch: int = 4
    pool: PoolConfig = field(default_factory=PoolConfig)
    shape_std: float = 1.0
    expression_std: float = 1.0
    seed: int = 0
    grad_clip: float | None = 1.0
    bank_faces: int = 4
    recon_weight: float = 0.0
    lr_final: float = 0.05
    warm_start: int = 512
    ridge: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("steps", "batch"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MAGETrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if int(self.bank_faces) < 0 or self.recon_weight < 0 or not 0 < self.lr_final <= 1:
            raise ValueError("MAGETrainConfig: bank_faces and recon_weight must be >= 0, lr_final in (0, 1]")
        if not isinstance(self.pool, PoolConfig):
            raise ValueError(f"MAGETrainConfig.pool must be a PoolConfig, got {type(self.pool).__name__}")

    @classmethod
    def tiny(cls, pool: dict[str, Any] | None = None, **overrides: Any) -> MAGETrainConfig:
        """A few minutes on 2 CPU cores: a ridge warm start on 512 faces, then 200 steps of 4 surfaces.
        ``pool`` changes some fields of the tiny preset's :class:`PoolConfig`; ``overrides`` the rest."""
        return replace(cls(steps=200, lr=1e-3, batch=4, pool=replace(_TINY_POOL, **(pool or {})), warm_start=512),
                       **overrides)


@dataclass(frozen=True)
class PoolTopology:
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


def topology_pool(model: MorphableModel, config: MAGETrainConfig) -> list[PoolTopology]:
    """The pool of :class:`PoolTopology` for ``config.pool.kinds``, ``config.pool.per_kind`` each, deterministic in
    the seed."""
    v = model.v_template.detach().double().cpu().numpy()
    f = model.faces.cpu().numpy().astype(np.int64)
    n = len(v)
    rng = np.random.default_rng(config.seed)
    pool: list[PoolTopology] = []
    for kind in config.pool.kinds:
        for i in range(1 if kind == "original" else config.pool.per_kind):
            if kind == "original":
                fid, bary = vertex_face_barycentrics(f, n)
                pool.append(PoolTopology(kind, _bary_map(f, n, fid, bary), f.copy()))
            elif kind in ("decimated", "loop1"):
                count = (int(rng.uniform(*config.pool.decimate_range) * n) if kind == "decimated"
                         else int(config.pool.loop_base * rng.uniform(0.9, 1.1)))
                new_v, new_f = decimate(v, f, vertex_count=count)
                if kind == "loop1":
                    new_v, new_f = loop_subdivide(new_v, new_f, levels=1)
                _, fid, bary, _ = closest_point(v, f, new_v)  # back onto the template surface
                pool.append(PoolTopology(kind, _bary_map(f, n, fid, bary), new_f))
            elif kind == "crop":
                face = model.regions["face"].cpu().numpy()
                pick = v[face[rng.integers(len(face))]]
                radius = np.linalg.norm(v[face] - pick, axis=1).max() * rng.uniform(0.6, 1.0)
                mask = np.zeros(n, bool)
                mask[face[np.linalg.norm(v[face] - pick, axis=1) <= radius]] = True
                _, new_f, kept = crop(v, f, mask)
                fid, bary = vertex_face_barycentrics(f, n)
                pool.append(PoolTopology(kind, _bary_map(f, n, fid[kept], bary[kept]), new_f))
            else:  # cloud
                count = int(rng.integers(config.pool.cloud_points[0], config.pool.cloud_points[1] + 1))
                _, fid, bary = sample_point_cloud(v, f, count, seed=int(rng.integers(2**31)))
                pool.append(PoolTopology(kind, _bary_map(f, n, fid, bary), None, config.pool.cloud_noise))
    return pool


def _latents(ds: nn.Module, model: MorphableModel, config: MAGETrainConfig, batch: int,
             g: torch.Generator) -> tuple[Tensor, Tensor]:
    """``z (B, Z)`` of random coefficients and the deformed template ``(B, N, 3)`` meters (no grad)."""
    beta, psi = model.sample_coefficients(batch, shape_std=config.shape_std,
                                          expression_std=config.expression_std, generator=g)
    device = next(ds.parameters()).device
    with torch.no_grad():
        z = ds.encode(beta.to(device), psi.to(device))
        return z, ds.deform_template(model, z)


def _topology_verts(topo: PoolTopology, template_verts: Tensor, g: torch.Generator | None) -> Tensor:
    """``(M, 3)`` float64 vertices of ``topo`` on a deformed template (plus the cloud's noise)."""
    verts = (topo.W @ template_verts.detach().cpu().float()).double()
    if topo.noise and g is not None:
        verts = verts + topo.noise * torch.randn(verts.shape, generator=g, dtype=verts.dtype)
    return verts


@dataclass
class BankEntry:
    """Operators of one topology, computed on one random face (:func:`operator_bank`)."""

    topology: int
    ops: TorchOperators
    seconds: float


def operator_bank(mage: MAGE, ds: nn.Module, model: MorphableModel, pool: list[PoolTopology], config: MAGETrainConfig,
                  progress: bool = False) -> list[BankEntry]:
    """``config.bank_faces`` operator sets per topology of ``pool``, each on its own random face.

    Deterministic in ``config.seed``; on ``mage``'s device and dtype.
    """
    from tqdm.auto import tqdm

    p = next(mage.parameters())
    g = step_generator(config.seed, -1)
    count = config.bank_faces * len(pool)
    _, verts = _latents(ds, model, config, count, g)
    bank = []
    for i in tqdm(range(count), desc="MAGE operators", disable=not progress, leave=False):
        t = i % len(pool)
        v = _topology_verts(pool[t], verts[i], g)
        t0 = time.perf_counter()
        ops = surface_operators(v.numpy(), pool[t].faces, k=mage.config.k, cache=False)
        bank.append(BankEntry(t, ops.to_torch(p.device, p.dtype), time.perf_counter() - t0))
    return bank


def _example(mage: MAGE, ds: nn.Module, model: MorphableModel, topo: PoolTopology, template_verts: Tensor, z: Tensor,
             g: torch.Generator, ops: TorchOperators | None, recon_weight: float) -> tuple[Tensor, float]:
    """The loss of one example and the seconds its operators took (0 when given)."""
    verts = _topology_verts(topo, template_verts, g)
    p = next(mage.parameters())
    ops_time = 0.0
    if ops is None:
        t0 = time.perf_counter()
        ops = surface_operators(verts.numpy(), topo.faces, k=mage.config.k, cache=False).to_torch(p.device, p.dtype)
        ops_time = time.perf_counter() - t0
    z_hat = mage.encode_surface(verts.to(p.device, p.dtype), ops)
    loss = (z_hat - z.to(z_hat)).square().sum()
    if recon_weight:
        recon = ds.deform_template(model, z_hat.unsqueeze(0))[0]
        loss = loss + recon_weight * ((recon - template_verts.to(recon)) / ds.scale).square().sum(-1).mean()
    return loss, ops_time


def warm_start_projection(mage: MAGE, ds: nn.Module, model: MorphableModel, pool: list[PoolTopology],
                          config: MAGETrainConfig, progress: bool = False) -> float:
    """Fit MAGE's projection head by ridge regression on ``config.warm_start`` random faces; return the fit's L_enc.

    The head maps the projection features to the standardized latent
    ``(z - z_mean) / z_std``; the fit is closed-form (``torch.linalg.solve``).
    """
    from tqdm.auto import tqdm

    if not getattr(mage, "projection", None) or not config.warm_start:
        return float("nan")
    g = step_generator(config.seed, -2)
    z, verts = _latents(ds, model, config, config.warm_start, g)
    picks = torch.randint(len(pool), (config.warm_start,), generator=g).tolist()
    feats = []
    with torch.no_grad():
        for b, t in enumerate(tqdm(picks, desc="MAGE warm start", disable=not progress, leave=False)):
            v = _topology_verts(pool[t], verts[b], g)
            feats.append(mage.projection_features(v, torch.as_tensor(lumped_mass(v.numpy(), pool[t].faces))))
    x = torch.stack(feats)
    x = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], 1)
    y = ((z.cpu() - mage.z_mean.cpu()) / mage.z_std.cpu()).double()
    gram = x.T @ x / len(x) + config.ridge * torch.eye(x.shape[1], dtype=x.dtype)
    w = torch.linalg.solve(gram, x.T @ y / len(x))  # (A + 2, Z)
    with torch.no_grad():
        mage.projection.weight.copy_(w[:-1].T.to(mage.projection.weight))
        mage.projection.bias.copy_(w[-1].to(mage.projection.bias))
    fitted = (x @ w).float() * mage.z_std.cpu() + mage.z_mean.cpu()
    return float((fitted - z.cpu()).square().sum(-1).mean())


def evaluate_mage(mage: MAGE, ds: nn.Module, model: MorphableModel, pool: list[PoolTopology], *, count: int = 8,
                  seed: int = 12345, config: MAGETrainConfig | None = None) -> float:
    """Mean ``L_enc`` over ``count`` held-out faces (seed ``seed``), cycling through ``pool``, exact operators."""
    config = config or MAGETrainConfig()
    g = step_generator(seed, 0)
    z, verts = _latents(ds, model, config, count, g)
    was_training = mage.training
    mage.eval()
    try:
        with torch.no_grad():
            losses = [_example(mage, ds, model, pool[i % len(pool)], verts[i], z[i], g, None, 0.0)[0]
                      for i in range(count)]
    finally:
        mage.train(was_training)
    return float(torch.stack(losses).mean())


def train_mage(mage: MAGE, ds: nn.Module, model: MorphableModel, config: MAGETrainConfig | None = None,
               progress: bool = True, pool: list[PoolTopology] | None = None,
               bank: list[BankEntry] | None = None) -> dict[str, list[float]]:
    """Train ``mage`` in place to invert D_S: minimize ``L_enc = ||z - MAGE(D_S(z))||^2``.

    Args:
        mage: the encoder (sized for ``ds``: :meth:`MAGE.for_network`).
        ds: the frozen D_S; model: its morphable model (template, faces, regions).
        config: :class:`MAGETrainConfig` (default: its defaults).
        progress: a ``tqdm.auto`` bar.
        pool: topologies to use (default: :func:`topology_pool` of ``config``).
        bank: their operators (default: :func:`operator_bank`, unless ``config.bank_faces`` is 0).

    Returns:
        History: ``"loss"`` (per step, ``L_enc`` averaged over the batch,
        squared latent units, plus the reconstruction term if weighted),
        ``"step_time"`` and ``"ops_time"`` (seconds per step, total and in the
        operators), ``"bank_time"`` (one entry: seconds to build the bank),
        ``"warm_start_loss"`` and ``"warm_start_time"`` (one entry each: the
        ridge fit's L_enc on its own faces, NaN without one, and its seconds).
    """
    from tqdm.auto import tqdm

    config = config or MAGETrainConfig()
    if mage.z_shape != ds.cfg.z_shape or mage.z_expr != ds.cfg.z_expr:
        raise ValueError(f"MAGE outputs z_s {mage.z_shape} + z_e {mage.z_expr}, D_S has "
                         f"{ds.cfg.z_shape} + {ds.cfg.z_expr}; build it with MAGE.for_network(ds, model)")
    pool = pool if pool is not None else topology_pool(model, config)
    t0 = time.perf_counter()
    if bank is None and config.bank_faces:
        bank = operator_bank(mage, ds, model, pool, config, progress=progress)
    bank_time = time.perf_counter() - t0
    warm = warm_start_projection(mage, ds, model, pool, config, progress=progress)
    history: dict[str, list[float]] = {"loss": [], "step_time": [], "ops_time": [],
                                       "bank_time": [bank_time], "warm_start_loss": [warm],
                                       "warm_start_time": [time.perf_counter() - t0 - bank_time]}
    optimizer = torch.optim.Adam(mage.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.steps, eta_min=config.lr * config.lr_final)
    mage.train()
    bar = tqdm(range(config.steps), desc="MAGE", disable=not progress)
    with frozen(ds):
        for step in bar:
            t0 = time.perf_counter()
            g = step_generator(config.seed, step)
            z, verts = _latents(ds, model, config, config.batch, g)
            n_choices = len(bank) if bank else len(pool)
            picks = torch.randint(n_choices, (config.batch,), generator=g).tolist()
            losses, ops_time = [], 0.0
            for b, i in enumerate(picks):
                topo, ops = (pool[bank[i].topology], bank[i].ops) if bank else (pool[i], None)
                loss_b, t_ops = _example(mage, ds, model, topo, verts[b], z[b], g, ops, config.recon_weight)
                losses.append(loss_b)
                ops_time += t_ops
            loss = torch.stack(losses).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(mage.parameters(), config.grad_clip)
            optimizer.step()
            schedule.step()
            history["loss"].append(float(loss.detach()))
            history["step_time"].append(time.perf_counter() - t0)
            history["ops_time"].append(ops_time)
            bar.set_postfix(loss=f"{history['loss'][-1]:.4g}")
    return history
