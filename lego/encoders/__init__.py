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
  camera/light jitter does not. ``lego.assets.load_encoder()`` reads the
  shipped one.
* ``OpenCLIPEncoder``: a real CLIP image tower through ``open_clip`` (optional
  dependency, ``pip install lego[clip]``), loaded from a local checkpoint; a
  pretrained *tag* downloads weights and is refused unless
  ``allow_network=True``.

Both return L2-normalized embeddings by default (``normalize=True``): the
losses only use directions, and CLIP's embedding norm carries no meaning.

The package: ``base`` (the protocol, input checks, resizing, freezing),
``tiny`` (the CNN and its files), ``train`` (the render bank and InfoNCE
training), ``clip`` (open_clip). How well an encoder separates what it should is
measured by ``lego.scores.separation_report``.
"""

from __future__ import annotations

from lego.encoders.base import (
    EncoderModule,
    ImageEncoder,
    check_images,
    cosine_matrix,
    embed_renders,
    freeze,
    output_embeddings,
    resize_images,
    standardize,
    unfreeze,
)
from lego.encoders.clip import OpenCLIPEncoder
from lego.encoders.tiny import (
    MAX_TINY_PARAMETERS,
    TINY_ENCODER_FORMAT,
    TINY_ENCODER_KIND,
    TinyEncoderArch,
    TinyImageEncoder,
    load_tiny_encoder,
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

__all__ = [
    "ImageEncoder", "EncoderModule", "TinyImageEncoder", "TinyEncoderArch", "TinyEncoderConfig",
    "OpenCLIPEncoder", "check_images", "resize_images", "freeze", "unfreeze", "cosine_matrix",
    "standardize", "output_embeddings", "embed_renders",
    "load_tiny_encoder", "sample_meshes", "render_pairs",
    "render_jitters", "render_bank", "view_info_nce", "train_tiny_encoder",
    "TINY_ENCODER_FORMAT", "TINY_ENCODER_KIND", "MAX_TINY_PARAMETERS",
]
