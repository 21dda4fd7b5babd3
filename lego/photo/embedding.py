"""Where a landmark detector's 68 points lie on the head's surface: a landmark embedding.

A model's ``multipie_NN`` vertices follow its authors' idea of the markup; a detector follows its
training annotators'. On shaded renders of ICT faces dlib's points sit 1.5-2 % of the face box's
diagonal from ICT's vertices on average, as much as they scatter, and a fit that trusts the vertices
bends the face to absorb the difference. :func:`~lego.photo.calibrate.calibrate_embedding` measures where the detector's
points fall instead: it renders faces of known coefficients (:mod:`lego.photo.renders`), reads the
surface point under each detected landmark (the render's face id and barycentrics), carries it to
the template through the shared topology and averages over the faces. The result, one template
triangle and barycentrics per landmark, is what :func:`lego.photo.fit.fit_landmarks` projects
(:func:`lego.photo.calibrate.calibrate_embedding` makes it).
The jaw contour (0-16) keeps the model's vertices: it slides over the silhouette instead.

The ICT head ships one calibrated on its own renders (``data/ict/photo_landmarks.json``,
``benchmarks/avatar_fit.py --calibrate`` rebuilds it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from lego.morphable import MorphableModel

__all__ = ["EMBEDDING_FORMAT", "LANDMARK_NAMES", "LandmarkEmbedding", "landmark_vertices"]

EMBEDDING_FORMAT = "lego-landmark-embedding-1"
#: The model landmarks, in the order of the 68-point markup.
LANDMARK_NAMES = tuple(f"multipie_{i:02d}" for i in range(68))


def landmark_vertices(model: MorphableModel) -> np.ndarray:
    """``(68,)`` the model's vertex of each landmark of the 68-point markup.

    Raises:
        ValueError: the model has no ``multipie_NN`` landmarks (the ICT head has them; the tiny head
            and a FLAME pickle do not).
    """
    missing = [n for n in LANDMARK_NAMES if n not in model.landmarks]
    if missing:
        raise ValueError(f"the model {model.name!r} has no 68-point landmarks (multipie_00 ... multipie_67; it "
                         f"misses {len(missing)}): fitting a photo needs a head that has them, such as the ICT head")
    return np.array([model.landmarks[n] for n in LANDMARK_NAMES], dtype=np.int64)


@dataclass(frozen=True)
class LandmarkEmbedding:
    """68 points on a head's surface, each a barycentric combination of three template vertices.

    Attributes:
        corners: ``(68, 3)`` vertex ids.
        weights: ``(68, 3)`` barycentric weights (rows sum to 1).
        source: how it was made (``"model vertices"``, or the calibration's summary).
    """

    corners: np.ndarray
    weights: np.ndarray
    source: str = "model vertices"

    def __post_init__(self) -> None:
        c, w = np.asarray(self.corners), np.asarray(self.weights, np.float64)
        if c.shape != (68, 3) or w.shape != (68, 3) or not np.isfinite(w).all() or np.abs(w.sum(1) - 1).max() > 1e-6:
            raise ValueError(f"a landmark embedding is (68, 3) vertex ids and (68, 3) weights summing to 1 per row, "
                             f"got {c.shape} and {w.shape}")
        object.__setattr__(self, "corners", c.astype(np.int64))
        object.__setattr__(self, "weights", w)

    @classmethod
    def from_vertices(cls, model: MorphableModel) -> LandmarkEmbedding:
        """The model's own ``multipie_NN`` vertices."""
        ids = landmark_vertices(model)
        return cls(np.repeat(ids[:, None], 3, 1), np.tile([1.0, 0.0, 0.0], (68, 1)))

    def with_vertex(self, k: int, vertex: int) -> LandmarkEmbedding:
        """Landmark ``k`` moved onto one vertex (the contour's sliding)."""
        corners, weights = self.corners.copy(), self.weights.copy()
        corners[k], weights[k] = vertex, (1.0, 0.0, 0.0)
        return LandmarkEmbedding(corners, weights, self.source)

    def points(self, verts: Any) -> np.ndarray:
        """``(68, 3)`` the landmarks on a face ``(N, 3)`` of the model's topology."""
        v = np.asarray(verts, np.float64)
        return np.einsum("kc,kcd->kd", self.weights, v[self.corners])

    def check(self, model: MorphableModel) -> LandmarkEmbedding:
        """Itself, or a ValueError if its vertex ids are outside ``model``."""
        if self.corners.min() < 0 or self.corners.max() >= model.n_verts:
            raise ValueError(f"the landmark embedding names vertices outside the model {model.name!r} "
                             f"({model.n_verts} vertices): it belongs to another head")
        return self

    def save(self, path: str | PathLike, extra: dict[str, Any] | None = None) -> Path:
        path = Path(path)
        data = {"format": EMBEDDING_FORMAT, "names": list(LANDMARK_NAMES), "source": self.source,
                "corners": self.corners.tolist(), "weights": np.round(self.weights, 6).tolist(), **(extra or {})}
        path.write_text(json.dumps(data, indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | PathLike) -> LandmarkEmbedding:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a landmark embedding ({exc})") from exc
        if not isinstance(data, dict) or data.get("format") != EMBEDDING_FORMAT:
            raise ValueError(f"{path}: not a landmark embedding (format {EMBEDDING_FORMAT!r} expected)")
        w = np.asarray(data["weights"], np.float64)
        return cls(np.asarray(data["corners"]), w / w.sum(1, keepdims=True), str(data.get("source", "")))
