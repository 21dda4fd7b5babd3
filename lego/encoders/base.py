"""The encoder protocol and what every encoder shares: input checks, resizing, freezing.

An image encoder ``E`` maps renders ``(B, H, W, 3)`` in [0, 1] to embeddings
``(B, D)``. LeGO's image losses compare encoder embeddings of renders
(``lego.losses``), and fine-tuning backpropagates through the encoder into the
mesh, so every encoder is differentiable with respect to its input images.
This module owns the ``ImageEncoder`` protocol, the ``EncoderModule`` base
(validate with ``check_images``, then ``embed``), the differentiable
``resize_images``, ``freeze`` / ``unfreeze`` and ``cosine_matrix``.
"""

from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "ImageEncoder", "check_images", "resize_images", "freeze", "unfreeze", "EncoderModule", "cosine_matrix",
    "standardize", "output_embeddings", "embed_renders",
]

# Renders may overshoot [0, 1] by rounding (soft blending, bicubic resampling upstream);
# anything beyond this is a caller passing 0-255 images or unnormalized tensors.
_RANGE_TOL = 1e-3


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


def standardize(images: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Per-channel ``(x - mean) / std`` of ``(B, 3, H, W)`` images; ``mean``, ``std``: ``(3,)``."""
    return (images - mean[:, None, None]) / std[:, None, None]


def output_embeddings(embeddings: Tensor, normalize: bool) -> Tensor:
    """``(B, D)`` embeddings, L2-normalized along D when ``normalize`` (the losses use directions only)."""
    return F.normalize(embeddings, dim=-1) if normalize else embeddings


def embed_renders(encoder: ImageEncoder, images: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """``(B, V, H, W, 3) -> (B, V, D)``: one encoder call for all renders, L2-normalized by default."""
    b, v = images.shape[:2]
    e = encoder.encode(images.reshape(b * v, *images.shape[2:])).reshape(b, v, -1)
    return torch.nn.functional.normalize(e, dim=-1) if normalize else e
