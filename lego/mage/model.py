"""MAGE, the mesh-agnostic encoder of LeGO: any face surface to D_S's latent ``z = [z_s; z_e]``.

Two DiffusionNets read the same per-vertex inputs (centred xyz, optionally a
heat kernel signature): one for identity, one for expression. Each output is
area-weighted-mean pooled into one vector per surface (so a coarse mesh, a
fine mesh and a point cloud of the same surface pool alike), refined by its
own MLP (ID2ID, exp2exp), and a latent mapper turns the pair into the latent
of a given D_S (its ``z_shape`` and ``z_expr`` sizes)::

    mage = MAGE.for_network(ds, model, MAGEConfig.tiny())
    z = mage.encode(verts, faces)           # (1, Z); faces=None for a point cloud
    verts_out = ds.deform_template(model, z)

Inputs are meters in the head's frame (the frame the template lives in);
:meth:`MAGE.encode` refuses a surface whose centroid or size is far from the
template's, since the encoder is not invariant to rigid motions or scale.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lego.mage.layers import (
    DiffusionNet,
    DiffusionNetConfig,
    MiniMLP,
    area_weighted_mean,
    heat_kernel_signature,
    xyz_features,
)
from lego.mage.operators import TorchOperators, surface_operators

__all__ = ["MAGEConfig", "MAGE"]


@dataclass(frozen=True)
class MAGEConfig:
    """Sizes of a :class:`MAGE`.

    Attributes:
        net: the two DiffusionNets' config; its ``in_channels`` is set from the
            inputs (3 + ``hks_count``) and ``out_channels`` to ``feature_dim``.
        feature_dim: the pooled feature size of each branch.
        head_hidden: hidden sizes of the ID2ID and exp2exp MLPs (``feature_dim`` in and out).
        mapper_hidden: hidden sizes of the latent mapper (``2 * feature_dim`` -> ``Z``).
        hks_count: heat kernel signature channels appended to xyz (0: none).
        hks_range: the HKS times, as fractions of the template's squared RMS
            radius (fixed times in m^2, so the HKS keeps the metric size).
        max_centroid_offset: refuse inputs whose centroid is farther than this
            many template radii from the template's centroid.
        max_scale_ratio: refuse inputs whose RMS radius is more than this factor
            above or below the template's.
    """

    net: DiffusionNetConfig = field(default_factory=DiffusionNetConfig.tiny)
    feature_dim: int = 64
    head_hidden: tuple[int, ...] = (64,)
    mapper_hidden: tuple[int, ...] = (128,)
    hks_count: int = 0
    hks_range: tuple[float, float] = (0.01, 0.3)
    max_centroid_offset: float = 1.5
    max_scale_ratio: float = 4.0

    def __post_init__(self) -> None:
        for name in ("feature_dim",):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"MAGEConfig.{name} must be an integer >= 1, got {value!r}")
        if isinstance(self.hks_count, bool) or not isinstance(self.hks_count, int) or self.hks_count < 0:
            raise ValueError(f"MAGEConfig.hks_count must be an integer >= 0, got {self.hks_count!r}")
        lo, hi = self.hks_range
        if not 0 < lo <= hi:
            raise ValueError(f"MAGEConfig.hks_range must be 0 < lo <= hi, got {self.hks_range}")
        if not self.max_scale_ratio > 1 or not self.max_centroid_offset > 0:
            raise ValueError("MAGEConfig.max_scale_ratio must be > 1 and max_centroid_offset > 0")
        # The branches' sizes follow from the inputs and feature_dim, whatever the given net says.
        object.__setattr__(self, "net", replace(self.net, in_channels=3 + self.hks_count,
                                                out_channels=self.feature_dim))

    @property
    def k(self) -> int:
        """Eigenpairs the operators need (the DiffusionNets' ``k``)."""
        return self.net.k

    @classmethod
    def tiny(cls, **overrides: Any) -> MAGEConfig:
        """CPU-sized: DiffusionNet width 32, 2 blocks, k 32; 64-d features; no HKS."""
        return replace(cls(net=DiffusionNetConfig.tiny(), feature_dim=64, head_hidden=(64,),
                           mapper_hidden=(128,), hks_count=0), **overrides)

    @classmethod
    def paper(cls, **overrides: Any) -> MAGEConfig:
        """DiffusionNet's reference size (width 128, 4 blocks, k 128), 256-d features, 16 HKS channels."""
        return replace(cls(net=DiffusionNetConfig.paper(), feature_dim=256, head_hidden=(256, 256),
                           mapper_hidden=(512, 512), hks_count=16), **overrides)

    def to_dict(self) -> dict[str, Any]:
        """Plain numbers, tuples and dicts (a checkpoint's ``net_config``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MAGEConfig:
        d = dict(d)
        net = DiffusionNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("net").items()})
        return cls(net=net, **{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


class MAGE(nn.Module):
    """Identity and expression DiffusionNets, pooled, refined and mapped to ``z = [z_s; z_e]``.

    Args:
        config: sizes (:class:`MAGEConfig`).
        z_shape, z_expr: D_S's latent sizes (``ds.cfg.z_shape``, ``ds.cfg.z_expr``).
        centre: ``(3,)`` meters, the template's area-weighted centroid (the frame check's reference).
        radius: meters, the template's RMS distance to it; it also scales the
            xyz inputs (one fixed factor, so the metric size is kept) and the HKS times.

    Use :meth:`for_network` to size it from a D_S and its morphable model.
    """

    def __init__(self, config: MAGEConfig, z_shape: int, z_expr: int, centre: Tensor, radius: float) -> None:
        super().__init__()
        if not (radius > 0 and math.isfinite(radius)):
            raise ValueError(f"MAGE: radius must be a positive number of meters, got {radius}")
        self.config, self.z_shape, self.z_expr = config, int(z_shape), int(z_expr)
        c = config
        self.id_net = DiffusionNet(c.net)
        self.exp_net = DiffusionNet(c.net)
        self.id2id = MiniMLP([c.feature_dim, *c.head_hidden, c.feature_dim])
        self.exp2exp = MiniMLP([c.feature_dim, *c.head_hidden, c.feature_dim])
        self.mapper = MiniMLP([2 * c.feature_dim, *c.mapper_hidden, self.z_dim])
        self.register_buffer("centre", torch.as_tensor(centre, dtype=torch.float32).reshape(3).clone())
        self.register_buffer("radius", torch.tensor(float(radius)))

    @property
    def z_dim(self) -> int:
        return self.z_shape + self.z_expr

    @classmethod
    def for_network(cls, ds: nn.Module, model: Any, config: MAGEConfig | None = None,
                    seed: int = 0) -> MAGE:
        """A MAGE for D_S ``ds`` (its latent sizes) and ``model``'s template (its frame)."""
        v = model.v_template.detach().double().cpu()
        ops = surface_operators(v.numpy(), model.faces.cpu().numpy(), k=1)  # only the mass is needed
        mass = torch.tensor(ops.mass)  # a copy: the cached array is read-only
        centre = area_weighted_mean(v, mass)
        radius = float(area_weighted_mean((v - centre).square().sum(-1, keepdim=True), mass).sqrt())
        with torch.random.fork_rng(devices=[]):  # a reproducible init that leaves the caller's RNG alone
            torch.manual_seed(seed)
            return cls(config or MAGEConfig.tiny(), ds.cfg.z_shape, ds.cfg.z_expr, centre, radius)

    def split(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """``z (..., Z) -> (z_s, z_e)``."""
        return z[..., : self.z_shape], z[..., self.z_shape:]

    # -- inputs ---------------------------------------------------------------------------
    def input_features(self, verts: Tensor, ops: TorchOperators) -> Tensor:
        """``(N, 3 + hks_count)``: centred xyz in template radii, then ``4 pi t HKS(x, t)`` (about 1).

        ``verts`` ``(N, 3)`` meters, on the operators' device and dtype.
        """
        r = self.radius.to(ops.mass)
        parts = [xyz_features(verts, ops.mass) / r]
        if self.config.hks_count:
            lo, hi = self.config.hks_range
            times = torch.logspace(math.log10(lo), math.log10(hi), self.config.hks_count,
                                   dtype=ops.mass.dtype, device=ops.mass.device) * r.square()
            # 4 pi t HKS -> 1 as t -> 0 on any smooth surface: unit-free inputs.
            parts.append(4 * math.pi * times * heat_kernel_signature(ops.evals, ops.evecs, times))
        return torch.cat(parts, dim=-1)

    def check_frame(self, verts: Tensor, mass: Tensor) -> None:
        """ValueError if the surface's centroid or RMS radius is far from the template's."""
        centre = area_weighted_mean(verts, mass)
        rms = float(area_weighted_mean((verts - centre).square().sum(-1, keepdim=True), mass).sqrt())
        r0 = float(self.radius)
        offset = float(torch.linalg.norm(centre - self.centre.to(centre)))
        ratio = self.config.max_scale_ratio
        hint = ("MAGE expects meters in the head's frame (the template's): align the surface to the "
                "template first (e.g. a similarity fit on landmarks, or rescale mm to m)")
        if not rms > 0 or not r0 / ratio <= rms <= r0 * ratio:
            raise ValueError(f"MAGE.encode: the surface's RMS radius is {rms:.4g} m, the template's "
                             f"{r0:.4g} m (allowed factor {ratio:g}); {hint}")
        if offset > self.config.max_centroid_offset * r0:
            raise ValueError(f"MAGE.encode: the surface's centroid is {offset:.4g} m from the template's "
                             f"(allowed {self.config.max_centroid_offset * r0:.4g} m); {hint}")

    # -- encoding -------------------------------------------------------------------------
    def encode_surface(self, verts: Tensor, ops: TorchOperators) -> Tensor:
        """``z (Z,)`` of one surface with its operators (differentiable; what training calls).

        Args:
            verts: ``(N, 3)`` meters, on the parameters' device and dtype.
            ops: its operators with at least ``config.k`` eigenpairs, same device and dtype.
        """
        x = self.input_features(verts, ops)
        f_id = self.id2id(area_weighted_mean(self.id_net(x, ops), ops.mass))
        f_exp = self.exp2exp(area_weighted_mean(self.exp_net(x, ops), ops.mass))
        return self.mapper(torch.cat([f_id, f_exp], dim=-1))

    def operators(self, verts: Any, faces: Any = None, *, cache_dir: str | os.PathLike | None = None,
                  cache: bool = True) -> tuple[Tensor, TorchOperators]:
        """Checked inputs and their (cached) operators on the parameters' device and dtype.

        Returns ``(verts (N, 3) tensor, ops)``. Raises ValueError for the inputs
        :meth:`encode` refuses.
        """
        v = np.asarray(verts.detach().cpu().numpy() if isinstance(verts, Tensor) else verts, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"MAGE.encode: verts must be a non-empty (N, 3) array of meters, got shape {v.shape}")
        if not np.isfinite(v).all():
            bad = int((~np.isfinite(v)).any(axis=1).sum())
            raise ValueError(f"MAGE.encode: {bad} of {len(v)} vertices are NaN or infinite")
        k = self.config.k
        if len(v) < k + 1:
            raise ValueError(f"MAGE.encode: {len(v)} points are too few; this MAGE uses k={k} eigenpairs and "
                             f"needs at least k + 1 = {k + 1} points")
        f = None
        if faces is not None:
            f = np.asarray(faces.detach().cpu().numpy() if isinstance(faces, Tensor) else faces)
            if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
                raise ValueError(f"MAGE.encode: faces must be (F, 3) vertex indices or None, got shape {f.shape}")
            if not np.issubdtype(f.dtype, np.integer):
                raise ValueError(f"MAGE.encode: faces must be integer indices, got {f.dtype}")
            if f.min() < 0 or f.max() >= len(v):
                raise ValueError(f"MAGE.encode: face indices must be in [0, {len(v)}), got "
                                 f"[{int(f.min())}, {int(f.max())}]")
        p = next(self.parameters())
        # Area weights for the frame check: the mesh's own, or uniform for a cloud (operators come after).
        vt = torch.as_tensor(v, dtype=torch.float64)
        self.check_frame(vt, torch.ones(len(v), dtype=torch.float64))
        ops = surface_operators(v, f, k=k, cache_dir=cache_dir, cache=cache).to_torch(p.device, p.dtype)
        return vt.to(p.device, p.dtype), ops

    def encode(self, verts: Any, faces: Any = None, *, cache_dir: str | os.PathLike | None = None,
               cache: bool = True) -> Tensor:
        """The latent of one surface: ``(1, Z)``, ``Z = z_shape + z_expr``.

        Args:
            verts: ``(N, 3)`` meters in the head's frame (array or tensor).
            faces: ``(F, 3)`` vertex indices, or None for a point cloud.
            cache_dir, cache: passed to :func:`~lego.mage.operators.surface_operators`.

        Raises:
            ValueError: empty, wrongly shaped or non-finite vertices; fewer than
                ``k + 1`` points; face indices out of range; a surface whose
                centroid or size is far from the template's (align it first).
        """
        vt, ops = self.operators(verts, faces, cache_dir=cache_dir, cache=cache)
        return self.encode_surface(vt, ops).unsqueeze(0)

    def extra_repr(self) -> str:
        return f"z_shape={self.z_shape}, z_expr={self.z_expr}, k={self.config.k}, hks={self.config.hks_count}"
