"""DiffusionNet layers (Sharp et al., ACM TOG 2022) on one surface at a time.

A DiffusionNet block mixes information over the surface with three parts:

1. :class:`LearnedTimeDiffusion`: heat diffusion with a learned time per
   channel, the only spatial communication, whose reach the network learns;
2. :class:`SpatialGradientFeatures`: the tangent gradient of each diffused
   channel, turned into rotation-invariant scalars by learned inner products,
   so the block also sees directions, not just blurred values;
3. :class:`MiniMLP`: a per-vertex MLP on ``[x, diffused x, gradient features]``,
   added back to ``x`` (a residual block).

:class:`DiffusionNet` is a linear layer, ``blocks`` such blocks and a linear
layer. Nothing here depends on the mesh connectivity: a layer only sees the
:class:`~lego.mage.operators.TorchOperators` of the surface, which is what makes
the network agnostic to the discretization (mesh, remesh or point cloud).

Shapes: features are ``(N, C)`` for one surface of ``N`` vertices (no batch
dimension; run surfaces one after another). Units follow
:mod:`lego.mage.operators`: diffusion times in m^2, eigenvalues in 1/m^2.
Everything runs on CPU and CUDA, in float32 or float64 (the operators'
device and dtype must match the features').
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from lego.mage.operator_store import TorchOperators

__all__ = ["spectral_diffusion", "implicit_diffusion", "tangent_gradients", "LearnedTimeDiffusion",
           "SpatialGradientFeatures", "MiniMLP", "DiffusionNetBlock", "DiffusionNetConfig", "DiffusionNet",
           "area_weighted_mean", "xyz_features", "heat_kernel_signature", "hks_times", "DIFFUSION_METHODS"]

#: Valid ``method`` values of :class:`LearnedTimeDiffusion` and :class:`DiffusionNetConfig`.
DIFFUSION_METHODS = ("auto", "spectral", "implicit_dense")

#: Entries of the ``(C, N, N)`` systems the dense implicit step solves at once (bounds its memory).
_DENSE_CHUNK_ENTRIES = 2**23


# --------------------------------------------------------------------------
# diffusion
# --------------------------------------------------------------------------


def spectral_diffusion(x: Tensor, t: Tensor, evals: Tensor, evecs: Tensor, mass: Tensor) -> Tensor:
    """Heat flow for time ``t`` in the truncated eigenbasis: ``Phi (exp(-lambda t) * Phi^T M x)``.

    Args:
        x: ``(N, C)`` features.
        t: ``(C,)`` diffusion times, m^2, >= 0 (one per channel).
        evals: ``(k,)`` eigenvalues, 1/m^2.
        evecs: ``(N, k)`` M-orthonormal eigenvectors.
        mass: ``(N,)`` vertex areas, m^2.

    Returns:
        ``(N, C)``. Exact heat flow of the part of ``x`` in the span of
        ``evecs``; the rest is dropped (it would decay fastest anyway). The
        mass-weighted total ``sum(mass * x)`` is kept (the constant is an
        eigenvector with eigenvalue 0).
    """
    spec = evecs.transpose(0, 1) @ (mass.unsqueeze(-1) * x)  # (k, C)
    return evecs @ (torch.exp(-evals.unsqueeze(-1) * t.unsqueeze(0)) * spec)


def implicit_diffusion(x: Tensor, t: Tensor, L: Tensor, mass: Tensor) -> Tensor:
    """One implicit-Euler heat step per channel, by dense solves: ``(M + t_c L)^{-1} M x_c``.

    For small surfaces only (``C`` dense ``N x N`` systems, solved a chunk of
    channels at a time). It equals :func:`spectral_diffusion` with
    ``exp(-lambda t)`` replaced by ``1 / (1 + lambda t)`` on the full basis, so
    the two agree to ``O((lambda t)^2)``; like it, it keeps ``sum(mass * x)``.

    Args:
        x: ``(N, C)``; t: ``(C,)`` m^2 >= 0; L: ``(N, N)`` sparse or dense
        Laplacian; mass: ``(N,)`` m^2.

    Returns:
        ``(N, C)``.
    """
    n, channels = x.shape
    dense_l = L if L.layout == torch.strided else L.to_dense()
    rhs = (mass.unsqueeze(-1) * x).transpose(0, 1).unsqueeze(-1)  # (C, N, 1)
    chunk = max(1, _DENSE_CHUNK_ENTRIES // max(n * n, 1))
    out = []
    for start in range(0, channels, chunk):  # channels, not vertices: a few iterations at most
        tc = t[start:start + chunk]
        system = tc.view(-1, 1, 1) * dense_l + torch.diag(mass)  # (c, N, N), SPD
        out.append(torch.linalg.solve(system, rhs[start:start + chunk]).squeeze(-1))
    return torch.cat(out, dim=0).transpose(0, 1)


class LearnedTimeDiffusion(nn.Module):
    """Heat diffusion with a learned time per channel (``time`` in m^2, kept >= 0).

    Args:
        channels: ``C``.
        method: ``"spectral"`` (:func:`spectral_diffusion`, the default of the
            paper), ``"implicit_dense"`` (:func:`implicit_diffusion`) or
            ``"auto"``: implicit for surfaces of at most ``dense_max``
            vertices (where fewer than ``k`` eigenpairs may exist), else spectral.
        k: eigenpairs the spectral method uses (the first ``k`` of the
            operators'); None: all the operators have.
        init_time: initial time of every channel, m^2 (0: the paper's identity start).
        dense_max: the "auto" switch size.

    The time is projected onto ``t >= 0`` in place at each forward (projected
    gradient descent, as in the reference implementation) rather than clamped
    in the graph, so a channel pushed below 0 still receives gradients.
    """

    def __init__(self, channels: int, *, method: str = "auto", k: int | None = None,
                 init_time: float = 0.0, dense_max: int = 256) -> None:
        super().__init__()
        if method not in DIFFUSION_METHODS:
            raise ValueError(f"unknown diffusion method {method!r}; valid: {', '.join(DIFFUSION_METHODS)}")
        if init_time < 0:
            raise ValueError(f"init_time must be >= 0 (m^2), got {init_time}")
        self.channels, self.method, self.k, self.dense_max = channels, method, k, dense_max
        self.time = nn.Parameter(torch.full((channels,), float(init_time)))

    def resolved_method(self, ops: TorchOperators) -> str:
        """The method a forward on ``ops`` uses (resolves "auto")."""
        if self.method != "auto":
            return self.method
        # Never dense on a large surface, even one short of eigenpairs: that is an error below.
        return "implicit_dense" if ops.n_verts <= self.dense_max else "spectral"

    def forward(self, x: Tensor, ops: TorchOperators) -> Tensor:
        """``(N, C)`` features -> ``(N, C)`` diffused features."""
        _check_features(x, ops, self.channels, "LearnedTimeDiffusion")
        with torch.no_grad():
            self.time.data.clamp_(min=0.0)
        method = self.resolved_method(ops)
        if method == "implicit_dense":
            return implicit_diffusion(x, self.time, ops.L, ops.mass)
        k = ops.k if self.k is None else self.k
        if ops.k < k:
            raise ValueError(f"LearnedTimeDiffusion: the operators have {ops.k} eigenpairs, the layer uses "
                             f"k={k}; compute them with k >= {k} or use method='implicit_dense'")
        return spectral_diffusion(x, self.time, ops.evals[:k], ops.evecs[:, :k], ops.mass)


# --------------------------------------------------------------------------
# gradient features, MLP, block
# --------------------------------------------------------------------------


class _SparseProduct(torch.autograd.Function):
    """``a @ x`` for a constant sparse ``a`` whose transpose ``a_t`` is at hand (twice differentiable)."""

    @staticmethod
    def forward(ctx, a: Tensor, a_t: Tensor, x: Tensor) -> Tensor:
        ctx.a, ctx.a_t = a, a_t
        return a @ x

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[None, None, Tensor]:
        return None, None, _SparseProduct.apply(ctx.a_t, ctx.a, grad_out)


def tangent_gradients(x: Tensor, ops: TorchOperators) -> tuple[Tensor, Tensor]:
    """The gradient of each channel in each vertex's tangent frame: ``(gx, gy)``, each ``(N, C)``, 1/m."""
    g = _SparseProduct.apply(ops.grad, ops.grad_t, x)
    return g[: ops.n_verts], g[ops.n_verts:]


class SpatialGradientFeatures(nn.Module):
    """Scalars from tangent gradients: ``tanh(<g_c, (A g)_c>)`` per channel.

    ``g`` is the ``(N, C)`` field of 2-vectors (one per channel) from
    :func:`tangent_gradients`, and ``A`` a learned ``C x C`` linear map of
    those vectors. With ``with_rotations`` (the paper's choice) ``A`` is
    complex-linear, ``A = A_re + i A_im``: it can rotate each gradient as well
    as scale and mix channels. Because a complex-linear map commutes with a
    common rotation of all of a vertex's gradients, the features do not depend
    on which tangent basis each vertex uses, and so are invariant to rigid
    motions of the surface. ``A_im`` makes them sensitive to orientation: a
    reflection (flipping a normal) changes the sign of its term, so normals
    must be consistently oriented; ``with_rotations=False`` (real ``A`` only)
    drops that sensitivity.

    Input ``(gx, gy)`` each ``(N, C)``; output ``(N, C)`` in (-1, 1).
    """

    def __init__(self, channels: int, with_rotations: bool = True) -> None:
        super().__init__()
        self.with_rotations = with_rotations
        self.A_re = nn.Linear(channels, channels, bias=False)
        self.A_im = nn.Linear(channels, channels, bias=False) if with_rotations else None

    def forward(self, gx: Tensor, gy: Tensor) -> Tensor:
        bx, by = self.A_re(gx), self.A_re(gy)
        if self.A_im is not None:  # (A_re + i A_im)(gx + i gy)
            bx, by = bx - self.A_im(gy), by + self.A_im(gx)
        return torch.tanh(gx * bx + gy * by)


class MiniMLP(nn.Sequential):
    """Per-vertex MLP: ``Linear`` layers of ``sizes``, ReLU between, dropout before all but the first.

    ``(N, sizes[0])`` -> ``(N, sizes[-1])``; no activation after the last layer.
    """

    def __init__(self, sizes: Sequence[int], dropout: float = 0.0) -> None:
        if len(sizes) < 2:
            raise ValueError(f"MiniMLP needs at least an input and an output size, got {list(sizes)}")
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(sizes)):
            if i > 0:
                layers.append(nn.ReLU())
                if dropout > 0:
                    layers.append(nn.Dropout(dropout))
            layers.append(nn.Linear(a, b))
        super().__init__(*layers)


class DiffusionNetBlock(nn.Module):
    """Diffusion, then gradient features, then an MLP on all three, added to the input.

    ``(N, width)`` -> ``(N, width)``. ``mlp_hidden`` are the MLP's hidden sizes
    (its input is ``3 * width``, or ``2 * width`` without gradient features).
    """

    def __init__(self, width: int, mlp_hidden: Sequence[int], *, dropout: float = 0.0,
                 method: str = "auto", k: int | None = None, init_time: float = 0.0, dense_max: int = 256,
                 with_gradient_features: bool = True, with_rotations: bool = True) -> None:
        super().__init__()
        self.diffusion = LearnedTimeDiffusion(width, method=method, k=k, init_time=init_time,
                                              dense_max=dense_max)
        self.gradient_features = (SpatialGradientFeatures(width, with_rotations)
                                  if with_gradient_features else None)
        n_in = (3 if with_gradient_features else 2) * width
        self.mlp = MiniMLP([n_in, *mlp_hidden, width], dropout=dropout)

    def forward(self, x: Tensor, ops: TorchOperators) -> Tensor:
        diffused = self.diffusion(x, ops)
        parts = [x, diffused]
        if self.gradient_features is not None:
            parts.append(self.gradient_features(*tangent_gradients(diffused, ops)))
        return x + self.mlp(torch.cat(parts, dim=-1))


# --------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class DiffusionNetConfig:
    """Hyper-parameters of a :class:`DiffusionNet`.

    Attributes:
        width: channels inside the blocks.
        blocks: number of :class:`DiffusionNetBlock`.
        k: eigenpairs the spectral diffusion uses; compute operators with at least this many.
        in_channels, out_channels: per-vertex input and output sizes (3: xyz).
        mlp_hidden: the blocks' MLP hidden sizes; None: ``(width, width)``.
        dropout: probability in the MLPs (the reference implementation uses 0.5).
        method: diffusion method, one of :data:`DIFFUSION_METHODS`.
        dense_max: "auto" uses the dense implicit step up to this many vertices.
        init_time: initial diffusion time of every channel, m^2.
        with_gradient_features, with_rotations: see :class:`SpatialGradientFeatures`.
    """

    width: int = 32
    blocks: int = 2
    k: int = 32
    in_channels: int = 3
    out_channels: int = 32
    mlp_hidden: tuple[int, ...] | None = None
    dropout: float = 0.0
    method: str = "auto"
    dense_max: int = 256
    init_time: float = 0.0
    with_gradient_features: bool = True
    with_rotations: bool = True

    def __post_init__(self) -> None:
        for name in ("width", "blocks", "k", "in_channels", "out_channels"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DiffusionNetConfig.{name} must be an integer >= 1, got {value!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"DiffusionNetConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.method not in DIFFUSION_METHODS:
            raise ValueError(f"DiffusionNetConfig.method must be one of {DIFFUSION_METHODS}, got {self.method!r}")
        if self.init_time < 0:
            raise ValueError(f"DiffusionNetConfig.init_time must be >= 0 (m^2), got {self.init_time}")

    @property
    def hidden(self) -> tuple[int, ...]:
        return (self.width, self.width) if self.mlp_hidden is None else tuple(self.mlp_hidden)

    @classmethod
    def tiny(cls, **overrides) -> DiffusionNetConfig:
        """CPU-sized: width 32, 2 blocks, k 32, no dropout (about 15k parameters)."""
        return replace(cls(width=32, blocks=2, k=32, dropout=0.0), **overrides)

    @classmethod
    def paper(cls, **overrides) -> DiffusionNetConfig:
        """The reference DiffusionNet size: width 128, 4 blocks, k 128, dropout 0.5."""
        return replace(cls(width=128, blocks=4, k=128, out_channels=128, dropout=0.5), **overrides)


class DiffusionNet(nn.Module):
    """Linear ``in -> width``, :attr:`DiffusionNetConfig.blocks` blocks, linear ``width -> out``.

    ``forward(x (N, in_channels), ops) -> (N, out_channels)`` per vertex; pool
    with :func:`area_weighted_mean` for one vector per surface. The operators
    must have at least ``config.k`` eigenpairs (unless the dense implicit
    diffusion is used; see :class:`LearnedTimeDiffusion`).
    """

    def __init__(self, config: DiffusionNetConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.first = nn.Linear(c.in_channels, c.width)
        self.blocks = nn.ModuleList(
            DiffusionNetBlock(c.width, c.hidden, dropout=c.dropout, method=c.method, k=c.k, init_time=c.init_time,
                              dense_max=c.dense_max, with_gradient_features=c.with_gradient_features,
                              with_rotations=c.with_rotations)
            for _ in range(c.blocks))
        self.last = nn.Linear(c.width, c.out_channels)

    def forward(self, x: Tensor, ops: TorchOperators) -> Tensor:
        _check_features(x, ops, self.config.in_channels, "DiffusionNet")
        x = self.first(x)
        for block in self.blocks:
            x = block(x, ops)
        return self.last(x)


def _check_features(x: Tensor, ops: TorchOperators, channels: int, who: str) -> None:
    if x.ndim != 2 or x.shape[0] != ops.n_verts or x.shape[1] != channels:
        raise ValueError(f"{who}: features must be (N, C) = ({ops.n_verts}, {channels}) for these operators, "
                         f"got {tuple(x.shape)}")
    if x.dtype != ops.mass.dtype or x.device != ops.mass.device:
        raise ValueError(f"{who}: features are {x.dtype} on {x.device} but the operators {ops.mass.dtype} on "
                         f"{ops.mass.device}; move them with ops.to(device, dtype)")


# --------------------------------------------------------------------------
# pooling and input features
# --------------------------------------------------------------------------


def area_weighted_mean(x: Tensor, mass: Tensor) -> Tensor:
    """``sum_i mass_i x_i / sum_i mass_i``: ``(N, C)`` -> ``(C,)``, an integral mean over the surface.

    Weighting by area (not by vertex) is what makes it agree between a coarse
    and a fine mesh, or a cloud, of the same surface.
    """
    return (mass.unsqueeze(-1) * x).sum(dim=0) / mass.sum()


def xyz_features(verts: Tensor, mass: Tensor) -> Tensor:
    """Input features: positions ``(N, 3)`` in meters, centred at the area-weighted centroid.

    Centring removes translation (the operators are already translation
    invariant); the size is kept, since a face's metric size is information.
    Not rotation invariant: MAGE's inputs are aligned heads.
    """
    verts = torch.as_tensor(verts, dtype=mass.dtype, device=mass.device)
    return verts - area_weighted_mean(verts, mass)


def heat_kernel_signature(evals: Tensor, evecs: Tensor, times: Tensor) -> Tensor:
    """Heat kernel signature (Sun et al. 2009): ``HKS(x, t) = sum_j exp(-lambda_j t) phi_j(x)^2``.

    Args:
        evals: ``(k,)`` 1/m^2; evecs: ``(N, k)`` M-orthonormal; times: ``(T,)`` m^2.

    Returns:
        ``(N, T)``, 1/m^2: the heat that stays at ``x`` after time ``t``, an
        intrinsic (isometry-invariant) descriptor. Truncating to ``k``
        eigenpairs is accurate for ``t >> 1 / lambda_k`` (see :func:`hks_times`).
    """
    times = torch.as_tensor(times, dtype=evals.dtype, device=evals.device)
    return evecs.square() @ torch.exp(-evals.unsqueeze(-1) * times.unsqueeze(0))


def hks_times(evals: Tensor, count: int = 16) -> Tensor:
    """``count`` log-spaced HKS times from ``4 ln 10 / lambda_max`` to ``4 ln 10 / lambda_1``, m^2.

    Sun et al.'s range: below it the truncated sum is inaccurate, above it every
    point looks alike. ``lambda_1`` is the first eigenvalue clearly above 0.
    """
    positive = evals[evals > 1e-8 * evals.max().clamp_min(1e-300)]
    if positive.numel() == 0:
        raise ValueError("hks_times: no positive eigenvalue")
    lo, hi = 4 * math.log(10) / positive.max(), 4 * math.log(10) / positive.min()
    return torch.logspace(math.log10(float(lo)), math.log10(float(hi)), count,
                          dtype=evals.dtype, device=evals.device)
