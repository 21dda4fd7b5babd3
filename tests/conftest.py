"""Shared fixtures: the shipped synthetic head, loaded once per session; a tiny open_clip model."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from lego.mesh import validate_mesh
from lego.morphable import MorphableModel
from lego.synthetic import load_tiny_head


@pytest.fixture(scope="session")
def head() -> MorphableModel:
    """The embedded default model from ``data/synthetic/tiny_head.npz``."""
    return load_tiny_head()


@pytest.fixture(scope="session")
def surface(head: MorphableModel) -> tuple[np.ndarray, np.ndarray]:
    """The head's template surface as float64 vertices and int64 faces."""
    v = head.v_template.numpy().astype(np.float64)
    f = head.faces.numpy().astype(np.int64)
    validate_mesh(v, f, require_faces=True)
    return v, f


TINY_CLIP = {
    "embed_dim": 16,
    "vision_cfg": {"image_size": 64, "layers": 2, "width": 32, "head_width": 16, "patch_size": 16},
    # the real tokenizer's vocabulary, so that encode_text works; the tower itself is tiny
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}


@pytest.fixture(scope="session")
def open_clip():
    """open_clip, or a failure saying how to install it (skip only with LEGO_SKIP_CLIP=1)."""
    if os.environ.get("LEGO_SKIP_CLIP") == "1":
        pytest.skip("LEGO_SKIP_CLIP=1")
    try:
        import open_clip
    except ImportError as exc:
        pytest.fail("open_clip is not importable; install `torch==2.14.1 torchvision==0.29.1` then "
                    f"`pip install -e '.[clip]'`, or set LEGO_SKIP_CLIP=1 to skip these tests ({exc})")
    return open_clip


@pytest.fixture(scope="session")
def tiny_clip(open_clip, tmp_path_factory):
    """A registered tiny CLIP config and a local checkpoint of random weights."""
    folder = tmp_path_factory.mktemp("clip")
    name = "lego-test-tiny-vit"
    (folder / f"{name}.json").write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(folder / f"{name}.json")
    torch.manual_seed(0)
    model = open_clip.create_model(name, pretrained=None)
    ckpt = folder / "tiny_clip.pt"
    torch.save(model.state_dict(), ckpt)
    return name, ckpt, folder
