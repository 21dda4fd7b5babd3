"""The surface deformation network D_S: mapping networks, a hypernetwork and a SIREN.

``D(x; z) = x + Delta(x; z)`` maps points ``x`` of the template surface to the
surface of the face with latent ``z = [z_s; z_e] = [M_shape(beta); M_exp(psi)]``.
As in DIF-Net and the official LeGO code, ``Delta`` is a SIREN MLP
(``sin(omega * (W h + b))``) whose weights a hypernetwork computes from ``z``.
A FiLM variant (one shared SIREN, ``z`` scaling and shifting each layer's
pre-activation) is available for comparison.

All network arithmetic happens in one normalized frame, ``x_n = (x - centre) /
scale``, fixed from the template when the network is built and stored with it;
the public methods take and return meters.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

__all__ = [
    "MAX_SIZE", "MAX_LAYERS", "NetConfig", "MappingNetwork", "HyperSiren", "FilmSiren",
    "SurfaceDeformationNetwork", "count_parameters",
]

#: Upper bounds of one NetConfig size (a width, a code size) and of one layer count: far above
#: anything useful (the paper's widest layer is 512), low enough that shapes stay in int64.
MAX_SIZE = 1 << 20
MAX_LAYERS = 256


def _checked_int(name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an ``int`` in ``[lo, hi]``, or ``ValueError`` naming the field.

    Booleans and floats are refused (``True`` or ``64.0`` in a config is a mistake, not a size).
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= int(value) <= hi:
        raise ValueError(f"{name} must be an integer from {lo} to {hi}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class NetConfig:
    """Sizes of D_S. ``preset("tiny" | "face" | "paper", n_shape, n_expr)`` gives the presets."""

    n_shape: int
    n_expr: int
    z_shape: int = 32
    z_expr: int = 16
    shape_hidden: tuple[int, ...] = (64,)
    expr_hidden: tuple[int, ...] = (32,)
    siren_width: int = 64
    siren_hidden_layers: int = 3
    omega: float = 30.0
    hyper_hidden: int = 64
    hyper_hidden_layers: int = 1
    conditioning: str = "hyper"  # "hyper" (reference) or "film"

    def __post_init__(self) -> None:
        # Configs also come from files (checkpoints), so every field is type- and range-checked
        # here: a string or a float where a size belongs would otherwise surface much later as
        # an obscure torch error, and an absurd size as an attempt to allocate it.
        if not isinstance(self.conditioning, str) or self.conditioning not in ("hyper", "film"):
            raise ValueError(f"conditioning must be 'hyper' or 'film', got {self.conditioning!r}")
        sizes = ("n_shape", "n_expr", "z_shape", "z_expr", "siren_width", "hyper_hidden")
        for name in sizes:
            object.__setattr__(self, name, _checked_int(name, getattr(self, name), 1, MAX_SIZE))
        object.__setattr__(self, "siren_hidden_layers",
                           _checked_int("siren_hidden_layers", self.siren_hidden_layers, 1, MAX_LAYERS))
        object.__setattr__(self, "hyper_hidden_layers",
                           _checked_int("hyper_hidden_layers", self.hyper_hidden_layers, 0, MAX_LAYERS))
        for name in ("shape_hidden", "expr_hidden"):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)) or len(value) > MAX_LAYERS:
                raise ValueError(f"{name} must be a list of at most {MAX_LAYERS} layer sizes, got {value!r}")
            object.__setattr__(self, name, tuple(_checked_int(f"{name}[{i}]", v, 1, MAX_SIZE)
                                                 for i, v in enumerate(value)))
        omega = self.omega
        if isinstance(omega, bool) or not isinstance(omega, numbers.Real) or not (0 < float(omega) < math.inf):
            raise ValueError(f"omega must be a positive finite number, got {omega!r}")
        object.__setattr__(self, "omega", float(omega))

    @property
    def z_dim(self) -> int:
        return self.z_shape + self.z_expr

    @classmethod
    def preset(cls, name: str, n_shape: int, n_expr: int, **overrides: Any) -> "NetConfig":
        """``tiny``: CPU-sized for the procedural head; ``face``: CPU-sized for a real face (the ICT
        head: 40 identity modes and 53 expressions need wider codes than the tiny head's, z_s 64 and
        z_e 64, and a hypernetwork of rank 96 >= the 93 coefficients, with the tiny SIREN: 0.93 M
        weights, 3.7 MB, so that a D_T per style still ships); ``paper``: LeGO's sizes (z_s 256 via 512-256-256 from 300 beta,
        z_e 64 via 128-64-64 from 100 psi, SIREN width 256 with 3 hidden layers, hypernetwork hidden 256)."""
        presets = {
            "tiny": dict(),
            "face": dict(z_shape=64, z_expr=64, shape_hidden=(128,), expr_hidden=(128,), hyper_hidden=96),
            "paper": dict(z_shape=256, z_expr=64, shape_hidden=(512, 256), expr_hidden=(128, 64),
                          siren_width=256, siren_hidden_layers=3, hyper_hidden=256, hyper_hidden_layers=1),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
        return cls(n_shape=n_shape, n_expr=n_expr, **{**presets[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["shape_hidden"], d["expr_hidden"] = list(self.shape_hidden), list(self.expr_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NetConfig":
        """The inverse of ``to_dict``; ``ValueError`` naming the field for unknown, missing
        (``n_shape``, ``n_expr``; the others have defaults) or invalid fields."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a NetConfig must be given as a dict, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(str(k) for k in d if k not in known)
        if unknown:
            raise ValueError(f"unknown NetConfig fields {unknown}")
        missing = [name for name in ("n_shape", "n_expr") if name not in d]
        if missing:
            raise ValueError(f"missing NetConfig fields {missing}")
        # Missing list fields keep their defaults; __post_init__ turns lists into tuples.
        return cls(**d)


def _mlp(sizes: list[int], final_activation: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or final_activation:
            layers.append(nn.LeakyReLU(0.2))
    return nn.Sequential(*layers)


class MappingNetwork(nn.Module):
    """MLP from 3DMM coefficients to a latent code: ``(B, n_in) -> (B, n_out)``."""

    def __init__(self, n_in: int, hidden: tuple[int, ...], n_out: int) -> None:
        super().__init__()
        self.net = _mlp([n_in, *hidden, n_out])

    def forward(self, coefficients: Tensor) -> Tensor:
        return self.net(coefficients)


def _siren_shapes(width: int, hidden_layers: int) -> list[tuple[int, int]]:
    """(out, in) of each SIREN layer: 3 -> width, (hidden_layers - 1) x width -> width, width -> 3."""
    return [(width, 3)] + [(width, width)] * (hidden_layers - 1) + [(3, width)]


def _siren_init(out_f: int, in_f: int, first: bool, omega: float, generator: torch.Generator) -> Tensor:
    """SIREN initialization (Sitzmann et al. 2020): ``(out, in + 1)`` weights with the bias last."""
    bound = 1.0 / in_f if first else math.sqrt(6.0 / in_f) / omega
    w = (torch.rand(out_f, in_f, generator=generator) * 2 - 1) * bound
    b = (torch.rand(out_f, 1, generator=generator) * 2 - 1) * (1.0 / math.sqrt(in_f))
    return torch.cat([w, b], 1)


class HyperSiren(nn.Module):
    """SIREN ``Delta(x)`` whose every layer's weights a hypernetwork predicts from ``z``.

    Each layer has its own hypernetwork MLP ``z -> [W | b]``; its last layer's
    bias holds the SIREN initialization and its weights start small, so at
    initialization every z gives (nearly) the same well-initialized SIREN. The
    final SIREN layer starts at exactly zero: D starts as the identity map.
    """

    def __init__(self, cfg: NetConfig, generator: torch.Generator) -> None:
        super().__init__()
        self.omega = cfg.omega
        self.shapes = _siren_shapes(cfg.siren_width, cfg.siren_hidden_layers)
        self.hyper = nn.ModuleList()
        for i, (out_f, in_f) in enumerate(self.shapes):
            net = _mlp([cfg.z_dim] + [cfg.hyper_hidden] * cfg.hyper_hidden_layers + [out_f * (in_f + 1)])
            last = net[-1]
            assert isinstance(last, nn.Linear)
            with torch.no_grad():
                if i == len(self.shapes) - 1:
                    last.weight.zero_()
                    last.bias.zero_()
                else:
                    last.weight.mul_(1e-2)
                    last.bias.copy_(_siren_init(out_f, in_f, i == 0, cfg.omega, generator).reshape(-1))
            self.hyper.append(net)

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        """``x (B, P, 3)`` normalized points, ``z (B, Z)`` -> ``Delta (B, P, 3)``."""
        h = x
        for i, ((out_f, in_f), net) in enumerate(zip(self.shapes, self.hyper)):
            params = net(z).reshape(-1, out_f, in_f + 1)
            w, b = params[..., :in_f], params[..., in_f]
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
            if i < len(self.shapes) - 1:
                h = torch.sin(self.omega * h)
        return h


class FilmSiren(nn.Module):
    """One shared SIREN; ``z`` gives each hidden layer a scale and shift (FiLM)."""

    def __init__(self, cfg: NetConfig, generator: torch.Generator) -> None:
        super().__init__()
        self.omega = cfg.omega
        self.shapes = _siren_shapes(cfg.siren_width, cfg.siren_hidden_layers)
        self.weights = nn.ParameterList()
        for i, (out_f, in_f) in enumerate(self.shapes):
            p = _siren_init(out_f, in_f, i == 0, cfg.omega, generator)
            if i == len(self.shapes) - 1:
                p.zero_()
            self.weights.append(nn.Parameter(p))
        n_film = 2 * cfg.siren_width * (len(self.shapes) - 1)
        self.film = _mlp([cfg.z_dim] + [cfg.hyper_hidden] * cfg.hyper_hidden_layers + [n_film])
        with torch.no_grad():
            self.film[-1].weight.mul_(1e-2)
            self.film[-1].bias.zero_()

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        film = self.film(z).reshape(z.shape[0], len(self.shapes) - 1, 2, -1)
        h = x
        for i, ((_, in_f), p) in enumerate(zip(self.shapes, self.weights)):
            h = h @ p[:, :in_f].T + p[:, in_f]
            if i < len(self.shapes) - 1:
                gamma, beta = film[:, i, 0].unsqueeze(1), film[:, i, 1].unsqueeze(1)
                h = torch.sin(self.omega * ((1 + gamma) * h + beta))
        return h


class SurfaceDeformationNetwork(nn.Module):
    """D_S: mapping networks + a conditioned deformation field over the template surface.

    Args:
        cfg: sizes (``NetConfig.preset``).
        centre: ``(3,)`` meters, the normalized frame's origin (the template's bbox centre).
        scale: meters per normalized unit (half the template's largest bbox side).
        seed: initialization seed (the SIREN init and the torch default init).
    """

    def __init__(self, cfg: NetConfig, centre: Tensor, scale: float, seed: int = 0) -> None:
        super().__init__()
        self.cfg = cfg
        generator = torch.Generator().manual_seed(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.map_shape = MappingNetwork(cfg.n_shape, cfg.shape_hidden, cfg.z_shape)
            self.map_expr = MappingNetwork(cfg.n_expr, cfg.expr_hidden, cfg.z_expr)
            self.deform = (HyperSiren if cfg.conditioning == "hyper" else FilmSiren)(cfg, generator)
        centre = torch.as_tensor(centre, dtype=torch.float32).reshape(3)
        if not (float(scale) > 0 and math.isfinite(float(scale))):
            raise ValueError(f"frame scale must be a positive number of meters, got {scale}")
        self.register_buffer("centre", centre)
        self.register_buffer("scale", torch.tensor(float(scale)))

    @classmethod
    def for_model(cls, model, preset: str = "tiny", seed: int = 0, **overrides: Any) -> "SurfaceDeformationNetwork":
        """A network sized for a ``MorphableModel``, its frame fixed from the template."""
        v = model.v_template
        lo, hi = v.min(0).values, v.max(0).values
        cfg = NetConfig.preset(preset, model.n_shape, model.n_expr, **overrides)
        return cls(cfg, (lo + hi) / 2, float((hi - lo).max() / 2), seed=seed)

    @property
    def frame(self) -> dict[str, Any]:
        return {"centre": self.centre.tolist(), "scale": float(self.scale)}

    # -- latents ----------------------------------------------------------------------------
    def encode(self, shape: Tensor, expression: Tensor) -> Tensor:
        """``z = [M_shape(beta); M_exp(psi)]``: ``(B, S), (B, E) -> (B, z_s + z_e)``."""
        if shape.shape[-1] != self.cfg.n_shape or expression.shape[-1] != self.cfg.n_expr:
            raise ValueError(f"expected beta (B, {self.cfg.n_shape}) and psi (B, {self.cfg.n_expr}), "
                             f"got {tuple(shape.shape)} and {tuple(expression.shape)}")
        return torch.cat([self.map_shape(shape), self.map_expr(expression)], -1)

    def split(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """``z -> (z_s, z_e)``."""
        return z[..., : self.cfg.z_shape], z[..., self.cfg.z_shape :]

    # -- deformation --------------------------------------------------------------------------
    def deform_points(self, points: Tensor, z: Tensor) -> Tensor:
        """Deform template-surface points.

        Args:
            points: ``(P, 3)`` or ``(B, P, 3)`` meters, on the template surface.
            z: ``(B, Z)`` latent codes.
        Returns:
            ``(B, P, 3)`` meters.
        """
        if z.ndim != 2 or z.shape[1] != self.cfg.z_dim:
            raise ValueError(f"z must be (B, {self.cfg.z_dim}), got {tuple(z.shape)}")
        if points.ndim == 2:
            points = points.unsqueeze(0).expand(z.shape[0], -1, -1)
        if points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] != z.shape[0]:
            raise ValueError(f"points must be (P, 3) or (B={z.shape[0]}, P, 3), got {tuple(points.shape)}")
        x = (points - self.centre) / self.scale
        return (x + self.deform(x, z)) * self.scale + self.centre

    def deform_template(self, model, z: Tensor) -> Tensor:
        """The template's vertices deformed: ``(B, N, 3)``."""
        return self.deform_points(model.v_template.to(z.device), z)

    def deform_mesh(self, verts: Tensor, z: Tensor, chunk: int = 65536) -> Tensor:
        """Vertices ``(V, 3)`` of any mesh lying on the template surface (a remeshed
        template: the desired topology), deformed in chunks of points: ``(B, V, 3)``."""
        verts = torch.as_tensor(verts, dtype=torch.float32, device=z.device)
        return torch.cat([self.deform_points(verts[i:i + chunk], z) for i in range(0, len(verts), chunk)], 1)

    def forward(self, points: Tensor, shape: Tensor, expression: Tensor) -> Tensor:
        """``D_S(points; M(beta, psi))``: ``(P,3)|(B,P,3)`` meters -> ``(B, P, 3)`` meters."""
        return self.deform_points(points, self.encode(shape, expression))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())

