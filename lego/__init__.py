"""lego: one-shot, animatable, stylized 3D face generation (LeGO, CVPR 2024).

A small, real toolkit and the package behind the notebook course. See
``DESIGN.md`` in the course materials for the map of modules.
"""

from __future__ import annotations

import os as _os
import sys as _sys

# pyrender picks its OpenGL platform at import time; headless machines (no
# display) need EGL. Set it once here so notebooks and scripts never have to.
if not _os.environ.get("DISPLAY") and not _sys.platform.startswith(("darwin", "win")):
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from lego.utils import data_dir, default_device, seed_everything  # noqa: E402

__all__ = ["seed_everything", "default_device", "data_dir"]
__version__ = "0.1.0"
