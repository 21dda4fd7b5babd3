"""Image encoders ``E``: renders ``(B, H, W, 3)`` in [0, 1] to embeddings ``(B, D)``.

LeGO's image losses compare encoder embeddings of renders (``lego.losses``),
and fine-tuning backpropagates through the encoder into the mesh, so every
encoder here is differentiable with respect to its input images. Two encoders
share the ``ImageEncoder`` protocol:

* ``TinyImageEncoder``: the embedded default, a five-layer strided CNN (about
  0.65 M parameters, 2.6 MB) trained in a few CPU minutes by
  ``train_tiny_encoder`` on renders of the synthetic head through the rig of
  ``lego.render``, with a contrastive objective that makes both identity
  changes and non-linear "shape style" warps move the embedding while
  camera/light jitter does not. ``load_tiny_encoder()`` reads the shipped
  ``data/synthetic/tiny_encoder.pt``.
* ``OpenCLIPEncoder``: a real CLIP image tower through ``open_clip`` (optional
  dependency, ``pip install lego[clip]``), loaded from a local checkpoint; a
  pretrained *tag* downloads weights and is refused unless
  ``allow_network=True``.

Both return L2-normalized embeddings by default (``normalize=True``): the
losses only use directions, and CLIP's embedding norm carries no meaning.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field, fields
from os import PathLike
from pathlib import Path
from typing import Any, Protocol, Sequence, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from lego.utils import atomic_path, data_dir, default_device, read_format_file, warmup_cosine_lr

TINY_ENCODER_FORMAT = "lego-tiny-encoder-v1"
TINY_ENCODER_FILE = "tiny_encoder.pt"
# Renders may overshoot [0, 1] by rounding (soft blending, bicubic resampling upstream);
# anything beyond this is a caller passing 0-255 images or unnormalized tensors.
_RANGE_TOL = 1e-3


# -- the protocol and the shared base --------------------------------------------------------


@runtime_checkable
class ImageEncoder(Protocol):
    """What the losses need from an encoder.

    ``encode(images)`` maps ``(B, H, W, 3)`` float images in [0, 1] (RGB, any
    H, W: the encoder resizes) to ``(B, dim)`` embeddings and is differentiable
    with respect to ``images``. ``name`` labels the encoder in logs and files.
    """

    dim: int
    name: str

    def encode(self, images: Tensor) -> Tensor: ...


def check_images(images: Any, what: str = "images") -> Tensor:
    """Validate ``(B, H, W, 3)`` float images in [0, 1]; return them unchanged.

    Raises:
        ValueError: not a floating tensor of that shape, non-finite, or values
            outside [0, 1] (beyond a 1e-3 tolerance for resampling overshoot).
    """
    if not isinstance(images, Tensor):
        raise ValueError(f"{what} must be a torch.Tensor (B, H, W, 3), got {type(images).__name__}")
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"{what} must be (B, H, W, 3) RGB, got shape {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"{what} must be a floating tensor in [0, 1], got {images.dtype} (divide 0-255 images by 255)")
    if images.shape[0] == 0 or images.shape[1] < 2 or images.shape[2] < 2:
        raise ValueError(f"{what} must hold at least one image of at least 2x2 pixels, got {tuple(images.shape)}")
    with torch.no_grad():
        lo, hi = torch.aminmax(images.detach())
        lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{what} hold NaN or infinite values")
    if lo < -_RANGE_TOL or hi > 1 + _RANGE_TOL:
        raise ValueError(f"{what} must be in [0, 1], got values in [{lo:.4g}, {hi:.4g}]")
    return images


def resize_images(images: Tensor, size: tuple[int, int], *, mode: str = "bicubic",
                  resize_mode: str = "shortest", fill: float = 0.0) -> Tensor:
    """Differentiable resize of ``(B, 3, H, W)`` to ``(B, 3, *size)``.

    ``resize_mode`` follows open_clip's inference preprocessing: ``"shortest"``
    scales the shorter side to fit and center-crops, ``"longest"`` scales the
    longer side to fit and pads with ``fill``, ``"squash"`` ignores the aspect
    ratio. Antialiasing is on so that downsampling matches PIL (whose bicubic
    and bilinear filters are antialiased, as torch's are with ``antialias=True``).
    """
    th, tw = size
    h, w = images.shape[-2:]
    if (h, w) == (th, tw):
        return images
    if resize_mode == "squash":
        return F.interpolate(images, size=(th, tw), mode=mode, align_corners=False, antialias=True)
    if resize_mode not in ("shortest", "longest"):
        raise ValueError(f"resize_mode must be 'shortest', 'longest' or 'squash', got {resize_mode!r}")
    if resize_mode == "shortest" and th == tw:
        # torchvision's Resize(int): the short side becomes `th`, the long side is truncated.
        short, long_ = (h, w) if h <= w else (w, h)
        new_long = int(th * long_ / short)
        nh, nw = (th, new_long) if h <= w else (new_long, th)
    else:
        rh, rw = h / th, w / tw
        ratio = min(rh, rw) if resize_mode == "shortest" else max(rh, rw)
        nh, nw = max(1, round(h / ratio)), max(1, round(w / ratio))
    x = F.interpolate(images, size=(nh, nw), mode=mode, align_corners=False, antialias=True)
    if nh < th or nw < tw:  # "longest": pad to the target, centred like CenterCropOrPad
        pt, pl = (th - nh) // 2, (tw - nw) // 2
        x = F.pad(x, (pl, tw - nw - pl, pt, th - nh - pt), value=fill)
        nh, nw = x.shape[-2:]
    top, left = round((nh - th) / 2.0), round((nw - tw) / 2.0)  # torchvision's CenterCrop
    return x[..., top:top + th, left:left + tw]


def freeze(module: nn.Module) -> nn.Module:
    """Eval mode and no parameter gradients; gradients still flow to the inputs."""
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


def unfreeze(module: nn.Module) -> nn.Module:
    """Train mode and parameter gradients on (to fine-tune the encoder itself)."""
    module.train()
    for p in module.parameters():
        p.requires_grad_(True)
    return module


class EncoderModule(nn.Module):
    """``nn.Module`` base of the encoders: ``encode`` validates, then calls ``embed``.

    Subclasses implement ``embed(images (B, H, W, 3)) -> (B, dim)`` on already
    validated images and set ``dim`` and ``name``.
    """

    dim: int
    name: str

    def embed(self, images: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def encode(self, images: Tensor) -> Tensor:
        """``(B, H, W, 3)`` float in [0, 1] -> ``(B, dim)``; differentiable w.r.t. ``images``."""
        return self.embed(check_images(images))

    def forward(self, images: Tensor) -> Tensor:
        return self.encode(images)

    def freeze(self) -> "EncoderModule":
        """See ``freeze``: the usual state while fine-tuning a mesh through the encoder."""
        freeze(self)
        return self

    def unfreeze(self) -> "EncoderModule":
        unfreeze(self)
        return self

    @property
    def frozen(self) -> bool:
        """True when no parameter requires a gradient."""
        return not any(p.requires_grad for p in self.parameters())

    @property
    def device(self) -> torch.device:
        for t in self.parameters():
            return t.device
        for t in self.buffers():
            return t.device
        return torch.device("cpu")


def cosine_matrix(a: Tensor, b: Tensor | None = None) -> Tensor:
    """Pairwise cosine similarities of ``(N, D)`` and ``(M, D)`` embeddings: ``(N, M)``."""
    b = a if b is None else b
    return F.normalize(a, dim=-1) @ F.normalize(b, dim=-1).T


# -- the tiny CNN ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TinyEncoderArch:
    """Sizes of ``TinyImageEncoder`` (stored in its files).

    Each entry of ``channels`` is a 3x3 (first: ``stem_kernel``) stride-2 conv +
    GroupNorm + ReLU, so five layers take 128 px to 4 px; the map is then
    average-pooled to ``pool_grid`` x ``pool_grid`` cells (keeping coarse
    layout: where a feature is matters for a face) and linearly projected.
    """

    image_size: int = 128
    channels: tuple[int, ...] = (24, 48, 96, 192, 192)
    stem_kernel: int = 5
    groups: int = 8
    pool_grid: int = 2
    dim: int = 128

    def __post_init__(self) -> None:
        if self.image_size < 8 or self.dim < 1 or self.pool_grid < 1 or not self.channels:
            raise ValueError(f"invalid TinyEncoderArch {self}")
        if self.stem_kernel < 1 or self.stem_kernel % 2 == 0:
            raise ValueError(f"stem_kernel must be odd, got {self.stem_kernel}")
        for c in self.channels:
            if c < 1 or c % self.groups:
                raise ValueError(f"channels {self.channels} must be positive multiples of groups={self.groups}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TinyEncoderArch":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown TinyEncoderArch fields {sorted(unknown)}")
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(int(c) for c in d["channels"])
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
        x = resize_images(x, (s, s), mode="bilinear")
        x = (x - self.mean[:, None, None]) / self.std[:, None, None]
        # channels_last is the images' own (B, H, W, 3) layout, so this copies nothing at 128 px,
        # and oneDNN's convolutions are about 10% faster in it on CPU than in NCHW.
        x = self.features(x.contiguous(memory_format=torch.channels_last))
        e = self.head(self.pool(x).flatten(1))
        return F.normalize(e, dim=-1) if self.normalize else e

    def extra_repr(self) -> str:
        n = sum(p.numel() for p in self.parameters())
        return f"dim={self.dim}, image_size={self.arch.image_size}, params={n}, normalize={self.normalize}"

    # -- IO ---------------------------------------------------------------------------------
    def save(self, path: str | PathLike, extra: dict[str, Any] | None = None) -> Path:
        """Write the weights with their arch (and ``extra``: training config, history) atomically.

        The file is a plain dict of tensors and builtins: ``torch.load(weights_only=True)`` reads it.
        """
        from lego.checkpoints import weights_id  # lazy: checkpoints imports the D_S network

        payload = {"format": TINY_ENCODER_FORMAT, "arch": self.arch.to_dict(), "normalize": self.normalize,
                   "id": weights_id(self), "state_dict": {k: v.detach().cpu().clone() for k, v in
                                                          self.state_dict().items()},
                   "extra": dict(extra or {})}
        path = Path(path)
        with atomic_path(path) as tmp:
            torch.save(payload, tmp)
        return path

    @classmethod
    def read(cls, path: str | PathLike) -> dict[str, Any]:
        """The raw file dict (``weights_only=True``), with clear errors for foreign files."""
        return read_format_file(path, TINY_ENCODER_FORMAT, "a tiny-encoder file")

    @classmethod
    def load(cls, path: str | PathLike, *, expect_arch: TinyEncoderArch | None = None,
             map_location: str | torch.device | None = None) -> "TinyImageEncoder":
        """Rebuild an encoder from ``save``'s file (eval mode, parameters trainable).

        Raises:
            FileNotFoundError: no such file.
            ValueError: not a tiny-encoder file, its weights do not fit its stored
                arch, they fail their stored id, or the arch differs from ``expect_arch``.
        """
        from lego.checkpoints import weights_id

        payload = cls.read(path)
        try:
            arch = TinyEncoderArch.from_dict(payload["arch"])
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(f"{path}: invalid stored encoder arch: {exc}") from exc
        if expect_arch is not None and arch != expect_arch:
            a, b = arch.to_dict(), expect_arch.to_dict()
            diff = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
            raise ValueError(f"{path}: encoder arch differs from the expected one (stored, expected): {diff}")
        enc = cls(arch, normalize=bool(payload.get("normalize", True)))
        try:
            enc.load_state_dict(payload["state_dict"])
        except (RuntimeError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: weights do not match the stored arch {arch}: {exc}") from exc
        if weights_id(enc) != payload.get("id"):
            raise ValueError(f"{path}: weights do not match the stored id (file corrupted?)")
        enc.extra = dict(payload.get("extra", {}))
        if map_location is not None:
            enc.to(map_location)
        return enc.eval()


def tiny_encoder_path() -> Path:
    """Where the shipped tiny encoder lives: ``data/synthetic/tiny_encoder.pt``."""
    return data_dir() / TINY_ENCODER_FILE


def load_tiny_encoder(path: str | PathLike | None = None, *, device: str | torch.device | None = None,
                      frozen: bool = True) -> TinyImageEncoder:
    """The shipped (or a given) tiny encoder, in eval mode and by default frozen.

    Raises:
        FileNotFoundError: the file is missing; says how to make it.
    """
    path = tiny_encoder_path() if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"tiny encoder weights not found at {path}; train them with `lego train-encoder` "
            f"(writes {tiny_encoder_path()}, a few CPU minutes)")
    enc = TinyImageEncoder.load(path, map_location=device)
    return enc.freeze() if frozen else enc


# -- random "style" warps for training ---------------------------------------------------------

# Regions a stylization changes; the neck is left alone (it is cut off in most views).
_WARP_REGIONS = ("face", "forehead", "nose", "left_eye", "right_eye", "mouth", "chin", "left_cheek",
                 "right_cheek", "left_ear", "right_ear")
# Landmarks scaled by landmark-anchored warps; pairs are scaled together (styles are symmetric).
_SCALE_ANCHORS = (("left_eye", "right_eye"), ("nose",), ("mouth",), ("chin",), ("left_ear", "right_ear"),
                  ("forehead",), ("left_cheek", "right_cheek"))


@dataclass(frozen=True)
class WarpConfig:
    """Random smooth non-3DMM warps (meters): Gaussian RBF bumps plus landmark-anchored scalings.

    Each warp sums ``bumps`` Gaussian displacement fields (peak ``amplitude``,
    width ``radius``, around random surface points of the face, half of them
    mirrored across x = 0) and, with probability ``scale_prob`` each, up to
    ``scalings`` landmark-anchored scalings by ``1 + gain`` fading out over
    ``scale_radius``. Widths are kept at least 1.3x the amplitude so that no
    bump folds the surface.
    """

    bumps: tuple[int, int] = (1, 4)
    amplitude: tuple[float, float] = (0.005, 0.02)
    radius: tuple[float, float] = (0.015, 0.04)
    mirror_prob: float = 0.5
    normal_weight: float = 0.7
    scalings: int = 2
    scale_prob: float = 0.5
    gain: tuple[float, float] = (-0.4, 0.8)
    scale_radius: tuple[float, float] = (0.015, 0.03)

    def __post_init__(self) -> None:
        if not 0 <= self.bumps[0] <= self.bumps[1] or self.scalings < 0:
            raise ValueError(f"bumps must be 0 <= lo <= hi and scalings >= 0, got {self.bumps}, {self.scalings}")
        for name in ("amplitude", "radius", "scale_radius"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi or (name != "amplitude" and lo <= 0):
                raise ValueError(f"{name} must be an increasing (lo, hi) of positive meters, got {(lo, hi)}")
        if self.gain[0] <= -1 or self.gain[0] > self.gain[1]:
            raise ValueError(f"gain must be (lo, hi) with -1 < lo <= hi (1 + gain is a scale), got {self.gain}")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "WarpConfig":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _uniform(lo: float, hi: float, shape: tuple[int, ...], g: torch.Generator) -> Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=g)


def random_style_warp(model, verts: Tensor, generator: torch.Generator,
                      config: WarpConfig = WarpConfig()) -> Tensor:
    """Randomly warp meshes in template topology with smooth non-3DMM displacements.

    Args:
        model: the ``MorphableModel`` (faces, regions, landmarks).
        verts: ``(B, N, 3)`` meters.
        generator: CPU generator; the warp is a function of its state only.
    Returns:
        ``(B, N, 3)`` warped vertices (each mesh gets its own random warp).
    """
    from lego.mesh import vertex_normals

    if verts.ndim != 3 or verts.shape[1:] != model.v_template.shape:
        raise ValueError(f"verts must be (B, {model.n_verts}, 3), got {tuple(verts.shape)}")
    b, dev = verts.shape[0], verts.device
    g = generator
    pool = torch.unique(torch.cat([model.regions[r] for r in _WARP_REGIONS if r in model.regions]).cpu())
    k_max = config.bumps[1]
    n_bumps = torch.randint(config.bumps[0], config.bumps[1] + 1, (b,), generator=g)
    active = (torch.arange(k_max)[None] < n_bumps[:, None]).float()  # (B, K)
    centre_idx = pool[torch.randint(len(pool), (b, k_max), generator=g)]
    amp = _uniform(*config.amplitude, (b, k_max), g) * torch.where(torch.rand(b, k_max, generator=g) < 0.5, -1.0, 1.0)
    sigma = torch.maximum(_uniform(*config.radius, (b, k_max), g), 1.3 * amp.abs())
    rand_dir = F.normalize(torch.randn(b, k_max, 3, generator=g), dim=-1)
    mirror = (torch.rand(b, k_max, generator=g) < config.mirror_prob).float()
    n_scale = config.scalings
    which = torch.randint(len(_SCALE_ANCHORS), (b, n_scale), generator=g)
    on = (torch.rand(b, n_scale, generator=g) < config.scale_prob).float()
    gain = _uniform(*config.gain, (b, n_scale), g)
    s_sigma = _uniform(*config.scale_radius, (b, n_scale), g)

    p = verts
    normals = vertex_normals(p, model.faces.to(dev))  # (B, N, 3)
    bi = torch.arange(b)[:, None]
    c = p[bi, centre_idx.to(dev)]  # (B, K, 3)
    nc = normals[bi, centre_idx.to(dev)]
    direction = F.normalize(config.normal_weight * nc + (1 - config.normal_weight) * rand_dir.to(dev), dim=-1)
    amp, sigma, active, mirror = amp.to(dev), sigma.to(dev), active.to(dev), mirror.to(dev)

    def bumps(centre: Tensor, dirs: Tensor, weight: Tensor) -> Tensor:
        d2 = (p[:, :, None] - centre[:, None]).square().sum(-1)  # (B, N, K)
        w = torch.exp(-0.5 * d2 / sigma[:, None].square()) * (amp * weight)[:, None]
        return torch.einsum("bnk,bkd->bnd", w, dirs)

    flip = torch.tensor([-1.0, 1.0, 1.0], device=dev)
    disp = bumps(c, direction, active) + bumps(c * flip, direction * flip, active * mirror)
    for j in range(n_scale):
        for r, names in enumerate(_SCALE_ANCHORS):
            sel = ((which[:, j] == r).float() * on[:, j]).to(dev)  # (B,)
            if not bool(sel.any()):
                continue
            for name in names:
                if name not in model.regions:
                    continue
                centre = model.region_centre(name, p)[:, None]  # (B, 1, 3)
                s = s_sigma[:, j].to(dev)[:, None, None]
                w = torch.exp(-0.5 * (p - centre).square().sum(-1, keepdim=True) / s.square())
                disp = disp + (gain[:, j].to(dev) * sel)[:, None, None] * w * (p - centre)
    return p + disp


# -- training ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TinyEncoderConfig:
    """Training schedule of the tiny encoder. ``preset("tiny")`` is the default (the shipped file).

    Rendering through the differentiable rig costs far more than an encoder
    step on a CPU, so training renders a *bank* once and then draws batches
    from it. The bank holds ``bank_identities`` random faces (beta ~ N(0,
    shape_std), psi ~ N(0, expression_std), expression zeroed with probability
    ``neutral_prob``), each with ``warps`` randomly warped copies (``WarpConfig``),
    every mesh rendered from every rig view under ``bank_jitters`` independent
    rig jitters (camera and light). A step takes ``batch_identities`` faces with
    all their copies, two jitters of each, and ``views_per_step`` random views,
    shifts each image by up to ``shift_px`` pixels and scales its brightness by
    up to ``brightness``, and applies InfoNCE within each view: the positive of a
    render is the same mesh under the other jitter, the negatives every other
    mesh (other identities, and the warped/unwarped siblings of the same face).
    """

    steps: int = 240
    bank_identities: int = 128
    warps: int = 1
    bank_jitters: int = 2
    batch_identities: int = 16
    views_per_step: int = 3
    render_batch: int = 8
    lr: float = 3e-3
    lr_final: float = 5e-5
    warmup_steps: int = 15
    weight_decay: float = 1e-4
    temperature: float = 0.05
    shift_px: int = 4
    brightness: float = 0.1
    shape_std: float = 1.0
    expression_std: float = 1.0
    neutral_prob: float = 0.3
    warp: WarpConfig = field(default_factory=WarpConfig)
    arch: TinyEncoderArch = field(default_factory=TinyEncoderArch)
    seed: int = 0
    log_every: int = 5

    def __post_init__(self) -> None:
        if min(self.steps, self.bank_identities, self.batch_identities, self.views_per_step, self.render_batch) < 1:
            raise ValueError("steps, bank_identities, batch_identities, views_per_step and render_batch must be >= 1")
        if self.warps < 0 or self.shift_px < 0 or not 0 <= self.brightness < 1:
            raise ValueError("warps and shift_px must be >= 0, brightness in [0, 1)")
        if self.bank_jitters < 2:
            raise ValueError(f"bank_jitters must be >= 2 (positives are two jitters of a mesh), got {self.bank_jitters}")
        if self.batch_identities > self.bank_identities:
            raise ValueError("batch_identities cannot exceed bank_identities")
        if self.batch_identities * (1 + self.warps) < 2:
            raise ValueError("a step needs at least two meshes (batch_identities * (1 + warps) >= 2)")
        if not (self.lr > 0 and self.lr_final > 0 and self.temperature > 0):
            raise ValueError("lr, lr_final and temperature must be positive")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "TinyEncoderConfig":
        """``tiny``: the shipped encoder (a few minutes on 2 CPU cores); ``smoke``: seconds, for tests."""
        presets: dict[str, dict[str, Any]] = {
            "tiny": dict(),
            "smoke": dict(steps=3, bank_identities=3, batch_identities=2, views_per_step=2, warmup_steps=1,
                          log_every=1, arch=TinyEncoderArch(channels=(8, 16, 16), groups=4, dim=16)),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
        return cls(**{**presets[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["warp"], d["arch"] = self.warp.to_dict(), self.arch.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TinyEncoderConfig":
        d = dict(d)
        if "warp" in d:
            d["warp"] = WarpConfig.from_dict(d["warp"])
        if "arch" in d:
            d["arch"] = TinyEncoderArch.from_dict(d["arch"])
        return cls(**d)

    def lr_at(self, step: int) -> float:
        """Linear warm-up, then cosine decay from ``lr`` to ``lr_final``."""
        return warmup_cosine_lr(step, self.steps, self.warmup_steps, self.lr, self.lr_final)


def sample_meshes(model, identities: int, warps: int, generator: torch.Generator, *, shape_std: float = 1.0,
                  expression_std: float = 1.0, neutral_prob: float = 0.0,
                  warp: WarpConfig = WarpConfig()) -> tuple[Tensor, Tensor]:
    """Random faces and warped copies of them: the training (and test) meshes.

    Returns:
        ``verts (identities * (1 + warps), N, 3)`` meters, ordered identity-major
        (``[id0, id0 warp1, ..., id1, ...]``), and ``identity (M,)`` the index of
        the face each mesh came from.
    """
    g = generator
    beta = torch.randn(identities, model.n_shape, generator=g) * shape_std
    psi = torch.randn(identities, model.n_expr, generator=g) * expression_std
    psi = psi * (torch.rand(identities, 1, generator=g) >= neutral_prob).float()
    dev = model.v_template.device
    with torch.no_grad():
        base = model(beta.to(dev), psi.to(dev))  # (I, N, 3)
        if warps:
            rep = base.repeat_interleave(warps, 0)
            warped = random_style_warp(model, rep, g, warp).reshape(identities, warps, *base.shape[1:])
            verts = torch.cat([base[:, None], warped], 1).reshape(-1, *base.shape[1:])
        else:
            verts = base
    identity = torch.arange(identities).repeat_interleave(1 + warps)
    return verts, identity


def render_jitters(rig, verts: Tensor, faces: Tensor, generators: Sequence[torch.Generator]) -> Tensor:
    """Render every mesh once per generator (independent rig jitters): ``(M, R, V, H, W, 3)``."""
    with torch.no_grad():
        return torch.stack([rig.render(verts, faces, generator=g) for g in generators], 1)


def render_pairs(rig, verts: Tensor, faces: Tensor, g1: torch.Generator, g2: torch.Generator) -> Tensor:
    """Render every mesh under two independent rig jitters: ``(M, 2, V, H, W, 3)``."""
    return render_jitters(rig, verts, faces, (g1, g2))


def view_info_nce(emb: Tensor, temperature: float) -> tuple[Tensor, Tensor]:
    """InfoNCE within each view over two renders per mesh.

    Args:
        emb: ``(M, 2, V, D)`` L2-normalized embeddings of M meshes, two jitters, V views.
    Returns:
        the loss (mean over renders and views) and the top-1 accuracy (the other
        jitter of the same mesh is the nearest render of that view).
    """
    m, r, v, _ = emb.shape
    if r != 2:
        raise ValueError(f"view_info_nce needs exactly two renders per mesh, got {r}")
    z = emb.permute(2, 0, 1, 3).reshape(v, m * r, -1)  # (V, 2M, D), mesh-major
    logits = z @ z.transpose(1, 2) / temperature
    eye = torch.eye(m * r, dtype=torch.bool, device=emb.device)
    logits = logits.masked_fill(eye, float("-inf"))
    target = torch.arange(m * r, device=emb.device) ^ 1  # the other jitter: 2i <-> 2i+1
    loss = F.cross_entropy(logits.reshape(v * m * r, -1), target.repeat(v))
    acc = (logits.argmax(-1) == target).float().mean()
    return loss, acc


def _generator(seed: int, step: int, stream: int) -> torch.Generator:
    """Per-step, per-stream generators: a run is reproducible and any step can be replayed."""
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 16 + stream)


def render_bank(model, rig, config: TinyEncoderConfig, progress: bool = False) -> tuple[Tensor, Tensor]:
    """The training bank: ``images (M, R, V, H, W, 3)`` uint8 and ``identity (M,)``.

    ``M = bank_identities * (1 + warps)`` meshes, ``R = bank_jitters``. Stored as
    uint8 (a quarter of float32's memory; 1/255 is far below what the encoder resolves).
    """
    verts, identity = sample_meshes(model, config.bank_identities, config.warps, _generator(config.seed, 0, 0),
                                    shape_std=config.shape_std, expression_std=config.expression_std,
                                    neutral_prob=config.neutral_prob, warp=config.warp)
    chunks = []
    per = config.render_batch * (1 + config.warps)  # whole identities per chunk
    for c, i in enumerate(tqdm(range(0, len(verts), per), desc="render encoder bank", disable=not progress,
                               leave=False)):
        gens = [_generator(config.seed, c, 1 + r) for r in range(config.bank_jitters)]
        imgs = render_jitters(rig, verts[i:i + per], model.faces, gens)
        chunks.append((imgs.clamp(0, 1) * 255).round().to(torch.uint8))
    return torch.cat(chunks, 0), identity


def _augment(images: Tensor, shift_px: int, brightness: float, g: torch.Generator) -> Tensor:
    """Random integer shifts (edge-replicated) and brightness scaling of ``(B, H, W, 3)`` in [0, 1]."""
    b, h, w, _ = images.shape
    if shift_px:
        x = F.pad(images.permute(0, 3, 1, 2), (shift_px,) * 4, mode="replicate")
        off = torch.randint(0, 2 * shift_px + 1, (b, 2), generator=g).tolist()
        images = torch.stack([x[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(off)]).permute(0, 2, 3, 1)
    if brightness:
        scale = 1 + brightness * (2 * torch.rand(b, 1, 1, 1, generator=g) - 1)
        images = (images * scale).clamp(0, 1)
    return images


def train_tiny_encoder(model, rig, config: TinyEncoderConfig = TinyEncoderConfig(),
                       out_path: str | PathLike | None = None, progress: bool = True, *,
                       encoder: TinyImageEncoder | None = None) -> dict[str, Any]:
    """Train a ``TinyImageEncoder`` on rig renders of the morphable model; write it to ``out_path``.

    Seeded and reproducible: every random draw comes from per-step generators, so
    two runs with one config, torch build and ``lego.render`` give the same
    weights on CPU. About 5 minutes on 2 CPU cores for the ``tiny`` preset
    (bank rendering 30-60 s, 240 steps of about 1 s).

    Args:
        model: the ``MorphableModel`` whose random faces (and random warps of them) are rendered.
        rig: ``lego.render.HierarchicalRig`` (or anything with ``render(verts, faces,
            generator=) -> (B, V, H, W, 3)``, ``n_views`` and ``view_names``); its
            image size should be the encoder's ``arch.image_size``.
        config: the schedule; its ``arch`` sizes the encoder.
        out_path: where to save the trained encoder (atomic; the file carries the
            config and the history). ``None``: do not save.
        progress: show ``tqdm.auto`` bars (bank rendering, then training).
        encoder: train this encoder in place instead of a fresh one (its arch is used).
    Returns:
        ``{"step", "loss", "acc", "lr"}`` lists (``acc``: top-1 retrieval of the
        same mesh's other jitter among all renders of that view in the batch),
        ``"render_seconds"`` and ``"train_seconds"`` wall times.
    """
    enc = encoder if encoder is not None else TinyImageEncoder(config.arch, seed=config.seed)
    device = enc.device
    t0 = time.perf_counter()
    bank, _ = render_bank(model, rig, config, progress)
    render_seconds = time.perf_counter() - t0
    r_bank, n_views = bank.shape[1:3]
    per_id = 1 + config.warps
    k_views = min(config.views_per_step, n_views)
    # Normalize with the statistics of the renders the encoder will see (mostly background).
    px = bank[:, :, :, ::4, ::4].reshape(-1, 3).float() / 255
    enc.set_normalization(px.mean(0), px.std(0).clamp_min(1e-3))
    enc.unfreeze()
    opt = torch.optim.AdamW(enc.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: dict[str, Any] = {"step": [], "loss": [], "acc": [], "lr": []}
    t1 = time.perf_counter()
    bar = tqdm(range(config.steps), desc="train tiny encoder", disable=not progress, leave=False)
    for step in bar:
        g = _generator(config.seed, step, 9)
        ids = torch.randperm(config.bank_identities, generator=g)[:config.batch_identities]
        meshes = (ids[:, None] * per_id + torch.arange(per_id)).reshape(-1)  # each face with its warps
        jit = torch.argsort(torch.rand(len(meshes), r_bank, generator=g), 1)[:, :2]  # two distinct jitters
        views = torch.randperm(n_views, generator=g)[:k_views]
        imgs = bank[meshes[:, None, None], jit[:, :, None], views[None, None, :]]  # (M, 2, K, H, W, 3)
        m, r, v = imgs.shape[:3]
        x = _augment(imgs.reshape(-1, *imgs.shape[3:]).float() / 255, config.shift_px, config.brightness, g)
        emb = F.normalize(enc.embed(x.to(device)).reshape(m, r, v, -1), dim=-1)
        loss, acc = view_info_nce(emb, config.temperature)
        for group in opt.param_groups:
            group["lr"] = config.lr_at(step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % config.log_every == 0 or step == config.steps - 1:
            history["step"].append(step)
            history["loss"].append(float(loss.detach()))
            history["acc"].append(float(acc))
            history["lr"].append(config.lr_at(step))
            bar.set_postfix(loss=f"{history['loss'][-1]:.3f}", acc=f"{history['acc'][-1]:.2f}")
    enc.eval()
    history["render_seconds"] = render_seconds
    history["train_seconds"] = time.perf_counter() - t1
    if out_path is not None:
        extra = {"train_config": config.to_dict(), "history": dict(history),
                 "model": str(getattr(model, "name", "model")), "views": [str(v) for v in getattr(rig, "view_names", [])],
                 "render_size": int(bank.shape[-2]), "bank_images": int(bank[..., 0, 0, 0].numel())}
        enc.save(out_path, extra=extra)
    return history


# -- evaluation: how well an encoder separates what it should -------------------------------------


@torch.no_grad()
def separation_report(encoder: ImageEncoder, model, rig, *, identities: int = 8, seed: int = 12345,
                      warp: WarpConfig = WarpConfig(), styles: Sequence[str] = ()) -> dict[str, float]:
    """Mean cosine similarities, per rig view, of renders that should be close or far.

    Renders ``identities`` fresh faces (seeded away from training), one random
    warp of each, and optionally named styles of ``lego.styles``, each under two
    rig jitters, and averages over views:

    * ``same_mesh``: the same mesh under the two jitters (should be high),
    * ``other_identity``: two different faces, same jitter (should be lower),
    * ``warp_vs_own``: a warped face against its own unwarped face, same jitter,
    * ``style_vs_own``: likewise for the named styles (if any),
    * ``retrieval``: how often a render's nearest neighbour among all renders of
      its view (other jitter included) is the same mesh's other jitter,
    * ``retrieval_all_views``: the same with each mesh's views concatenated.
    """
    g = torch.Generator().manual_seed(seed)
    verts, _ = sample_meshes(model, identities, 1, g, warp=warp)  # [id, id-warped] pairs
    named: list[Tensor] = []
    if styles:
        from lego.styles import apply_style

        base = verts[0::2]
        named = [apply_style(s, model, base) for s in styles]
    allv = torch.cat([verts, *named], 0)
    imgs = render_pairs(rig, allv, model.faces, torch.Generator().manual_seed(seed + 1),
                        torch.Generator().manual_seed(seed + 2))  # (M, 2, V, H, W, 3)
    m, r, v = imgs.shape[:3]
    flat = imgs.reshape(-1, *imgs.shape[3:])
    emb = torch.cat([encoder.encode(flat[i:i + 200]).float() for i in range(0, len(flat), 200)])
    emb = F.normalize(emb.reshape(m, r, v, -1), dim=-1)
    same = (emb[:, 0] * emb[:, 1]).sum(-1).mean()
    base_idx = torch.arange(0, 2 * identities, 2)
    e0 = emb[base_idx, 0]  # (I, V, D) unwarped faces, jitter 0
    cos = torch.einsum("ivd,jvd->vij", e0, e0)
    off = ~torch.eye(identities, dtype=torch.bool)
    other = cos[:, off].mean()
    warp_own = (emb[base_idx + 1, 0] * e0).sum(-1).mean()
    out = {"same_mesh": float(same), "other_identity": float(other), "warp_vs_own": float(warp_own)}
    if named:
        es = emb[2 * identities:, 0].reshape(len(named), identities, v, -1)
        out["style_vs_own"] = float((es * e0[None]).sum(-1).mean())
    _, acc = view_info_nce(emb, 1.0)
    out["retrieval"] = float(acc)
    # A local warp can be invisible from some views (an ear bump in the mouth close-up), so
    # per-view retrieval has a ceiling below 1; the losses sum over views, and so does this.
    _, acc_all = view_info_nce(F.normalize(emb.reshape(m, r, 1, -1), dim=-1), 1.0)
    out["retrieval_all_views"] = float(acc_all)
    return out


# -- CLIP through open_clip -------------------------------------------------------------------------

_CLIP_INSTALL = ("OpenCLIPEncoder needs open_clip: `pip install 'lego[clip]'` (open_clip_torch). open_clip "
                 "imports torchvision, and PyPI's torchvision does not import beside the CPU torch 2.13.0: "
                 "install `torch==2.14.1 torchvision==0.29.1` first.")


def _import_open_clip():
    try:
        import open_clip  # optional dependency: imported only when asked for
    except ImportError as exc:
        raise ImportError(f"{_CLIP_INSTALL} (import failed: {exc})") from exc
    return open_clip


def _looks_like_path(s: str) -> bool:
    return os.sep in s or "/" in s or s.startswith(".") or Path(s).suffix.lower() in (
        ".pt", ".pth", ".bin", ".safetensors", ".ckpt", ".npz")


def _check_clip_architecture(open_clip, model_name: str) -> None:
    """``ValueError`` listing known names when open_clip has no config called ``model_name``.

    open_clip's own error dumps every one of its hundreds of names; a few close ones help more.
    """
    import difflib

    cleaned = model_name.replace("/", "-")  # open_clip's spelling of e.g. "ViT-B/32"
    if open_clip.get_model_config(cleaned) is not None:
        return
    known = open_clip.list_models()
    close = difflib.get_close_matches(cleaned, known, n=4)
    common = [m for m in ("ViT-B-32", "ViT-B-32-quickgelu", "ViT-B-16", "ViT-L-14") if m in known] or known[:4]
    names = f"did you mean {', '.join(close)}?" if close else f"known ones include {', '.join(common)}"
    raise ValueError(f"unknown open_clip architecture {model_name!r}: {names} ({len(known)} in all, listed by "
                     "open_clip.list_models()). For an architecture of your own, pass its JSON config as "
                     "model_config= (CLI: --clip-config)")


def _clip_load_refusal(path: str, exc: BaseException) -> str:
    """The message for a CLIP weights file torch cannot load, without torch's advice to
    loosen weights-only loading (which is what must not be done with an untrusted file)."""
    import pickle
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))  # torch colours parts of its message
    found = re.search(r"GLOBAL\s+([A-Za-z_][\w.]*)", text) if isinstance(exc, pickle.UnpicklingError) else None
    if found:
        module, _, name = found.group(1).rpartition(".")
        module = {"": "builtins", "posix": "os", "nt": "os"}.get(module, module)
        return (f"CLIP weights {path} hold code (a pickled call to {module}.{name}) and were refused: "
                "a weights file holds only tensors")
    if isinstance(exc, pickle.UnpicklingError):
        reason = "not a file of tensors that torch.save writes"
    else:
        lines = text.strip().splitlines()
        reason = f"{type(exc).__name__}: {lines[0][:200]}" if lines else type(exc).__name__
    return (f"CLIP weights {path} are not a loadable checkpoint ({reason}); give a state dict saved with "
            "torch.save (.pt/.pth/.bin) or a .safetensors file")


def _clip_state_keys(path: str) -> set[str] | None:
    """The tensor names in a CLIP weights file, or ``ValueError`` if it holds no state dict.

    Read before the model is built so that a bad file gets a message about the file.
    Tensors are memory-mapped (zip checkpoints) or not read (.safetensors): a CLIP
    checkpoint is hundreds of megabytes. ``None`` for the numpy files of big_vision
    SigLIP weights, which open_clip reads its own way.
    """
    import zipfile
    from collections.abc import Mapping

    suffix = Path(path).suffix.lower()
    if suffix in (".npz", ".npy"):
        return None
    try:
        if suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(path, framework="pt") as f:
                return set(f.keys())
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=zipfile.is_zipfile(path))
    except Exception as exc:  # torch and safetensors raise many types for a bad file
        raise ValueError(_clip_load_refusal(path, exc)) from None
    if isinstance(obj, Mapping) and obj.get("format") in ("lego-checkpoint-v1", TINY_ENCODER_FORMAT):
        what = "a D_S/D_T network" if obj.get("format") == "lego-checkpoint-v1" else "the tiny image encoder"
        raise ValueError(f"CLIP weights {path} are a lego file ({what}), not CLIP weights; give the checkpoint "
                         "of the CLIP named by model_name (CLI: --clip-model)")
    # Where open_clip looks for the tensors: the dict itself or its "state_dict" entry.
    state = obj.get("state_dict", obj) if isinstance(obj, Mapping) else obj
    if (not isinstance(state, Mapping) or not state
            or not all(isinstance(k, str) and isinstance(v, Tensor) for k, v in state.items())):
        raise ValueError(f"CLIP weights {path} hold a {type(state).__name__} that is not a state dict "
                         "(tensor names to tensors)")
    return {k.removeprefix("module.") for k in state}


def _load_clip_weights(open_clip, clip: nn.Module, path: str, model_name: str, keys: set[str] | None) -> None:
    """Load a weights file into ``clip`` with open_clip's conversions; ``ValueError`` saying
    how the file's tensors and the architecture's differ when they do not fit."""
    try:
        open_clip.load_checkpoint(clip, path, strict=True, weights_only=True, device="cpu")
    except torch.OutOfMemoryError:
        raise
    except Exception as exc:  # a missing key, a wrong shape, or a converter tripping on foreign keys
        expected = set(clip.state_dict())
        missing = sorted(expected - keys) if keys is not None else []
        unknown = sorted(keys - expected) if keys is not None else []
        if missing or unknown:
            detail = (f"{len(missing)} of the architecture's {len(expected)} tensors are not in the file "
                      f"(e.g. {missing[:3]}) and {len(unknown)} of the file's {len(keys or ())} are not in "
                      f"the architecture (e.g. {unknown[:3]})")
        else:
            lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
            detail = "; ".join(lines[:2])[:300] or type(exc).__name__
        raise ValueError(f"CLIP weights {path} do not fit the open_clip architecture {model_name!r}: {detail}. "
                         "Pass the architecture these weights were trained as (model_name, CLI: --clip-model)"
                         ) from exc


def _create_clip(open_clip, model_name: str, *, tag: str | None, weights_file: str | None, allow_network: bool,
                 device: torch.device, cache_dir: str | PathLike | None) -> nn.Module:
    """The open_clip model with the weights of ``tag`` (downloaded), ``weights_file`` or none.

    A weights file is checked (``_clip_state_keys``) before the model is built and loaded
    after it by lego rather than by ``create_model``, so that each way a file can be wrong
    gets its own message instead of a traceback from deep inside open_clip.
    """
    import logging

    keys = _clip_state_keys(weights_file) if weights_file is not None else None

    def not_random_init(record: logging.LogRecord) -> bool:
        # open_clip warns "Model initialized randomly" when created without weights: false
        # here, where the weights file is loaded right after.
        return "initialized randomly" not in record.getMessage()

    factory_log = logging.getLogger("open_clip.factory")
    if weights_file is not None:
        factory_log.addFilter(not_random_init)
    try:
        # pretrained_text only fetches Hugging Face text towers: never without permission, and
        # not when a weights file replaces them (as open_clip itself does for a checkpoint).
        clip = open_clip.create_model(model_name, pretrained=tag, device=device,
                                      pretrained_text=allow_network and weights_file is None,
                                      pretrained_image=False, cache_dir=None if cache_dir is None else str(cache_dir))
    finally:
        factory_log.removeFilter(not_random_init)
    if weights_file is not None:
        _load_clip_weights(open_clip, clip, weights_file, model_name, keys)
    return clip


class OpenCLIPEncoder(EncoderModule):
    """A CLIP image tower (``open_clip``) as an ``ImageEncoder``.

    Images ``(B, H, W, 3)`` in [0, 1] are resized to the model's input size the
    way open_clip's inference preprocessing does (bicubic, antialiased;
    shortest side then center crop, by default), but with differentiable
    ``F.interpolate``, and normalized with the model's preprocess mean/std
    (OpenAI's constants unless the tag or ``image_mean``/``image_std`` says
    otherwise). The tower is frozen by default; gradients flow to the images.

    Args:
        model_name: an open_clip architecture (``open_clip.list_models()``), one
            registered with ``model_config``, or ``local-dir:/folder`` (open_clip's
            folder with ``open_clip_config.json`` and weights). OpenAI's weights
            were trained with QuickGELU: load a local copy of them into the
            ``-quickgelu`` architecture (e.g. ``ViT-B-32-quickgelu``).
        pretrained: ``None`` (random weights: for tests), a local checkpoint file
            (a state dict, ``.pt``/``.bin``/``.safetensors``), or an open_clip tag
            such as ``"openai"`` or ``"laion2b_s34b_b79k"``, which downloads the
            weights and needs ``allow_network=True``.
        allow_network: permit downloads (tags, ``hf-hub:`` names).
        device: where to run (default: CUDA if present).
        normalize: L2-normalize the embeddings (default True; open_clip's
            ``encode_image`` returns them unnormalized).
        model_config: a JSON model config file or a folder of them, registered
            with ``open_clip.add_model_config`` before the model is created.
        image_mean, image_std: override the preprocess normalization.
        frozen: freeze the tower (eval, no parameter gradients).
        cache_dir: open_clip's download cache.
    Raises:
        ImportError: open_clip is not installed (says how to install it).
        ValueError: an unknown architecture; a tag or hub name without ``allow_network``;
            an unknown tag; a weights file that is not a loadable checkpoint (or holds
            code) or whose tensors do not fit the architecture.
        FileNotFoundError: ``pretrained`` looks like a path but is no file.
    """

    def __init__(self, model_name: str = "ViT-B-32", pretrained: str | PathLike | None = None, *,
                 allow_network: bool = False, device: str | torch.device | None = None, normalize: bool = True,
                 model_config: str | PathLike | None = None, image_mean: Sequence[float] | None = None,
                 image_std: Sequence[float] | None = None, frozen: bool = True,
                 cache_dir: str | PathLike | None = None) -> None:
        super().__init__()
        open_clip = _import_open_clip()
        if model_config is not None:
            if not Path(model_config).exists():
                raise FileNotFoundError(f"model_config {model_config} does not exist")
            open_clip.add_model_config(Path(model_config))
        if str(model_name).startswith("hf-hub:") and not allow_network:
            raise ValueError(f"model_name {model_name!r} downloads its config and weights from the Hugging Face "
                             "Hub; pass allow_network=True to allow it, or download them and use 'local-dir:PATH'")
        if not str(model_name).startswith(("hf-hub:", "local-dir:")):
            _check_clip_architecture(open_clip, str(model_name))
        source = "random"
        weights_file: str | None = None  # a local file lego reads itself, for clear errors
        if pretrained is not None:
            p = str(pretrained)
            if os.path.isfile(p):
                weights_file, source = p, f"file:{p}"
            elif isinstance(pretrained, PathLike) or _looks_like_path(p):
                raise FileNotFoundError(f"pretrained checkpoint {p} does not exist")
            else:
                tags = open_clip.list_pretrained_tags_by_model(str(model_name).replace("/", "-"))
                if p not in tags:
                    raise ValueError(f"{p!r} is neither a file nor a known open_clip tag of {model_name!r} "
                                     f"(tags: {tags})")
                if not allow_network:
                    raise ValueError(
                        f"pretrained={p!r} is an open_clip tag: its weights would be downloaded. Pass "
                        "allow_network=True (CLI: --allow-network) to allow the download, or download the "
                        "checkpoint yourself and pass its file path as pretrained=")
                source = f"tag:{p}"
        dev = torch.device(device) if device is not None else default_device()
        tag = None if pretrained is None or weights_file is not None else str(pretrained)
        clip = _create_clip(open_clip, str(model_name), tag=tag, weights_file=weights_file,
                            allow_network=allow_network, device=dev, cache_dir=cache_dir)
        visual = clip.visual
        cfg = dict(open_clip.get_model_preprocess_cfg(clip))
        size = cfg.get("size", getattr(visual, "image_size", 224))
        self.image_size: tuple[int, int] = tuple(size) if isinstance(size, (tuple, list)) else (int(size), int(size))
        self.interpolation = "bilinear" if cfg.get("interpolation") == "bilinear" else "bicubic"
        self.resize_mode = str(cfg.get("resize_mode", "shortest"))
        self.fill = float(cfg.get("fill_color", 0)) / 255.0
        mean = image_mean if image_mean is not None else cfg.get("mean", open_clip.OPENAI_DATASET_MEAN)
        std = image_std if image_std is not None else cfg.get("std", open_clip.OPENAI_DATASET_STD)
        mean = (float(mean),) * 3 if isinstance(mean, (int, float)) else tuple(float(x) for x in mean)
        std = (float(std),) * 3 if isinstance(std, (int, float)) else tuple(float(x) for x in std)
        self.register_buffer("mean", torch.tensor(mean, device=dev), persistent=False)
        self.register_buffer("std", torch.tensor(std, device=dev), persistent=False)
        self.clip = clip
        self.model_name = str(model_name)
        self.source = source
        self.normalize = bool(normalize)
        self.name = f"openclip:{self.model_name}"
        out_dim = getattr(visual, "output_dim", None)
        if out_dim is None:
            with torch.no_grad():
                out_dim = clip.encode_image(torch.zeros(1, 3, *self.image_size, device=dev)).shape[-1]
        self.dim = int(out_dim)
        if frozen:
            self.freeze()

    def preprocess(self, images: Tensor) -> Tensor:
        """``(B, H, W, 3)`` in [0, 1] -> the model's normalized ``(B, 3, h, w)`` input (differentiable)."""
        x = images.to(device=self.mean.device, dtype=torch.float32).permute(0, 3, 1, 2)
        x = resize_images(x, self.image_size, mode=self.interpolation, resize_mode=self.resize_mode, fill=self.fill)
        # PIL's bicubic output is clipped to 0..255, and that is what CLIP was trained on; the clamp
        # only zeroes the gradient of the few pixels that ring past [0, 1] at sharp edges.
        x = x.clamp(0.0, 1.0)
        return (x - self.mean[:, None, None]) / self.std[:, None, None]

    def embed(self, images: Tensor) -> Tensor:
        e = self.clip.encode_image(self.preprocess(images))
        return F.normalize(e, dim=-1) if self.normalize else e

    def encode_text(self, prompts: Sequence[str]) -> Tensor:
        """CLIP text embeddings ``(len(prompts), dim)`` (normalized if ``normalize``), for text-guided styles."""
        open_clip = _import_open_clip()
        tokenizer = open_clip.get_tokenizer(self.model_name)
        tokens = tokenizer(list(prompts)).to(self.mean.device)
        e = self.clip.encode_text(tokens)
        return F.normalize(e, dim=-1) if self.normalize else e

    def extra_repr(self) -> str:
        return (f"model={self.model_name!r}, weights={self.source!r}, dim={self.dim}, "
                f"image_size={self.image_size}, normalize={self.normalize}")


__all__ = [
    "ImageEncoder", "EncoderModule", "TinyImageEncoder", "TinyEncoderArch", "TinyEncoderConfig", "WarpConfig",
    "OpenCLIPEncoder", "check_images", "resize_images", "freeze", "unfreeze", "cosine_matrix",
    "load_tiny_encoder", "tiny_encoder_path", "random_style_warp", "sample_meshes", "render_pairs",
    "render_jitters", "render_bank", "view_info_nce", "train_tiny_encoder", "separation_report",
]
