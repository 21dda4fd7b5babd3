"""Shared fixtures: the shipped synthetic head, loaded once per session."""

from __future__ import annotations

import numpy as np
import pytest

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
