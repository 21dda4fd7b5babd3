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
)
from lego.mage.operator_store import TorchOperators
from lego.mage.operators import surface_operators
from lego.morphable import MorphableModel
from lego.remesh import ClosestPointIndex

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
        template_offset: append each point's signed distance to the template
            along the nearest template vertex's normal, in units of
            ``offset_scale`` meters. Faces differ from the template by
            millimetres on a head of ~0.1 m radius, so the xyz inputs alone
            bury the identity in the template's shape; the offset is the
            identity itself, read in any topology.
        anchor_channels: append the template Laplacian's first eigenvectors
            (after the constant one), read at each point's nearest template
            vertex and scaled to unit RMS: smooth "where on the head am I"
            coordinates, the same for any topology of the same head (needs
            ``template_offset``; 0: none).
        projection: add a linear head on the projection features (the
            area-weighted mean of the template offset times ``[1, anchors]``),
            a topology-free linear read-out that :func:`~lego.mage.train.train_mage`
            warm-starts by ridge regression; the DiffusionNets learn the rest.
        pooling: ``"mean"``: the area-weighted mean of each branch's per-point
            features (the paper's global pooling); ``"bilinear"``: each branch
            outputs two halves ``a, b`` and pools ``mean(a * b)``, so a feature
            can be "offset here times where here is", the surface integral
            ``int d(x) phi(x) dA`` that a morphable model's coefficients are.
    """

    net: DiffusionNetConfig = field(default_factory=DiffusionNetConfig.tiny)
    feature_dim: int = 64
    head_hidden: tuple[int, ...] = (64,)
    mapper_hidden: tuple[int, ...] = (128,)
    hks_count: int = 0
    hks_range: tuple[float, float] = (0.01, 0.3)
    max_centroid_offset: float = 1.5
    max_scale_ratio: float = 4.0
    template_offset: bool = True
    offset_scale: float = 0.005
    pooling: str = "bilinear"
    anchor_channels: int = 64
    projection: bool = True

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
        if isinstance(self.anchor_channels, bool) or not isinstance(self.anchor_channels, int) \
                or self.anchor_channels < 0 or (self.anchor_channels and not self.template_offset):
            raise ValueError(f"MAGEConfig.anchor_channels must be an integer >= 0 (and > 0 only with "
                             f"template_offset), got {self.anchor_channels!r}")
        if self.pooling not in ("mean", "bilinear"):
            raise ValueError(f"MAGEConfig.pooling must be 'mean' or 'bilinear', got {self.pooling!r}")
        if not self.offset_scale > 0:
            raise ValueError(f"MAGEConfig.offset_scale must be > 0 meters, got {self.offset_scale!r}")
        width = self.feature_dim * (2 if self.pooling == "bilinear" else 1)
        object.__setattr__(self, "net", replace(self.net, in_channels=self.in_channels, out_channels=width))

    @property
    def in_channels(self) -> int:
        """Per-point input channels: xyz, the template offset (if on), HKS."""
        return 3 + int(self.template_offset) + self.anchor_channels + self.hks_count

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

    def __init__(self, config: MAGEConfig, z_shape: int, z_expr: int, centre: Tensor, radius: float,
                 template_verts: Tensor | None = None, template_faces: Tensor | None = None,
                 template_anchors: Tensor | None = None) -> None:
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
        # The mapper predicts z standardized per dimension: D_S's latents of random faces span
        # very different ranges per dimension, and a unit-scale output trains far faster.
        self.register_buffer("z_mean", torch.zeros(self.z_dim))
        self.register_buffer("z_std", torch.ones(self.z_dim))
        if config.template_offset:
            if template_verts is None or template_faces is None:
                raise ValueError("MAGE: template_offset needs the template's vertices and faces")
            self.register_buffer("template_verts", torch.as_tensor(template_verts, dtype=torch.float32)
                                 .reshape(-1, 3).clone())
            faces = torch.as_tensor(template_faces).reshape(-1, 3)
            if faces.numel() and not faces.is_meta and int(faces.max()) >= 2 ** 24:
                raise ValueError("MAGE: the template has too many vertices to store its faces exactly")
            # Stored as float (checkpoints hold floating-point tensors); exact below 2^24.
            self.register_buffer("template_faces", faces.to(torch.float32).clone())
            n = self.template_verts.shape[0]
            anchors = (torch.zeros(n, config.anchor_channels) if template_anchors is None
                       else torch.as_tensor(template_anchors, dtype=torch.float32))
            if anchors.shape != (n, config.anchor_channels):
                raise ValueError(f"MAGE: template_anchors must be ({n}, {config.anchor_channels}), "
                                 f"got {tuple(anchors.shape)}")
            self.register_buffer("template_anchors", anchors.clone())
        self._index: tuple[Any, Any] | None = None  # the template's closest-point index, built on first use
        if config.template_offset and config.projection:
            # Starts at zero: the DiffusionNet branches alone, until a warm start fits it.
            self.projection = nn.Linear(config.anchor_channels + 1, self.z_dim)
            nn.init.zeros_(self.projection.weight)
            nn.init.zeros_(self.projection.bias)
            # ... and the branches start silent too, so a warm start is the whole first estimate.
            nn.init.zeros_(self.mapper[-1].weight)
            nn.init.zeros_(self.mapper[-1].bias)
    @property
    def z_dim(self) -> int:
        return self.z_shape + self.z_expr

    @classmethod
    def for_network(cls, ds: nn.Module, model: MorphableModel, config: MAGEConfig | None = None,
                    seed: int = 0) -> MAGE:
        """A MAGE for D_S ``ds`` (its latent sizes) and ``model``'s template (its frame)."""
        v = model.v_template.detach().double().cpu()
        ops = surface_operators(v.numpy(), model.faces.cpu().numpy(), k=1)  # only the mass is needed
        mass = torch.tensor(ops.mass)  # a copy: the cached array is read-only
        centre = area_weighted_mean(v, mass)
        radius = float(area_weighted_mean((v - centre).square().sum(-1, keepdim=True), mass).sqrt())
        with torch.random.fork_rng(devices=[]):  # a reproducible init that leaves the caller's RNG alone
            torch.manual_seed(seed)
            config = config or MAGEConfig.tiny()
            tv = model.v_template.detach().float().cpu()
            anchors = None
            if config.anchor_channels:
                t_ops = surface_operators(v.numpy(), model.faces.cpu().numpy(), k=config.anchor_channels + 1)
                # Drop the constant eigenvector; unit RMS per channel.
                anchors = torch.tensor(t_ops.evecs[:, 1:], dtype=torch.float32)
                anchors = anchors / anchors.square().mean(0, keepdim=True).sqrt()
            mage = cls(config, ds.cfg.z_shape, ds.cfg.z_expr, centre, radius, tv, model.faces.cpu(), anchors)
            g = torch.Generator().manual_seed(seed)
            beta, psi = model.sample_coefficients(1024, generator=g)
            device = next(ds.parameters()).device
            with torch.no_grad():
                z = ds.encode(beta.to(device), psi.to(device)).cpu()
            mage.z_mean.copy_(z.mean(0))
            mage.z_std.copy_(z.std(0).clamp_min(1e-6))
            return mage

    def split(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """``z (..., Z) -> (z_s, z_e)``."""
        return z[..., : self.z_shape], z[..., self.z_shape:]

    # -- inputs ---------------------------------------------------------------------------
    def input_features(self, verts: Tensor, ops: TorchOperators) -> tuple[Tensor, Tensor | None]:
        """Per-point inputs ``(N, in_channels)`` and the projection features ``(anchor_channels + 1,)`` or None.

        Per point: xyz in the head's frame, in template radii; the signed
        distance to the template surface in ``offset_scale`` units; the template
        anchors at the closest template point; ``4 pi t HKS(x, t)`` (about 1).
        The projection features are the area-weighted means of the offset
        times ``[1, anchors]``: a fixed, topology-free summary that the linear
        projection head reads. ``verts`` ``(N, 3)`` meters, on the operators'
        device and dtype.
        """
        r = self.radius.to(ops.mass)
        # The head's frame, not the input's own centroid: a face-mask crop keeps its place.
        parts = [(verts - self.centre.to(verts)) / r]
        projection = None
        if self.config.template_offset:
            offsets, anchors = self.template_offsets(verts)
            offsets = offsets / self.config.offset_scale
            parts += [offsets, anchors]
            if self.config.projection:
                projection = self._project(offsets, anchors, ops.mass)
        if self.config.hks_count:
            lo, hi = self.config.hks_range
            times = torch.logspace(math.log10(lo), math.log10(hi), self.config.hks_count,
                                   dtype=ops.mass.dtype, device=ops.mass.device) * r.square()
            # 4 pi t HKS -> 1 as t -> 0 on any smooth surface: unit-free inputs.
            parts.append(4 * math.pi * times * heat_kernel_signature(ops.evals, ops.evecs, times))
        return torch.cat(parts, dim=-1), projection

    @staticmethod
    def _project(offsets: Tensor, anchors: Tensor, mass: Tensor) -> Tensor:
        w = (mass / mass.sum()).to(offsets)
        return (w[:, None] * offsets * torch.cat([torch.ones_like(offsets), anchors], -1)).sum(0)

    def projection_features(self, verts: Tensor, mass: Tensor) -> Tensor:
        """``(anchor_channels + 1,)``: the projection features of ``verts (N, 3)`` with lumped ``mass (N,)``."""
        offsets, anchors = self.template_offsets(verts)
        return self._project(offsets / self.config.offset_scale, anchors, mass)

    def template_offsets(self, verts: Tensor) -> tuple[Tensor, Tensor]:
        """Each point against the template surface: ``(N, 1)`` signed distance, meters, and ``(N, A)`` anchors.

        The distance is to the exact closest point on the template's triangles,
        signed by that triangle's outward normal; the anchors are interpolated
        there barycentrically, so both are smooth over the surface and the same
        for any sampling of it.
        """
        # Built once, and again only if the buffers were replaced or written (load_state_dict).
        stamp = tuple((b.data_ptr(), b._version) for b in (self.template_verts, self.template_faces))
        if self._index is None or self._index[0] != stamp:
            self._index = (stamp, ClosestPointIndex(self.template_verts.detach().cpu().double().numpy(),
                                                    self.template_faces.detach().cpu().numpy().astype(np.int64)))
        index = self._index[1]
        tv, tf = index.verts, index.faces
        p = verts.detach().cpu().double().numpy()
        c, fid, bary, _ = index.query(p)
        tri = tv[tf[fid]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        offsets = torch.as_tensor(((p - c) * n).sum(1, keepdims=True)).to(verts)
        anchors = self.template_anchors.detach().cpu().double().numpy()
        at = torch.as_tensor((anchors[tf[fid]] * bary[:, :, None]).sum(1)).to(verts)
        return offsets, at

    def check_frame(self, verts: Tensor, mass: Tensor) -> None:
        """ValueError if the surface's centroid or RMS radius is far from the template's."""
        centre = area_weighted_mean(verts, mass)
        rms = float(area_weighted_mean((verts - centre).square().sum(-1, keepdim=True), mass).sqrt())
        r0 = float(self.radius)
        offset = float(torch.linalg.norm(centre - self.centre.to(centre)))
        ratio = self.config.max_scale_ratio
        hint = ("MAGE expects meters in the head's frame (the template's): align the surface to the "
                "template first (lego stylize --align, or lego.mage.align_to_template), or rescale mm to m")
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
        x, projection = self.input_features(verts, ops)
        f_id = self.id2id(self.pool(self.id_net(x, ops), ops.mass))
        f_exp = self.exp2exp(self.pool(self.exp_net(x, ops), ops.mass))
        z = self.mapper(torch.cat([f_id, f_exp], dim=-1))
        if projection is not None:
            z = z + self.projection(projection)
        return z * self.z_std + self.z_mean

    def pool(self, features: Tensor, mass: Tensor) -> Tensor:
        """``(N, C) -> (feature_dim,)``: area-weighted mean of the features (or of the halves' product)."""
        if self.config.pooling == "bilinear":
            a, b = features.chunk(2, dim=-1)
            features = a * b
        return area_weighted_mean(features, mass)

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
