"""Small shared helpers: seeding, device choice, the data folder, atomic writes."""

from __future__ import annotations

import contextlib
import math
import os
import random
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np
import torch


def seed_everything(seed: int = 0) -> torch.Generator:
    """Seed Python, NumPy and torch (CPU and CUDA); return a seeded CPU generator."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)
    return torch.Generator().manual_seed(seed)


def warmup_cosine_lr(step: int, steps: int, warmup_steps: int, lr: float, lr_final: float) -> float:
    """Linear warm-up to ``lr`` over ``warmup_steps``, then cosine decay to ``lr_final`` at ``steps``."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    t = (step - warmup_steps) / max(1, steps - warmup_steps)
    return lr_final + 0.5 * (lr - lr_final) * (1 + math.cos(math.pi * min(t, 1.0)))


def default_device() -> torch.device:
    """CUDA when present, CPU otherwise."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def data_dir() -> Path:
    """The shipped ``data/synthetic`` folder (override with ``LEGO_DATA``)."""
    env = os.environ.get("LEGO_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "data" / "synthetic"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it into place only on success.

    The temporary file keeps ``path``'s suffix so that writers which dispatch on
    the extension (trimesh, PIL, numpy) still do the right thing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o644)  # mkstemp makes 0600; data files are meant to be shared
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a staging folder; it replaces ``path`` only if the block succeeds.

    A command that fails half-way leaves ``path`` as it was (absent or old).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        yield stage
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
            os.replace(stage, path)
            shutil.rmtree(old)
        else:
            os.replace(stage, path)
    finally:
        if stage.exists():
            shutil.rmtree(stage)


def read_format_file(path: str | os.PathLike, file_format: str, what: str) -> dict:
    """A ``torch.save``d dict read with ``weights_only=True`` (a file cannot run code),
    checked to carry ``"format": file_format``.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming ``what`` the
    file should have been ("a lego checkpoint") for anything else torch or the format rejects.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist ({what} expected)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for garbage; the user needs one message
        raise ValueError(f"{path} is not {what} (torch.load failed: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != file_format:
        raise ValueError(f"{path} is not {what} (format {file_format!r} expected)")
    return payload
