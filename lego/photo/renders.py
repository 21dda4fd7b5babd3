"""Photos with a known answer: shaded renders of a head's faces of known coefficients, from known cameras.

``benchmarks/avatar_fit.py`` runs the photo path on them (dlib finds faces and landmarks on such
renders) and measures the recovered face against the true one; the tests fit the true projected
landmarks. The camera turns about the head (``yaw`` toward the face's left, +x; ``pitch`` from above),
looking at the face region's centre from ``distance`` metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lego.morphable import MorphableModel
from lego.photo.embedding import landmark_vertices
from lego.render import Light, look_at, render

__all__ = ["SKIN", "KnownPhoto", "face_paint", "render_known_face"]

#: A skin-like albedo (linear RGB): dlib's detector and predictor were trained on photos.
SKIN = (0.80, 0.62, 0.52)
_BROW, _LIPS, _IRIS, _SCLERA = (0.22, 0.15, 0.11), (0.62, 0.30, 0.30), (0.18, 0.12, 0.08), (0.88, 0.88, 0.86)


@dataclass(frozen=True)
class KnownPhoto:
    """A render and everything that made it.

    Attributes:
        image: ``(S, S, 3) uint8``.
        verts: ``(N, 3)`` the face rendered, metres in the model's frame.
        shape, expression: its coefficients.
        rotation, translation: the camera, world to camera (``lego.render`` convention).
        focal_px: the focal length, pixels.
        face_id, bary: ``(S, S)`` the triangle seen at each pixel (-1: background) and ``(S, S, 3)`` its
            barycentrics, when asked for (``surface=True``).
    """

    image: np.ndarray
    verts: np.ndarray
    shape: np.ndarray
    expression: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    focal_px: float
    face_id: np.ndarray | None = None
    bary: np.ndarray | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]


def face_paint(model: MorphableModel) -> np.ndarray:
    """``(N, 3)`` per-vertex albedo that makes a render read as a face to a landmark detector: skin, dark
    brows along the brow landmarks (17-26), red lips inside the outer lip contour (48-59), and eyeballs
    (the mesh's parts other than the largest) white with a dark iris toward the front."""
    from matplotlib.path import Path as Polygon
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = model.v_template.numpy().astype(np.float64)
    f = model.faces.numpy()
    ids = landmark_vertices(model)
    paint = np.tile(np.asarray(SKIN, np.float32), (len(v), 1))
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(v), len(v)))
    _, part = connected_components(graph, directed=False)
    on_head = part == np.bincount(part).argmax()
    for brow in (ids[17:22], ids[22:27]):
        a, b = v[brow[:-1]], v[brow[1:]]  # the brow's segments
        ab = b - a
        t = np.clip(np.einsum("nsk,sk->ns", v[:, None] - a, ab) / np.sum(ab * ab, 1), 0, 1)
        dist = np.linalg.norm(v[:, None] - (a + t[..., None] * ab), axis=2).min(1)
        paint[on_head & (dist < 0.005)] = _BROW
    lips = Polygon(v[ids[48:60], :2]).contains_points(v[:, :2]) & (v[:, 2] > v[ids[48:60], 2].min() - 0.005)
    paint[on_head & lips] = _LIPS
    for label in np.unique(part[~on_head]):
        idx = np.flatnonzero(part == label)
        out = v[idx] - v[idx].mean(0)
        front = out[:, 2] / np.linalg.norm(out, axis=1)
        paint[idx] = np.where((front > 0.9)[:, None], _IRIS, _SCLERA)
    return paint


def render_known_face(model: MorphableModel, shape: np.ndarray, expression: np.ndarray, *, yaw_deg: float = 0.0,
                      pitch_deg: float = 0.0, fov_deg: float = 30.0, size: int = 512, distance: float | None = None,
                      paint: bool = True, surface: bool = False) -> KnownPhoto:
    """Render the face of coefficients ``(shape (S,), expression (E,))`` as a photo of ``size`` pixels.

    ``paint``: :func:`face_paint`'s brows, lips and eyes (else skin everywhere). ``distance`` None frames the face so that it spans about 45 % of the picture's height at any ``fov_deg``.
    """
    s = np.asarray(shape, np.float32)
    e = np.asarray(expression, np.float32)
    with torch.no_grad():
        verts = model(torch.as_tensor(s)[None], torch.as_tensor(e)[None])[0]
    face = verts[model.regions["face"]]
    centre = face.mean(0)
    if distance is None:
        height = float(face[:, 1].max() - face[:, 1].min())
        distance = 0.5 * height / 0.45 / np.tan(np.radians(fov_deg) / 2)
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    direction = torch.tensor([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)],
                             dtype=torch.float32)
    albedo = torch.as_tensor(face_paint(model) if paint else np.asarray(SKIN, np.float32))
    cams = look_at(centre + distance * direction, centre, fov_deg=fov_deg, image_size=size)
    with torch.no_grad():
        out = render(verts[None], model.faces, cams, light=Light(direction=(-0.3, 0.4, 1.0), ambient=0.45,
                                                                  diffuse=0.55), albedo=albedo,
                     background=(0.55, 0.6, 0.65))
    image = np.round(out.image[0, 0].numpy() ** (1 / 2.2) * 255).astype(np.uint8)  # linear to display
    maps = {"face_id": out.face_id[0, 0].numpy(), "bary": out.bary[0, 0].numpy()} if surface else {}
    return KnownPhoto(image=image, verts=verts.numpy(), shape=s, expression=e, rotation=cams.R.numpy(),
                      translation=cams.T.numpy(), focal_px=float(cams.focal_px), **maps)
