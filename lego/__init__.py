"""lego: one-shot, animatable, stylized 3D face generation (LeGO, CVPR 2024).

A small, real toolkit and the package behind the notebook course. The README's
module table is the map of the package.
"""

from __future__ import annotations

import os as _os
import sys as _sys

# pyrender picks its OpenGL platform at import time; headless machines (no
# display) need EGL. Set it once here so notebooks and scripts never have to.
if not _os.environ.get("DISPLAY") and not _sys.platform.startswith(("darwin", "win")):
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from lego.utils import apply_thread_setting as _apply_thread_setting  # noqa: E402
from lego.utils import data_dir, default_device, seed_everything  # noqa: E402

# LEGO_THREADS=1 on a busy or shared machine (see README "Busy machines"). A bad value must not
# break `import lego` (a notebook would show a traceback): warn here; the `lego` command refuses it.
try:
    _apply_thread_setting()
except ValueError as _exc:
    import warnings as _warnings

    _warnings.warn(f"{_exc}; torch keeps its own thread count", stacklevel=2)

__all__ = ["seed_everything", "default_device", "data_dir"]
__version__ = "0.1.0"
