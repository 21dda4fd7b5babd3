"""Faces and their 68 landmarks in a photo, offline: dlib's HOG detector and its 68-point shape predictor.

Both models ship inside wheels, so nothing is downloaded: ``dlib-bin`` (dlib, prebuilt, with its HOG
frontal-face detector) and ``face-recognition-models`` (``shape_predictor_68_face_landmarks.dat``,
trained on iBUG 300-W, whose licence excludes commercial use). ``pip install 'lego[photo]'``.

The landmarks follow the iBUG 300-W / Multi-PIE 68-point markup (``IBUG68_PARTS``): the jaw contour
0-16, the brows 17-26, the nose 27-35, the eyes 36-47, the mouth 48-67. Pixels: x to the right,
y down, pixel ``(row j, column i)`` centred at ``(i + 0.5, j + 0.5)``, the renderer's convention
(:mod:`lego.render.cameras`).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from functools import lru_cache
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["IBUG68_PARTS", "CONTOUR", "MAX_PHOTO_PIXELS", "DETECT_SIDE", "PHOTO_EXTRA", "Detection", "read_photo",
           "check_photo", "detect_faces", "photo_models_available"]

#: The 68-point markup's parts, as index ranges.
IBUG68_PARTS = {"jaw": range(0, 17), "brows": range(17, 27), "nose": range(27, 36), "eyes": range(36, 48),
                "mouth": range(48, 68)}
#: The jaw contour's landmarks: on a face they mark the silhouette, not fixed points of the skin.
CONTOUR = np.arange(17)
#: Larger photos are refused (50 megapixels; a 12 MP phone photo is well inside).
MAX_PHOTO_PIXELS = 50_000_000
#: The HOG detector runs on a copy whose longer side is at most this (it finds faces of 80 px and more
#: there, with one upsampling 40 px); the landmarks are found on the full photo.
DETECT_SIDE = 1024
#: How to install what this module needs.
PHOTO_EXTRA = "pip install 'lego[photo]' (dlib-bin and face-recognition-models, about 140 MB)"
_PREDICTOR = "shape_predictor_68_face_landmarks.dat"


@dataclass(frozen=True)
class Detection:
    """One face found in a photo.

    Attributes:
        box: ``(4,)`` the detector's box, ``x0, y0, x1, y1`` in pixels of the full photo.
        score: the detector's confidence (HOG-SVM margin; above 0 is a detection, above 1 a clear one).
        landmarks: ``(68, 2)`` pixels, the iBUG 300-W markup.
    """

    box: np.ndarray
    score: float
    landmarks: np.ndarray

    @property
    def diagonal_px(self) -> float:
        """The box's diagonal in pixels (what ``reprojection_share`` divides by)."""
        return float(np.hypot(self.box[2] - self.box[0], self.box[3] - self.box[1]))


def photo_models_available() -> bool:
    """Whether dlib and the 68-point model are installed (the ``photo`` extra)."""
    return importlib.util.find_spec("dlib") is not None and _predictor_path(missing_ok=True) is not None


def _predictor_path(missing_ok: bool = False) -> Path | None:
    # find_spec, not import: face_recognition_models' __init__ imports pkg_resources, which new
    # setuptools no longer ship; only its data file is needed.
    spec = importlib.util.find_spec("face_recognition_models")
    path = None
    if spec is not None and spec.submodule_search_locations:
        path = Path(list(spec.submodule_search_locations)[0]) / "models" / _PREDICTOR
    if path is None or not path.is_file():
        if missing_ok:
            return None
        raise ImportError(f"the 68-point landmark model ({_PREDICTOR}) is not installed: {PHOTO_EXTRA}")
    return path


@lru_cache(maxsize=1)
def _dlib_models() -> tuple[Any, Any]:
    try:
        import dlib
    except ImportError as exc:
        raise ImportError(f"finding faces in a photo needs dlib: {PHOTO_EXTRA}") from exc
    return dlib.get_frontal_face_detector(), dlib.shape_predictor(str(_predictor_path()))


def read_photo(path: str | PathLike) -> np.ndarray:
    """A photo file as ``(H, W, 3) uint8`` RGB (grey and RGBA are converted; EXIF rotation applied).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an image Pillow reads, or larger than ``MAX_PHOTO_PIXELS``.
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such photo")
    Image.MAX_IMAGE_PIXELS = None  # our own limit below, with our message, instead of Pillow's warning
    try:
        with Image.open(path) as im:
            if im.width * im.height > MAX_PHOTO_PIXELS:
                raise ValueError(f"{path}: {im.width}x{im.height} pixels is larger than the {MAX_PHOTO_PIXELS:,} "
                                 "a photo may have; scale it down first")
            image = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    except UnidentifiedImageError as exc:
        raise ValueError(f"{path} is not an image (PNG, JPEG, ... that Pillow reads)") from exc
    return check_photo(image, str(path))


def check_photo(image: Any, what: str = "the photo") -> np.ndarray:
    """``image`` as a contiguous ``(H, W, 3) uint8`` array, or a ValueError saying what is wrong.

    Accepts ``(H, W)`` grey, ``(H, W, 3)`` RGB and ``(H, W, 4)`` RGBA arrays of ``uint8``, or floats in [0, 1].
    """
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or min(a.shape[:2]) < 32:
        raise ValueError(f"{what} must be an (H, W, 3) RGB image of at least 32x32 pixels, got shape {a.shape}")
    if a.shape[0] * a.shape[1] > MAX_PHOTO_PIXELS:
        raise ValueError(f"{what}: {a.shape[1]}x{a.shape[0]} pixels is larger than the {MAX_PHOTO_PIXELS:,} a "
                         "photo may have; scale it down first")
    a = a[..., :3]
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.floating) or not np.isfinite(a).all() or a.min() < 0 or a.max() > 1:
            raise ValueError(f"{what} must be uint8, or floats in [0, 1]; got {a.dtype}")
        a = np.round(a * 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def detect_faces(image: Any, *, upsample: int = 1) -> list[Detection]:
    """Every face dlib's HOG detector finds, most confident first, each with its 68 landmarks.

    Args:
        image: a photo (:func:`check_photo`'s forms).
        upsample: the detector's upsamplings of its (at most ``DETECT_SIDE``) copy: each finds faces
            half as large, at about 4x the time.

    Returns:
        The detections, by ``score`` descending (empty: no face).

    Raises:
        ImportError: the ``photo`` extra is not installed.
        ValueError: a bad image.
    """
    import dlib

    image = check_photo(image)
    detector, predictor = _dlib_models()
    h, w = image.shape[:2]
    scale = min(1.0, DETECT_SIDE / max(h, w))
    small = image if scale == 1.0 else _resized(image, scale)
    rects, scores, _ = detector.run(small, int(upsample), 0.0)
    found = []
    for rect, score in zip(rects, scores):
        box = np.array([rect.left(), rect.top(), rect.right() + 1, rect.bottom() + 1], dtype=np.float64) / scale
        full = dlib.rectangle(*(int(round(v)) for v in (box[0], box[1], box[2] - 1, box[3] - 1)))
        shape = predictor(image, full)
        points = np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64) + 0.5  # pixel centres
        found.append(Detection(box=box, score=float(score), landmarks=points))
    return sorted(found, key=lambda d: -d.score)


def _resized(image: np.ndarray, scale: float) -> np.ndarray:
    from PIL import Image

    h, w = image.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.asarray(Image.fromarray(image).resize(size, Image.Resampling.BILINEAR))
