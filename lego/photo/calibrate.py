"""A landmark embedding calibrated on renders: where the detector's points fall on faces of known shape.

See :mod:`lego.photo.embedding` for why; ``benchmarks/avatar_fit.py --calibrate FILE`` runs it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from lego.morphable import MorphableModel
from lego.photo.detect import CONTOUR, detect_faces
from lego.photo.embedding import LandmarkEmbedding
from lego.photo.renders import render_known_face
from lego.remesh import closest_point

__all__ = ["calibrate_embedding"]


def calibrate_embedding(model: MorphableModel, *, faces: int = 24, seed: int = 7, size: int = 512,
                        yaws_deg: tuple[float, ...] = (-12.0, 0.0, 12.0), expression_std: float = 0.5
                        ) -> tuple[LandmarkEmbedding, dict[str, Any]]:
    """Where the detector's landmarks fall on ``faces`` rendered faces of the model (the module docstring).

    Half the faces are neutral, half have expressions (``expression_std``); each is rendered once, turned by
    the next of ``yaws_deg``. Returns the embedding and a report: the faces a face was found on, and per
    landmark the spread (mm RMS on the template) of the points it fell on.

    Raises:
        ImportError: no ``photo`` extra; ValueError: the detector found too few of the faces.
    """
    gen = torch.Generator().manual_seed(seed)
    shape, expression = model.sample_coefficients(faces, generator=gen, expression_std=expression_std)
    expression[: faces // 2] = 0
    template = model.v_template.numpy().astype(np.float64)
    tri = model.faces.numpy()
    hits: list[list[np.ndarray]] = [[] for _ in range(68)]
    found = 0
    for i in range(faces):
        photo = render_known_face(model, shape[i].numpy(), expression[i].numpy(), yaw_deg=yaws_deg[i % len(yaws_deg)],
                                  size=size, surface=True)
        detections = detect_faces(photo.image)
        if not detections:
            continue
        found += 1
        for k, (x, y) in enumerate(detections[0].landmarks):
            col, row = int(np.floor(x)), int(np.floor(y))
            if not (0 <= row < size and 0 <= col < size) or photo.face_id[row, col] < 0:
                continue
            corners = tri[photo.face_id[row, col]]
            hits[k].append(photo.bary[row, col] @ template[corners])
    if found < max(3, faces // 2):
        raise ValueError(f"the detector found a face on {found} of {faces} renders: too few to calibrate")
    base = LandmarkEmbedding.from_vertices(model)
    corners, weights = base.corners.copy(), base.weights.copy()
    spread = np.zeros(68)
    contour = set(CONTOUR.tolist())
    for k in range(68):
        if k in contour or len(hits[k]) < 3:
            continue
        pts = np.array(hits[k])
        # A point seen through the open mouth lands on the inside of the head: trim such strays.
        median = np.median(pts, axis=0)
        dist = np.linalg.norm(pts - median, axis=1)
        pts = pts[dist <= 2 * np.median(dist) + 1e-3]
        mean = pts.mean(0)
        spread[k] = 1000 * np.sqrt(np.mean(np.sum((pts - mean) ** 2, 1)))
        _, fid, bary, _ = closest_point(template, tri, mean[None])
        corners[k], weights[k] = tri[fid[0]], bary[0]
    moved = 1000 * np.linalg.norm(LandmarkEmbedding(corners, weights).points(template) - base.points(template), axis=1)
    report = {"renders": faces, "found": found, "seed": seed, "yaws_deg": list(yaws_deg),
              "moved_mm": np.round(moved, 2).tolist(), "spread_mm": np.round(spread, 2).tolist()}
    source = f"calibrated on {found} renders of the model's faces (lego.photo.embedding.calibrate_embedding, seed {seed})"
    return LandmarkEmbedding(corners, weights, source), report
