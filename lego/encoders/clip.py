"""A real CLIP image tower (``open_clip``) as an ``ImageEncoder``: ``OpenCLIPEncoder``.

``open_clip`` is an optional dependency (``pip install lego[clip]``), imported
only when an ``OpenCLIPEncoder`` is built. Weights come from a local
checkpoint; a pretrained *tag* downloads weights and is refused unless
``allow_network=True``. A weights file is checked before the model is built,
so each way it can be wrong (not a checkpoint, pickled code, a lego file,
tensors of another architecture) gets its own message.
"""

from __future__ import annotations

import os
from os import PathLike
from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor, nn

from lego.checkpoints import FORMAT, describe_kind
from lego.encoders.base import (
    EncoderModule,
    output_embeddings,
    resize_images,
    standardize,
)
from lego.utils import default_device

__all__ = ["OpenCLIPEncoder"]

# The tiny encoder's own format before it became a lego checkpoint: still recognized as a lego file.
_OLD_TINY_FORMAT = "lego-tiny-encoder-v1"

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
    if isinstance(obj, Mapping) and obj.get("format") in (FORMAT, _OLD_TINY_FORMAT):
        kind = obj.get("kind") if obj.get("format") == FORMAT else "tiny_encoder"
        what = describe_kind(kind, loader=False) if isinstance(kind, str) else "a lego network"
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
        return standardize(x, self.mean, self.std)

    def embed(self, images: Tensor) -> Tensor:
        e = self.clip.encode_image(self.preprocess(images))
        return output_embeddings(e, self.normalize)

    def encode_text(self, prompts: Sequence[str]) -> Tensor:
        """CLIP text embeddings ``(len(prompts), dim)`` (normalized if ``normalize``), for text-guided styles."""
        open_clip = _import_open_clip()
        tokenizer = open_clip.get_tokenizer(self.model_name)
        tokens = tokenizer(list(prompts)).to(self.mean.device)
        e = self.clip.encode_text(tokens)
        return output_embeddings(e, self.normalize)

    def extra_repr(self) -> str:
        return (f"model={self.model_name!r}, weights={self.source!r}, dim={self.dim}, "
                f"image_size={self.image_size}, normalize={self.normalize}")
