"""Pretraining D_S on the morphable model, and fitting a latent to a mesh.

Each step draws (beta, psi) from zero-mean normals, evaluates FLAME(beta, psi)
at barycentric surface samples, and regresses D_S(template(p); M(beta, psi))
onto them:

    L = || FLAME(beta, psi)(p) - D_S(template(p); [M_shape(beta); M_exp(psi)]) ||^2

The samples come from one fixed pool drawn once by the chosen sampler (SIMS,
hybrid or vertex); each step uses a random subset of the pool per face, the
same number of points for every sampler so that only coverage differs.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from lego.checkpoints import load_network, read_checkpoint, save_checkpoint
from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork
from lego.sampling import make_sampler
from lego.utils import (
    TrainingInterrupted,
    check_writable,
    deferred_interrupts,
    frozen,
    on_device,
    step_generator,
    warmup_cosine_lr,
)

__all__ = ["PretrainConfig", "unfinished_steps", "check_finished", "pretrain", "LatentFit", "fit_latent"]


@dataclass(frozen=True)
class PretrainConfig:
    """Pretraining schedule. ``preset("tiny" | "face" | "paper")``."""

    steps: int = 12000
    batch_size: int = 16
    points_per_face: int = 1024
    sampler: str = "sims"
    lr: float = 1e-3
    lr_final: float = 1e-5
    warmup_steps: int = 50
    shape_std: float = 1.0
    expression_std: float = 1.0
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 10

    def __post_init__(self) -> None:
        make_sampler(self.sampler)  # raises for an unknown name
        if self.steps < 1 or self.batch_size < 1 or self.points_per_face < 1:
            raise ValueError("steps, batch_size and points_per_face must be >= 1")
        if not (self.lr > 0 and self.lr_final > 0):
            raise ValueError("learning rates must be positive")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "PretrainConfig":
        presets = {
            "tiny": dict(),
            # A real face (the ICT head) on a CPU within an hour: about 140 ms a step on one busy core.
            "face": dict(steps=22_000, warmup_steps=200, checkpoint_every=1000),
            # The paper's sizes: FLAME's 5,023 vertices give a SIMS pool of about 20k points.
            "paper": dict(steps=100_000, batch_size=16, points_per_face=16384, lr=1e-4, lr_final=1e-5,
                          warmup_steps=500, checkpoint_every=5000, log_every=50),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
        return cls(**{**presets[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def lr_at(self, step: int) -> float:
        """Linear warm-up, then cosine decay from ``lr`` to ``lr_final``."""
        return warmup_cosine_lr(step, self.steps, self.warmup_steps, self.lr, self.lr_final)


def pretrain(
    model: MorphableModel,
    net: SurfaceDeformationNetwork,
    config: PretrainConfig = PretrainConfig(),
    *,
    checkpoint_path: str | PathLike | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
) -> dict[str, list[float]]:
    """Train ``net`` in place to reproduce ``model``; return the loss history.

    Args:
        checkpoint_path: where to write the periodic and final checkpoints
            (atomic; each carries the config, frame, id, optimizer state and history).
        resume: continue from ``checkpoint_path`` if it exists; the continued run
            is bit-identical to an uninterrupted one on the same machine (CPU).
        stop_after: run at most this many steps in this call, then checkpoint
            (train in chunks; call again with ``resume=True`` to go on).
        progress: show a ``tqdm.auto`` bar.
    Raises:
        TrainingInterrupted: on SIGINT/SIGTERM, after checkpointing the steps done.
    Returns:
        ``{"step", "loss", "rmse_mm", "lr"}`` lists; ``loss`` is the MSE in the
        normalized frame, ``rmse_mm`` the same error in millimetres.
    """
    if checkpoint_path is not None:  # fail now, not after the last step
        check_writable(checkpoint_path, what="checkpoint")
    device = next(net.parameters()).device
    model = on_device(model, device)
    pool = make_sampler(config.sampler)(model.v_template, model.faces, generator=config.seed).to(device)
    template_points = pool.evaluate(model.v_template, model.faces)  # (P, 3)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    history: dict[str, list[float]] = {"step": [], "loss": [], "rmse_mm": [], "lr": []}
    start = 0
    if resume and checkpoint_path is not None and Path(checkpoint_path).exists():
        payload = read_checkpoint(checkpoint_path)
        stored = payload["extra"].get("pretrain_config")
        if payload.get("kind") != "D_S" or stored is None or "step" not in payload["extra"]:
            raise ValueError(f"{checkpoint_path} holds no pretraining state to resume from (a {payload.get('kind')}); "
                             "resume only a checkpoint that lego pretrain wrote, or use --force to start over")
        if not _same_schedule(stored, config):
            raise ValueError(f"{checkpoint_path} was written with another PretrainConfig: {stored}")
        loaded, _ = load_network(checkpoint_path, expect_config=net.cfg)
        net.load_state_dict(loaded.state_dict())
        start = int(payload["extra"]["step"])
        if "optimizer" in payload["extra"]:
            optimizer.load_state_dict(payload["extra"]["optimizer"])
        elif start < config.steps:
            raise ValueError(f"{checkpoint_path} holds no optimizer state to resume from")
        history = {k: list(v) for k, v in payload["extra"]["history"].items()}

    def checkpoint(step: int) -> None:
        if checkpoint_path is not None:
            extra = {"step": step, "history": history, "pretrain_config": config.to_dict(), "model": model.name}
            if step < config.steps:  # a finished run needs no optimizer state: keeps shipped files small
                extra["optimizer"] = optimizer.state_dict()
            save_checkpoint(checkpoint_path, net, kind="D_S", extra=extra)

    net.train()
    scale = float(net.scale)
    end = config.steps if stop_after is None else min(config.steps, start + int(stop_after))
    bar = tqdm(range(start, end), desc=f"pretrain D_S ({config.sampler})", disable=not progress,
               initial=start, total=config.steps, leave=False)
    with deferred_interrupts() as stop_requested:
        for step in bar:
            _pretrain_step(step, config, model, net, pool, template_points, optimizer, history, scale, device, bar)
            if stop_requested():  # Ctrl-C or SIGTERM: keep the work done so far
                bar.close()
                checkpoint(step + 1)
                net.eval()
                raise TrainingInterrupted(step + 1, None if checkpoint_path is None else Path(checkpoint_path))
            if config.checkpoint_every and (step + 1) % config.checkpoint_every == 0 and step + 1 < end:
                checkpoint(step + 1)
    checkpoint(end)
    net.eval()
    return history


def unfinished_steps(payload: dict[str, Any]) -> tuple[int, int] | None:
    """``(step, steps)`` when a D_S checkpoint is an unfinished pretraining (interrupted, or a periodic
    save), else None: what ``lego pretrain`` wrote records both in the file."""
    extra = payload.get("extra", {})
    stored = extra.get("pretrain_config")
    if payload.get("kind") != "D_S" or not isinstance(stored, dict) or "step" not in extra or "steps" not in stored:
        return None
    step, steps = int(extra["step"]), int(stored["steps"])
    return (step, steps) if step < steps else None


def check_finished(path: str | PathLike, *, allow_unfinished: bool = False) -> None:
    """Refuse a D_S file whose pretraining stopped early (``--allow-unfinished`` lets it through, with a warning)."""
    left = unfinished_steps(read_checkpoint(path))
    if left is None:
        return
    message = (f"{path} is an unfinished pretraining (step {left[0]:,} of {left[1]:,}): continue it with "
               f"`lego pretrain --resume --out {path}`")
    if not allow_unfinished:
        raise ValueError(message + ", or pass --allow-unfinished to use it as it is")
    warnings.warn(message + "; used as it is (--allow-unfinished)", stacklevel=2)


def _same_schedule(stored: dict[str, Any] | None, config: PretrainConfig) -> bool:
    """Whether a checkpoint's config trains like ``config`` (how often it saves does not matter)."""
    if stored is None:
        return False
    mine = config.to_dict()
    return {k: v for k, v in stored.items() if k != "checkpoint_every"} == \
        {k: v for k, v in mine.items() if k != "checkpoint_every"}


def _pretrain_step(step: int, config: PretrainConfig, model: MorphableModel, net: SurfaceDeformationNetwork,
                   pool, template_points: torch.Tensor, optimizer: torch.optim.Optimizer,
                   history: dict[str, list[float]], scale: float, device: torch.device, bar) -> None:
    """One optimizer step of :func:`pretrain` on the draws of ``step``; logs into ``history``."""
    g = step_generator(config.seed, step)
    beta, psi = model.sample_coefficients(config.batch_size, shape_std=config.shape_std,
                                          expression_std=config.expression_std, generator=g)
    k = min(config.points_per_face, len(pool))
    idx = torch.argsort(torch.rand(config.batch_size, len(pool), generator=g), dim=1)[:, :k].to(device)
    with torch.no_grad():
        target = pool.evaluate(model(beta, psi), model.faces)  # (B, P, 3)
    gather = idx.unsqueeze(-1).expand(-1, -1, 3)
    target = target.gather(1, gather)
    x = template_points.unsqueeze(0).expand(config.batch_size, -1, -1).gather(1, gather)
    pred = net.deform_points(x, net.encode(beta, psi))
    loss = ((pred - target) / scale).square().sum(-1).mean()
    for group in optimizer.param_groups:
        group["lr"] = config.lr_at(step)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    if step % config.log_every == 0 or step == config.steps - 1:
        value = float(loss.detach())
        history["step"].append(step)
        history["loss"].append(value)
        history["rmse_mm"].append(math.sqrt(value) * scale * 1000)
        history["lr"].append(config.lr_at(step))
        bar.set_postfix(rmse_mm=f"{history['rmse_mm'][-1]:.3f}")


@dataclass
class LatentFit:
    """Result of :func:`fit_latent`."""

    z: torch.Tensor  # (1, Z)
    shape: torch.Tensor | None  # (1, S) when fitted through the mapping networks
    expression: torch.Tensor | None  # (1, E)
    rmse_mm: float
    history: list[float]


def fit_latent(
    net: SurfaceDeformationNetwork,
    model: MorphableModel,
    verts: torch.Tensor,
    *,
    through: str = "mapping",
    steps: int = 300,
    lr: float = 0.05,
    progress: bool = False,
) -> LatentFit:
    """Fit a latent so that ``D(template; z)`` matches a mesh in template topology.

    Args:
        verts: ``(N, 3)`` meters, the same vertex count and order as the template.
        through: ``"mapping"`` optimizes (beta, psi) through the frozen mapping
            networks (z stays on the learned manifold); ``"latent"`` optimizes z directly.
    """
    verts = torch.as_tensor(verts, dtype=torch.float32)
    if verts.shape != model.v_template.shape:
        raise ValueError(f"mesh must be in template topology {tuple(model.v_template.shape)}, got {tuple(verts.shape)}")
    if not torch.isfinite(verts).all():
        raise ValueError("mesh has NaN or infinite vertices")
    if through not in ("mapping", "latent"):
        raise ValueError(f"through must be 'mapping' or 'latent', got {through!r}")
    device = net.centre.device
    verts = verts.to(device)
    model = on_device(model, device)
    with frozen(net):  # the caller's network comes back with its own requires_grad and mode
        beta = torch.zeros(1, model.n_shape, device=device, requires_grad=True)
        psi = torch.zeros(1, model.n_expr, device=device, requires_grad=True)
        with torch.no_grad():
            z0 = net.encode(beta, psi)
        z_free = z0.clone().requires_grad_(True)
        params = [beta, psi] if through == "mapping" else [z_free]
        optimizer = torch.optim.Adam(params, lr=lr)
        scale = float(net.scale)
        history = []
        for _ in tqdm(range(steps), desc="fit latent", disable=not progress, leave=False):
            z = net.encode(beta, psi) if through == "mapping" else z_free
            loss = ((net.deform_template(model, z)[0] - verts) / scale).square().sum(-1).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            history.append(math.sqrt(float(loss.detach())) * scale * 1000)
        with torch.no_grad():
            z = net.encode(beta, psi) if through == "mapping" else z_free
            rmse = float((net.deform_template(model, z)[0] - verts).square().sum(-1).mean().sqrt()) * 1000
    return LatentFit(z.detach(), beta.detach() if through == "mapping" else None,
                     psi.detach() if through == "mapping" else None, rmse, history)
