"""Shared fixtures: the shipped synthetic head, loaded once per session; a tiny open_clip model.

Also the one rule for comparing regenerated data with the shipped files: integer
and text arrays exactly, floats to ``DATA_ATOL`` (meters, or unitless weights
at most 1). Floating-point results differ in the last bits between CPUs
(vector widths, FMA, libm), so bytes are never compared across machines.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from lego.assets import load_model
from lego.mesh import load_mesh, validate_mesh
from lego.morphable import MorphableModel

DATA_ATOL = 1e-6  # 1 micrometre: far below anything a test or a picture can see


def pytest_collection_modifyitems(config, items) -> None:
    """Mark every test that uses open_clip (directly or through ``tiny_clip``) ``clip``, so that
    ``make clip-test`` selects them with ``-m clip``."""
    for item in items:
        if "open_clip" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.clip)


def pytest_report_header(config) -> str:
    """Name the vector extensions this run computed with, so a failure can be matched to a CPU."""
    simd = np.__config__.CONFIG.get("SIMD Extensions", {}) if hasattr(np.__config__, "CONFIG") else {}
    return (f"lego: torch {torch.__version__} CPU capability {torch.backends.cpu.get_cpu_capability()}, "
            f"numpy {np.__version__} SIMD baseline {simd.get('baseline', '?')}, "
            f"{torch.get_num_threads()} torch threads")


def assert_same_data(regenerated: Path, shipped: Path, atol: float = DATA_ATOL) -> None:
    """Assert a regenerated ``.npz`` or mesh file holds the shipped file's data.

    Integer and byte arrays (faces, region indices, metadata) must be equal;
    float arrays may differ by ``atol``.
    """
    if regenerated.suffix == ".npz":
        with np.load(regenerated, allow_pickle=False) as a, np.load(shipped, allow_pickle=False) as b:
            assert sorted(a.files) == sorted(b.files), regenerated.name
            for key in a.files:
                x, y = a[key], b[key]
                assert x.shape == y.shape and x.dtype == y.dtype, f"{regenerated.name}:{key}"
                if np.issubdtype(x.dtype, np.floating):
                    err = float(np.abs(x.astype(np.float64) - y).max(initial=0.0))
                    assert err <= atol, f"{regenerated.name}:{key} differs by {err:.3g} > {atol}"
                else:
                    assert np.array_equal(x, y), f"{regenerated.name}:{key} (exact) differs"
    else:
        a, b = load_mesh(regenerated), load_mesh(shipped)
        assert (a.faces is None) == (b.faces is None) and (a.faces is None or np.array_equal(a.faces, b.faces))
        err = float(np.abs(a.verts.astype(np.float64) - b.verts).max())
        assert a.verts.shape == b.verts.shape and err <= atol, f"{regenerated.name} differs by {err:.3g}"


@pytest.fixture(scope="session")
def head() -> MorphableModel:
    """The embedded default model from ``data/synthetic/tiny_head.npz``."""
    return load_model("tiny")


@pytest.fixture(scope="session")
def named_style_choices(head: MorphableModel) -> dict:
    """Per named style, ``choose_prior`` on its shipped exemplar and its three validation pairs (what
    ``lego finetune --style NAME --preset auto`` chooses), computed once: each call tries 25 settings."""
    import torch

    from lego.assets import load_exemplar
    from lego.exemplar import validation_exemplars
    from lego.styles import STYLES
    from lego.transfers import choose_prior

    out = {}
    for style in sorted(STYLES):
        first, pairs = load_exemplar(style), validation_exemplars(head, style)
        out[style] = choose_prior(head, first.source, first.target, torch.stack([p.source for p in pairs]),
                                  torch.stack([p.target for p in pairs]))
    return out


@pytest.fixture(scope="session")
def shipped_ds():
    """The shipped D_S (``data/synthetic/ds_tiny.pt``); tests that change weights load their own copy."""
    from lego.assets import head_files
    from lego.checkpoints import load_network

    return load_network(head_files("tiny").ds_path())[0]


@pytest.fixture(scope="session")
def stylizer():
    """The tiny head's shipped pipeline: head, D_S, MAGE, D_T loaded on demand."""
    from lego.stylize import Stylizer

    return Stylizer.default(head="tiny")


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
    """open_clip, or a skip saying where it is tested (the default CPU environment has no torchvision).

    ``make clip-test`` sets ``LEGO_REQUIRE_CLIP=1``: there a missing open_clip fails the tests.
    ``LEGO_SKIP_CLIP=1`` skips them even where open_clip is installed.
    """
    if os.environ.get("LEGO_SKIP_CLIP") == "1":
        pytest.skip("LEGO_SKIP_CLIP=1")
    try:
        import open_clip
    except ImportError as exc:
        how = ("install `torch==2.14.1 torchvision==0.29.1` then `pip install -e '.[clip]'` "
               f"(make clip-test does, in .venv-clip): {exc}")
        if os.environ.get("LEGO_REQUIRE_CLIP") == "1":
            pytest.fail(f"open_clip is not importable; {how}")
        pytest.skip(f"real CLIP is not in this environment (make clip-test runs these tests); {how}")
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
