"""The tiny CNN encoder: its architecture, the network, and its files.

``TinyImageEncoder`` is the embedded default encoder: a five-layer strided CNN
(about 0.65 M parameters, 2.6 MB) trained in a few CPU minutes by
``lego.encoders.train.train_tiny_encoder``. ``load_tiny_encoder(path)`` reads
one; the shipped one loads with ``lego.assets.load_encoder()``.

Its files are lego checkpoints (``lego.checkpoints``, kind ``"tiny_encoder"``):
the ``net_config`` is the ``TinyEncoderArch`` plus ``normalize``, and loading
validates the arch (bounded sizes, ``MAX_TINY_PARAMETERS``) and checks every
stored tensor's shape against it before the network is allocated.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from os import PathLike
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor, nn

from lego.checkpoints import FORMAT, check_state, load_state, read_module, save_module
from lego.encoders.base import (
    EncoderModule,
    output_embeddings,
    resize_images,
    standardize,
)

__all__ = [
    "TINY_ENCODER_KIND", "TINY_ENCODER_FORMAT", "MAX_TINY_PARAMETERS", "TinyEncoderArch", "TinyImageEncoder",
    "load_tiny_encoder",
]

TINY_ENCODER_KIND = "tiny_encoder"
#: The tiny encoder's files are lego checkpoints (it once had its own format, "lego-tiny-encoder-v1").
TINY_ENCODER_FORMAT = FORMAT

#: The most parameters a ``TinyEncoderArch`` may describe (the shipped one has 0.65 M). With
#: the per-field bounds below, no stored arch can make ``load`` allocate more than ~200 MB.
MAX_TINY_PARAMETERS = 50_000_000
_BOUNDS = {"image_size": (8, 1024), "stem_kernel": (1, 15), "groups": (1, 2048), "pool_grid": (1, 16),
           "dim": (1, 4096)}
_MAX_LAYERS, _MAX_CHANNELS = 8, 2048


def _check_int(name: str, value: Any, lo: int, hi: int) -> None:
    # bool is an int to Python, and a float would make the layer sizes fractional
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer from {lo} to {hi}, got {value!r}")


@dataclass(frozen=True)
class TinyEncoderArch:
    """Sizes of ``TinyImageEncoder`` (stored in its files).

    Each entry of ``channels`` is a 3x3 (first: ``stem_kernel``) stride-2 conv +
    GroupNorm + ReLU, so five layers take 128 px to 4 px; the map is then
    average-pooled to ``pool_grid`` x ``pool_grid`` cells (keeping coarse
    layout: where a feature is matters for a face) and linearly projected.
    Every size is bounded (a file's arch is validated before anything is built).
    """

    image_size: int = 128
    channels: tuple[int, ...] = (24, 48, 96, 192, 192)
    stem_kernel: int = 5
    groups: int = 8
    pool_grid: int = 2
    dim: int = 128

    def __post_init__(self) -> None:
        for name, (lo, hi) in _BOUNDS.items():
            _check_int(name, getattr(self, name), lo, hi)
        if self.stem_kernel % 2 == 0:
            raise ValueError(f"stem_kernel must be odd, got {self.stem_kernel}")
        if not isinstance(self.channels, (tuple, list)) or not 1 <= len(self.channels) <= _MAX_LAYERS:
            raise ValueError(f"channels must be a list of 1 to {_MAX_LAYERS} layer widths, got {self.channels!r}")
        object.__setattr__(self, "channels", tuple(self.channels))
        for i, c in enumerate(self.channels):
            _check_int(f"channels[{i}]", c, 1, _MAX_CHANNELS)
            if c % self.groups:
                raise ValueError(f"channels {self.channels} must be positive multiples of groups={self.groups}")
        n = self.parameter_count()
        if n > MAX_TINY_PARAMETERS:
            raise ValueError(f"the arch describes {n:,} parameters, more than the {MAX_TINY_PARAMETERS:,} "
                             "a tiny encoder may have")

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """The state-dict names and shapes of ``TinyImageEncoder(self)``, computed without building it."""
        shapes: dict[str, tuple[int, ...]] = {"mean": (3,), "std": (3,)}
        cin = 3
        for i, c in enumerate(self.channels):  # features = [conv, norm, relu] * layers
            k = self.stem_kernel if i == 0 else 3
            shapes[f"features.{3 * i}.weight"] = (c, cin, k, k)
            shapes[f"features.{3 * i + 1}.weight"] = (c,)
            shapes[f"features.{3 * i + 1}.bias"] = (c,)
            cin = c
        shapes["head.weight"] = (self.dim, cin * self.pool_grid ** 2)
        shapes["head.bias"] = (self.dim,)
        return shapes

    def parameter_count(self) -> int:
        """Trainable parameters of the network (the ``mean``/``std`` buffers excluded)."""
        return sum(math.prod(s) for k, s in self.state_shapes().items() if k not in ("mean", "std"))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TinyEncoderArch":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown TinyEncoderArch fields {sorted(unknown)}")
        return cls(**d)


class TinyImageEncoder(EncoderModule):
    """The embedded default encoder: ``(B, H, W, 3)`` in [0, 1] -> ``(B, dim)``.

    Inputs of another size are resized to ``arch.image_size`` (bilinear,
    antialiased, center-cropped if not square), then normalized per channel
    with the ``mean``/``std`` buffers (set from the training renders by
    ``train_tiny_encoder``; 0.5/0.25 until then).

    Args:
        arch: the sizes.
        normalize: return L2-normalized embeddings (the training objective is
            cosine-based, so the norm carries no meaning).
        seed: initialization seed (a private generator: global RNG untouched).
    """

    def __init__(self, arch: TinyEncoderArch = TinyEncoderArch(), *, normalize: bool = True, seed: int = 0) -> None:
        super().__init__()
        self.arch = arch
        self.dim = arch.dim
        self.name = "tiny"
        self.normalize = bool(normalize)
        layers: list[nn.Module] = []
        cin = 3
        for i, c in enumerate(arch.channels):
            k = arch.stem_kernel if i == 0 else 3
            # No conv bias: GroupNorm right after removes it anyway.
            layers += [nn.Conv2d(cin, c, k, stride=2, padding=k // 2, bias=False), nn.GroupNorm(arch.groups, c),
                       nn.ReLU(inplace=True)]
            cin = c
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(arch.pool_grid)
        self.head = nn.Linear(cin * arch.pool_grid ** 2, arch.dim)
        self.register_buffer("mean", torch.full((3,), 0.5))
        self.register_buffer("std", torch.full((3,), 0.25))
        self.extra: dict[str, Any] = {}  # what `load` found beside the weights (training config, history)
        self._init_weights(seed)

    def _init_weights(self, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for m in self.modules():
                if isinstance(m, (nn.Conv2d, nn.Linear)):
                    fan_in = m.weight[0].numel()
                    m.weight.copy_(torch.randn(m.weight.shape, generator=g) * math.sqrt(2.0 / fan_in))
                    if m.bias is not None:
                        m.bias.zero_()

    def set_normalization(self, mean: Sequence[float] | Tensor, std: Sequence[float] | Tensor) -> None:
        """Per-channel input statistics (RGB, in [0, 1] units)."""
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(3)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(3)
        if not (std > 0).all():
            raise ValueError(f"std must be positive, got {std.tolist()}")
        self.mean.copy_(mean)
        self.std.copy_(std)

    def embed(self, images: Tensor) -> Tensor:
        x = images.to(device=self.mean.device, dtype=self.mean.dtype).permute(0, 3, 1, 2)
        s = self.arch.image_size
        x = standardize(resize_images(x, (s, s), mode="bilinear"), self.mean, self.std)
        # channels_last is the images' own (B, H, W, 3) layout, so this copies nothing at 128 px,
        # and oneDNN's convolutions are about 10% faster in it on CPU than in NCHW.
        x = self.features(x.contiguous(memory_format=torch.channels_last))
        return output_embeddings(self.head(self.pool(x).flatten(1)), self.normalize)

    def extra_repr(self) -> str:
        n = sum(p.numel() for p in self.parameters())
        return f"dim={self.dim}, image_size={self.arch.image_size}, params={n}, normalize={self.normalize}"

    # -- IO ---------------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """What rebuilds this network: the arch's fields plus ``normalize`` (a file's ``net_config``)."""
        return {**self.arch.to_dict(), "normalize": self.normalize}

    def save(self, path: str | PathLike, extra: dict[str, Any] | None = None) -> Path:
        """Write the weights with their config and id (and ``extra``: training config, history) atomically.

        A lego checkpoint of kind ``"tiny_encoder"`` (``lego.checkpoints.save_module``):
        a plain dict of tensors and builtins that ``torch.load(weights_only=True)`` reads.
        """
        return save_module(path, self, kind=TINY_ENCODER_KIND, config=self.config(), extra=extra)

    @classmethod
    def read(cls, path: str | PathLike) -> dict[str, Any]:
        """The file's dict (``weights_only=True``), its entries checked, with clear errors for foreign files."""
        return read_module(path, kind=TINY_ENCODER_KIND, what="a tiny-encoder file")

    @classmethod
    def load(cls, path: str | PathLike, *, expect_arch: TinyEncoderArch | None = None,
             map_location: str | torch.device | None = None) -> "TinyImageEncoder":
        """Rebuild an encoder from ``save``'s file (eval mode, parameters trainable).

        Nothing is allocated until the stored arch is valid and every stored tensor
        has the shape it implies.

        Raises:
            FileNotFoundError: no such file.
            ValueError: not a tiny-encoder file, an invalid or out-of-bounds stored arch,
                weights that do not fit it or fail their stored id, or an arch that
                differs from ``expect_arch``.
        """
        payload = cls.read(path)
        arch, normalize = _stored_arch(path, payload["net_config"])
        if expect_arch is not None and arch != expect_arch:
            a, b = arch.to_dict(), expect_arch.to_dict()
            diff = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
            raise ValueError(f"{path}: encoder arch differs from the expected one (stored, expected): {diff}")
        if payload["base_id"] is not None:
            raise ValueError(f"{path}: a tiny-encoder file stores all its weights, but this one is stored as its "
                             f"difference from the network with id {payload['base_id']!r} (file edited?)")
        check_state(path, payload["state_dict"], arch.state_shapes(), uncounted=("mean", "std"))
        enc = cls(arch, normalize=normalize)
        load_state(path, enc, payload)
        enc.extra = dict(payload["extra"])
        if map_location is not None:
            enc.to(map_location)
        return enc.eval()


def _stored_arch(path: str | PathLike, config: Mapping[str, Any]) -> tuple[TinyEncoderArch, bool]:
    """A file's ``(arch, normalize)``; ``ValueError`` naming the file and the field."""
    d = dict(config)
    # save writes every field, so a missing one means an edited or foreign file; a default
    # could silently build another network than the one the weights were trained as.
    missing = [f.name for f in fields(TinyEncoderArch) if f.name not in d] + ["normalize"] * ("normalize" not in d)
    if missing:
        raise ValueError(f"{path}: net_config lacks the fields {missing} (file edited or not written by lego)")
    normalize = d.pop("normalize")
    if not isinstance(normalize, bool):
        raise ValueError(f"{path}: net_config normalize must be true or false, got {normalize!r}")
    try:
        return TinyEncoderArch.from_dict(d), normalize
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: invalid stored encoder arch: {exc}") from None


def load_tiny_encoder(path: str | PathLike, *, device: str | torch.device | None = None,
                      frozen: bool = True) -> TinyImageEncoder:
    """A saved tiny encoder, in eval mode and by default frozen (the shipped one: ``lego.assets.load_encoder``).

    Raises:
        FileNotFoundError: the file is missing; says how to make it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"tiny encoder weights not found at {path}; train them with `lego train-encoder` (a few CPU minutes)")
    enc = TinyImageEncoder.load(path, map_location=device)
    return enc.freeze() if frozen else enc
