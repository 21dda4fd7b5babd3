"""A morphable model fitted to a photo's 68 landmarks: identity, expression and a pinhole camera.

The head's 68 landmark points (a :class:`~lego.photo.embedding.LandmarkEmbedding`: the model's own
``multipie_NN`` vertices, which the ICT head has, or where a detector's points fall on its surface,
which fits that detector better) are projected through a pinhole camera of the renderer's convention
(:mod:`lego.render.cameras`: ``x_cam = R x + T``, the camera looks down its -z, pixels x right and
y down) and matched to the detected landmarks:

    min over R, T, beta, w of   sum_i c_i |pi(R X_i(beta, w) + T) - l_i|^2 / D^2
                                + lambda_id |beta|^2 + lambda_exp |w|^2

with ``X_i`` the landmark vertex of the face of identity ``beta`` and expression ``w``, ``l_i`` the
detected landmark, ``D`` the face box's diagonal (so the weights do not depend on the photo's
resolution), ``c_i`` 1 (``contour_weight`` on the jaw contour), the identity bounded to +-4 std and
ICT's blend weights to [0, 1]. It is solved by scipy's bounded trust-region least squares, from a
scaled-orthographic start. The focal length is not known from one photo: it is guessed
(``FOCAL_PER_SIDE`` times the photo's longer side), and the distance of the camera adapts to it.

The jaw contour's 17 landmarks mark the face's silhouette, which moves over the skin as the head
turns, so they slide (``slide_contour``): between solves each takes, among the model's vertices
within ``CONTOUR_REACH`` of its own vertex on its side of the face, the one on the current fit's
silhouette (normal across the line of sight) nearest the detected point. Between solves, too, landmarks
far from the fit are weighted down (``FitSettings.robust``).

68 landmarks hold the face's outline and the layout of its features; they say little about depth
(the profile of the nose, the depth of the eyes), which comes mostly from the prior
(``benchmarks/avatar_fit.py`` measures it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from lego.mesh import vertex_normals
from lego.morphable import MorphableModel
from lego.photo.embedding import LandmarkEmbedding, landmark_vertices
from lego.render import Cameras

__all__ = ["FOCAL_PER_SIDE", "CONTOUR_REACH", "FitSettings", "EXACT_LANDMARKS", "LandmarkFit", "contour_candidates", "project",
           "fit_landmarks"]

#: The guessed focal length, in units of the photo's longer side: a 37-degree view across it,
#: about a 50 mm lens on 35 mm film held in portrait.
FOCAL_PER_SIDE = 1.5
#: A contour landmark slides over the vertices this close (metres) to its own vertex on the template.
CONTOUR_REACH = 0.03
_CONTOUR = np.arange(17)
_HUBER = 2.0  # landmarks farther than this many times the median error are down-weighted (robust)
_SILHOUETTE = 0.25  # |cos| between a normal and the line of sight below which a vertex is on the silhouette


@dataclass(frozen=True)
class FitSettings:
    """The landmark fit's weights (``benchmarks/avatar_fit.py`` chose them on faces it does not report).

    Attributes:
        identity_weight: lambda_id, on identity coefficients in std units.
        expression_weight: lambda_exp, on the expression coefficients (ICT: blend weights).
        contour_weight: c_i of the 17 jaw-contour landmarks (the others have 1).
        iterations: solves, with the contour sliding between them.
        slide_contour: False keeps each landmark on its own vertex (right for landmarks that are
            projected vertices, e.g. a benchmark's true landmarks).
        robust: between solves, landmarks farther from the fit than twice the median are weighted down
            (Huber's weights): a detector's few misplaced points pull less.
    """

    identity_weight: float = 3e-3
    expression_weight: float = 1e-2
    contour_weight: float = 0.5
    iterations: int = 4
    slide_contour: bool = True
    robust: bool = True

    def __post_init__(self) -> None:
        for name in ("identity_weight", "expression_weight", "contour_weight"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"FitSettings.{name} must be a finite number >= 0, got {value}")
        if not 1 <= self.iterations <= 50:
            raise ValueError(f"FitSettings.iterations must be in [1, 50], got {self.iterations}")


#: For landmarks that are exact projections of the model's landmark vertices (a benchmark's true ones): a
#: prior a thousand times weaker, no sliding, no down-weighting.
EXACT_LANDMARKS = FitSettings(identity_weight=1e-6, expression_weight=1e-6, slide_contour=False, robust=False)


@dataclass
class LandmarkFit:
    """A fit of the model to one face's landmarks.

    Attributes:
        shape: ``(S,)`` identity coefficients (std units).
        expression: ``(E,)`` expression coefficients (ICT: blend weights in [0, 1]).
        rotation: ``(3, 3)`` world-to-camera rotation.
        translation: ``(3,)`` world-to-camera translation, metres.
        focal_px: the focal length, pixels.
        image_size: ``(W, H)`` of the photo, pixels (the principal point is its centre).
        observed_px: ``(68, 2)`` the landmarks fitted to.
        fitted_px: ``(68, 2)`` the fitted face's landmarks, projected.
        embedding: where on the surface each landmark ended (the contour's slid).
        box_diagonal_px: the face box's diagonal (``reprojection_share`` divides by it).
        history: the cost after each solve.
    """

    shape: np.ndarray
    expression: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    focal_px: float
    image_size: tuple[int, int]
    observed_px: np.ndarray
    fitted_px: np.ndarray
    embedding: LandmarkEmbedding
    box_diagonal_px: float
    history: list[float] = field(default_factory=list)

    @property
    def errors_px(self) -> np.ndarray:
        """``(68,)`` each landmark's distance from its fit, pixels."""
        return np.linalg.norm(self.fitted_px - self.observed_px, axis=1)

    @property
    def reprojection_px(self) -> float:
        """The RMS distance of the fitted landmarks from the observed ones, pixels."""
        return float(np.sqrt(np.mean(self.errors_px ** 2)))

    @property
    def reprojection_share(self) -> float:
        """``reprojection_px`` as a share of the face box's diagonal."""
        return self.reprojection_px / self.box_diagonal_px

    @property
    def yaw_pitch_roll_deg(self) -> tuple[float, float, float]:
        """The head's turn seen from the camera (degrees, the rotation's ``YXZ`` angles): yaw > 0 when the face
        turns toward the viewer's right, pitch > 0 when it points down (as seen from above), roll about the line of sight."""
        yaw, pitch, roll = Rotation.from_matrix(self.rotation).as_euler("YXZ", degrees=True)
        return float(yaw), float(pitch), float(roll)

    def vertices(self, model: MorphableModel) -> np.ndarray:
        """``(N, 3)`` the fitted face in the model's frame, metres."""
        return _face(model, self.shape, self.expression)

    def cameras(self) -> tuple[Cameras, tuple[int, int, int, int]]:
        """The photo's camera as a square :class:`~lego.render.Cameras` of side ``max(W, H)``, and the crop
        ``(left, top, right, bottom)`` of that square render that is the photo's frame."""
        w, h = self.image_size
        side = max(w, h)
        fov = float(np.degrees(2 * np.arctan(0.5 * side / self.focal_px)))
        cams = Cameras(R=torch.as_tensor(self.rotation, dtype=torch.float32),
                       T=torch.as_tensor(self.translation, dtype=torch.float32), fov=fov, image_size=side,
                       near=0.01, far=100.0)
        left, top = (side - w) // 2, (side - h) // 2
        return cams, (left, top, left + w, top + h)


def contour_candidates(model: MorphableModel, reach: float = CONTOUR_REACH) -> list[np.ndarray]:
    """For each of the 17 jaw-contour landmarks, the vertices it may slide to: within ``reach`` metres of
    its own vertex on the template, on its side of the face (the chin's middle one on both), not in an
    ear or an eye."""
    ids = landmark_vertices(model)
    v = model.v_template.numpy()
    barred = np.zeros(len(v), bool)
    for name in ("left_ear", "right_ear", "left_eye", "right_eye"):
        if name in model.regions:
            barred[model.regions[name].numpy()] = True
    out = []
    for k in _CONTOUR:
        home = v[ids[k]]
        near = (np.linalg.norm(v - home, axis=1) <= reach) & ~barred
        if k != 8:
            near &= np.sign(v[:, 0]) == np.sign(home[0])
        near[ids[k]] = True
        out.append(np.flatnonzero(near))
    return out


def project(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray, focal_px: float,
            image_size: tuple[int, int]) -> np.ndarray:
    """``(N, 2)`` pixels of world points ``(N, 3)`` through the pinhole camera (principal point at the centre)."""
    cam = points @ rotation.T + translation
    depth = -cam[:, 2]
    w, h = image_size
    return np.stack([0.5 * w + focal_px * cam[:, 0] / depth, 0.5 * h - focal_px * cam[:, 1] / depth], 1)


def _face(model: MorphableModel, shape: np.ndarray, expression: np.ndarray) -> np.ndarray:
    """``(N, 3)`` the face of these coefficients, unposed (:meth:`MorphableModel.blend_shapes`)."""
    with torch.no_grad():
        return model.blend_shapes(torch.as_tensor(shape, dtype=torch.float32)[None],
                                  torch.as_tensor(expression, dtype=torch.float32)[None])[0].numpy()


def _landmark_basis(model: MorphableModel, embedding: LandmarkEmbedding) -> tuple[np.ndarray, np.ndarray]:
    """``(68, 3)`` the mean face's landmarks and ``(68, 3, S + E)`` how each coefficient moves them."""
    w = embedding.weights
    base = np.einsum("kc,kcd->kd", w, model.v_template.numpy()[embedding.corners].astype(np.float64))
    dirs = np.einsum("kc,kcdj->kdj", w, model.shapedirs.numpy()[embedding.corners].astype(np.float64))
    return base, dirs


def _check_landmarks(landmarks_px: Any, image_size: tuple[int, int]) -> np.ndarray:
    pts = np.asarray(landmarks_px, dtype=np.float64)
    if pts.shape != (68, 2) or not np.isfinite(pts).all():
        raise ValueError(f"landmarks must be (68, 2) finite pixel positions (the 68-point markup), got shape {pts.shape}")
    w, h = image_size
    if not (w >= 1 and h >= 1):
        raise ValueError(f"image_size must be (W, H) in pixels, got {image_size}")
    if np.ptp(pts[:, 0]) < 8 or np.ptp(pts[:, 1]) < 8:
        raise ValueError("the landmarks span fewer than 8 pixels: too small a face to fit")
    return pts


def _start_pose(points: np.ndarray, observed: np.ndarray, focal: float, size: tuple[int, int]
                ) -> tuple[np.ndarray, np.ndarray]:
    """A scaled-orthographic fit of the landmarks, as a pinhole pose at the depth its scale implies."""
    w, h = size
    uv = np.stack([observed[:, 0] - 0.5 * w, 0.5 * h - observed[:, 1]], 1)  # camera x right, y up
    centre = points.mean(0)
    a, *_ = np.linalg.lstsq(np.c_[points - centre, np.ones(len(points))], uv, rcond=None)
    rows = a[:3].T  # (2, 3): s * the first two rows of R
    u, sv, vt = np.linalg.svd(rows, full_matrices=False)
    r12 = u @ vt
    rotation = np.vstack([r12, np.cross(r12[0], r12[1])])
    scale = float(sv.mean())
    depth = focal / scale
    translation = np.array([a[3, 0] / scale, a[3, 1] / scale, -depth]) - rotation @ centre
    return rotation, translation


def _slide_contour(model: MorphableModel, verts: np.ndarray, embedding: LandmarkEmbedding,
                   candidates: list[np.ndarray], rotation: np.ndarray, translation: np.ndarray, focal: float,
                   size: tuple[int, int], observed: np.ndarray) -> LandmarkEmbedding:
    normals = vertex_normals(torch.as_tensor(verts), model.faces).numpy()
    out = embedding
    for k, cand in zip(_CONTOUR, candidates):
        cam = verts[cand] @ rotation.T + translation
        sight = cam / np.linalg.norm(cam, axis=1, keepdims=True)
        facing = np.abs(np.sum((normals[cand] @ rotation.T) * sight, axis=1))
        edge = cand[facing < _SILHOUETTE]
        if len(edge) == 0:
            edge = cand[[int(np.argmin(facing))]]
        px = project(verts[edge], rotation, translation, focal, size)
        out = out.with_vertex(k, int(edge[int(np.argmin(np.linalg.norm(px - observed[k], axis=1)))]))
    return out


def fit_landmarks(model: MorphableModel, landmarks_px: Any, image_size: tuple[int, int], *,
                  box_diagonal_px: float | None = None, focal_px: float | None = None,
                  embedding: LandmarkEmbedding | None = None, settings: FitSettings = FitSettings()) -> LandmarkFit:
    """Fit the model's identity, expression and a camera to one face's 68 landmarks (the module docstring).

    Args:
        model: a head with ``multipie_NN`` landmarks (:func:`landmark_vertices`).
        landmarks_px: ``(68, 2)`` pixels, the 68-point markup (:func:`lego.photo.detect.detect_faces`).
        image_size: ``(W, H)`` of the photo.
        box_diagonal_px: the face box's diagonal, pixels (None: the landmarks' bounding box's).
        focal_px: the focal length if known (None: ``FOCAL_PER_SIDE * max(W, H)``).
        embedding: where the landmarks lie on the surface (None: the model's ``multipie_NN`` vertices;
            a detector's own, :mod:`lego.photo.embedding`, fits its points better).
        settings: the weights and iterations.

    Raises:
        ValueError: a model without the landmarks, landmarks of the wrong shape or too small a face.
    """
    embedding = (LandmarkEmbedding.from_vertices(model) if embedding is None else embedding).check(model)
    observed = _check_landmarks(landmarks_px, image_size)
    size = (int(image_size[0]), int(image_size[1]))
    focal = float(FOCAL_PER_SIDE * max(size) if focal_px is None else focal_px)
    if not (np.isfinite(focal) and focal > 0):
        raise ValueError(f"focal_px must be a positive number of pixels, got {focal_px}")
    diagonal = float(np.hypot(*np.ptp(observed, axis=0)) if box_diagonal_px is None else box_diagonal_px)
    s, e = model.n_shape, model.n_expr
    shape, expression = np.zeros(s), np.zeros(e)
    rotation, translation = _start_pose(_landmark_basis(model, embedding)[0], observed, focal, size)
    weights = np.ones(68)
    weights[_CONTOUR] = settings.contour_weight
    candidates = contour_candidates(model) if settings.slide_contour else None
    lo_e, hi_e = (0.0, 1.0) if model.expression_prior == "blendshape" else (-4.0, 4.0)
    history = []
    robust = np.ones(68)
    for it in range(settings.iterations + 1):
        free_coefficients = it > 0  # the first solve places the camera on the mean face
        problem = _Problem(model, embedding, observed, weights * robust / diagonal ** 2, rotation, focal, size,
                           settings, free_coefficients)
        x0 = np.concatenate([np.zeros(3), translation] + ([shape, expression] if free_coefficients else []))
        lo = np.r_[np.full(3, -np.inf), -np.inf, -np.inf, -np.inf]
        hi = np.r_[np.full(3, np.inf), np.inf, np.inf, -0.05]  # the face stays 5 cm or more in front
        if free_coefficients:
            lo = np.r_[lo, np.full(s, -4.0), np.full(e, lo_e)]
            hi = np.r_[hi, np.full(s, 4.0), np.full(e, hi_e)]
        x0 = np.clip(x0, lo, hi)
        sol = least_squares(problem.residuals, x0, jac=problem.jacobian, bounds=(lo, hi), method="trf",
                            x_scale="jac", max_nfev=100)
        rotation = Rotation.from_rotvec(sol.x[:3]).as_matrix() @ rotation
        translation = sol.x[3:6]
        if free_coefficients:
            shape, expression = sol.x[6:6 + s], sol.x[6 + s:]
            history.append(float(2 * sol.cost))
        if candidates is not None and it < settings.iterations:
            embedding = _slide_contour(model, _face(model, shape, expression), embedding, candidates, rotation,
                                       translation, focal, size, observed)
        if settings.robust and free_coefficients:
            # Huber weights (iteratively reweighted): a landmark the detector misplaced pulls less.
            err = np.linalg.norm(project(embedding.points(_face(model, shape, expression)), rotation, translation,
                                         focal, size) - observed, axis=1)
            bound = _HUBER * np.median(err) + 1e-9
            robust = np.minimum(1.0, bound / np.maximum(err, 1e-12))
    fitted = project(embedding.points(_face(model, shape, expression)), rotation, translation, focal, size)
    return LandmarkFit(shape=shape, expression=expression, rotation=rotation, translation=translation,
                       focal_px=focal, image_size=size, observed_px=observed, fitted_px=fitted, embedding=embedding,
                       box_diagonal_px=diagonal, history=history)


class _Problem:
    """The residuals and their Jacobian for scipy: ``x = [rotvec (3), T (3), beta (S), w (E)]``, the rotation
    a left update of ``rotation``; without ``free_coefficients`` only the pose is solved (the mean face)."""

    def __init__(self, model: MorphableModel, embedding: LandmarkEmbedding, observed: np.ndarray, row_weight: np.ndarray,
                 rotation: np.ndarray, focal: float, size: tuple[int, int], settings: FitSettings,
                 free_coefficients: bool) -> None:
        self.base, self.dirs = _landmark_basis(model, embedding)
        self.observed, self.weight, self.rotation = observed, np.sqrt(row_weight), rotation
        self.focal, self.size, self.free = focal, size, free_coefficients
        s = model.n_shape
        prior = np.r_[np.full(s, settings.identity_weight), np.full(model.n_expr, settings.expression_weight)]
        self.prior = np.sqrt(prior)

    def _points(self, x: np.ndarray) -> np.ndarray:
        return self.base + (self.dirs @ x[6:] if self.free else 0.0)

    def _camera(self, x: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = Rotation.from_rotvec(x[:3]).as_matrix() @ self.rotation
        return points @ r.T + x[3:6], r

    def residuals(self, x: np.ndarray) -> np.ndarray:
        cam, _ = self._camera(x, self._points(x))
        w, h = self.size
        depth = -cam[:, 2]
        px = np.stack([0.5 * w + self.focal * cam[:, 0] / depth, 0.5 * h - self.focal * cam[:, 1] / depth], 1)
        lm = ((px - self.observed) * self.weight[:, None]).ravel()
        return np.r_[lm, self.prior * x[6:]] if self.free else lm

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        points = self._points(x)
        cam, r = self._camera(x, points)
        depth = -cam[:, 2]
        f = self.focal
        # d(px)/d(cam): u = cx + f x / d, v = cy - f y / d with d = -z.
        du = np.stack([f / depth, np.zeros_like(depth), f * cam[:, 0] / depth ** 2], 1)
        dv = np.stack([np.zeros_like(depth), -f / depth, -f * cam[:, 1] / depth ** 2], 1)
        dpix = np.stack([du, dv], 1) * self.weight[:, None, None]  # (68, 2, 3)
        # A small rotation about the camera-space axes turns cam by omega x (cam - T).
        arm = cam - x[3:6]
        cross = np.zeros((len(cam), 3, 3))
        cross[:, 0, 1], cross[:, 0, 2] = arm[:, 2], -arm[:, 1]
        cross[:, 1, 0], cross[:, 1, 2] = -arm[:, 2], arm[:, 0]
        cross[:, 2, 0], cross[:, 2, 1] = arm[:, 1], -arm[:, 0]
        blocks = [dpix @ cross, dpix]
        if self.free:
            blocks.append(np.einsum("nij,jk,nkc->nic", dpix, r, self.dirs))
        jac = np.concatenate(blocks, axis=2).reshape(len(cam) * 2, -1)
        if not self.free:
            return jac
        prior = np.zeros((len(self.prior), jac.shape[1]))
        prior[:, 6:] = np.diag(self.prior)
        return np.vstack([jac, prior])
