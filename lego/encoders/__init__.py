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

The package: ``base`` (the protocol, input checks, resizing, freezing),
``tiny`` (the CNN and its files), ``train`` (the render bank and InfoNCE
training), ``clip`` (open_clip). Names that live elsewhere are re-exported so
that older imports keep working: the random style warps (``lego.styles``) and
``separation_report`` (``lego.metrics``).
"""

from __future__ import annotations

from typing import Any

from lego.encoders.base import (
    EncoderModule,
    ImageEncoder,
    check_images,
    cosine_matrix,
    freeze,
    output_embeddings,
    resize_images,
    standardize,
    unfreeze,
)
from lego.encoders.clip import OpenCLIPEncoder
from lego.encoders.tiny import (
    MAX_TINY_PARAMETERS,
    TINY_ENCODER_FILE,
    TINY_ENCODER_FORMAT,
    TINY_ENCODER_KIND,
    TinyEncoderArch,
    TinyImageEncoder,
    load_tiny_encoder,
    tiny_encoder_path,
)
from lego.encoders.train import (
    TinyEncoderConfig,
    render_bank,
    render_jitters,
    render_pairs,
    sample_meshes,
    train_tiny_encoder,
    view_info_nce,
)
from lego.styles import WarpConfig, random_style_warp


def __getattr__(name: str) -> Any:
    # Lazy: lego.metrics imports the remeshing stack (trimesh, about a second), which
    # `from lego.encoders import load_tiny_encoder` should not pay for.
    if name == "separation_report":
        from lego.metrics import separation_report

        return separation_report
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ImageEncoder", "EncoderModule", "TinyImageEncoder", "TinyEncoderArch", "TinyEncoderConfig", "WarpConfig",
    "OpenCLIPEncoder", "check_images", "resize_images", "freeze", "unfreeze", "cosine_matrix",
    "standardize", "output_embeddings",
    "load_tiny_encoder", "tiny_encoder_path", "random_style_warp", "sample_meshes", "render_pairs",
    "render_jitters", "render_bank", "view_info_nce", "train_tiny_encoder", "separation_report",
    "TINY_ENCODER_FILE", "TINY_ENCODER_FORMAT", "TINY_ENCODER_KIND", "MAX_TINY_PARAMETERS",
]
