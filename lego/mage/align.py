"""Bring a face given in another frame into the head's frame: similarity ICP onto the template.

MAGE reads meters in the head's frame (the frame the template lives in). A
scan or a mesh from another tool is usually in millimetres, centred somewhere
else and turned: :func:`align_to_template` finds the rotation, uniform scale
and translation that put it on the template surface, by trimesh's iterative
closest point (``trimesh.registration.icp``, Procrustes with scale, no
reflection) started from several guesses (the principal axes matched in each
proper orientation, at scale 1 and at the RMS-radius ratio), keeping the one
that ends closest::

    fit = align_to_template(scan_verts, model)
    z = mage.encode(fit.verts, scan_faces)

A face is not the template: matched to the template alone, a face's own shape
pulls the pose off (a face turned 20 degrees came back turned 5, with 7 mm left
over, reported as a success). So the winner is refined with the model in the
loop: each round solves for a small similarity and the model's coefficients at
once (closest-point correspondences, one linear least-squares step: the model is
linear in its coefficients), so pose and shape stop trading against each other.
What is left (``fit.rms``) is the distance to that fitted surface: a face the
model explains sits within a millimetre or two; a result far above that means a
failed alignment (``fit.converged`` is False beyond ``max_rms``).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from scipy.optimize import lsq_linear
from scipy.spatial.transform import Rotation

from lego.mesh import validate_mesh
from lego.morphable import MAX_COEFFICIENT, MorphableModel
from lego.remesh import closest_point
from lego.sampling import sample_point_cloud

__all__ = ["Alignment", "align_to_template", "INLIER_DISTANCE", "MAX_LANDMARK_DISTANCE", "MIN_INLIERS",
           "MIN_RUNNER_UP_RATIO", "MIN_SPAN", "landmark_points"]

#: Points used while searching over starting guesses (the winner is refined with all points).
SEARCH_POINTS = 600
#: Template surface samples the search aligns to.
TEMPLATE_SAMPLES = 8000
#: Rounds of the model-in-the-loop refinement (similarity, then coefficients), and the points they use.
MODEL_ROUNDS, MODEL_POINTS = 15, 2000
#: The ridge's noise level, meters: coefficients move only as far as this much misfit pays for.
MODEL_NOISE = 0.001
#: The most one round may change the scale (relative): the search's scale is already within a few %.
MAX_SCALE_STEP = 0.02


#: meters: an aligned point this close to the model's surface fitted to it counts as an inlier.
INLIER_DISTANCE = 0.002
#: meters: with landmarks, an alignment whose landmarks end farther than this (RMS) from the fitted model's is
#: refused (``converged`` False): a landmark named wrongly, or a fit that slid away from them.
MAX_LANDMARK_DISTANCE = 0.01
#: Without landmarks, an alignment is in doubt (``Alignment.doubt``) when fewer of the points than this share
#: fit the model within INLIER_DISTANCE, or when the best other start (turned 15 degrees or more from the
#: winner) ends less than this many times the winner's ICP cost. Measured (``tests/test_reconstruct.py``,
#: ICT and tiny faces turned 20-150 degrees): whole faces fit 100 % with the runner-up 5.9-12.3 times
#: worse; a face mask, which the search puts on another part of the head, 38-65 % at 1.01-1.17 times.
MIN_INLIERS, MIN_RUNNER_UP_RATIO = 0.8, 2.0
#: Without landmarks, an alignment is also in doubt when the aligned points span less than this share of the
#: model's face region (RMS radius about the centroid; the whole template where the model names no face): a
#: small patch, or an input the search shrank, fits some part of any head. Measured
#: (``benchmarks/align_confusion.py``): an ICT face mask turned 180 degrees about y was accepted shrunk to
#: 0.3 of its size on the scalp, 62 mm from where it belongs; whole heads span 1.46 (tiny) and 1.67 (ICT),
#: face masks at their own size 0.78-1.14.
MIN_SPAN = 0.5
_DISTINCT_DEGREES = 15.0


@dataclass(frozen=True)
class Alignment:
    """The result of :func:`align_to_template`.

    Attributes:
        verts: ``(N, 3)`` the input in the head's frame, meters.
        matrix: ``(4, 4)`` the similarity taking input coordinates to the head's frame.
        scale: its uniform scale factor (1000 x 0.001: millimetres to meters).
        rms: meters, RMS distance from the aligned points to the model's surface fitted to them.
        converged: ``rms <= max_rms`` (what the caller asked for).
        inliers: the share of the points within :data:`INLIER_DISTANCE` of that surface.
        landmark_rms: with landmarks, meters, the RMS distance of the aligned landmarks from the fitted
            model's landmark vertices.
        runner_up_ratio: without landmarks, the ICP cost of the best start that ended 15 degrees or more
            from the winner, over the winner's (None: no such start).
        span: the aligned points' RMS radius about their centroid over the model's face region's.
    """

    verts: np.ndarray
    matrix: np.ndarray
    scale: float
    rms: float
    converged: bool
    coefficients: np.ndarray | None = None  # (S + E,) the model fit the refinement ended with
    inliers: float | None = None  # the share of the points within INLIER_DISTANCE of that fit
    landmark_rms: float | None = None  # with landmarks: their RMS distance from the fitted model's, meters
    runner_up_ratio: float | None = None  # without landmarks: the best distinct start's cost over the winner's
    span: float | None = None  # the aligned points' RMS radius over the face region's

    @property
    def doubt(self) -> str | None:
        """Why this alignment may be wrong although it converged, or None: too few of the points fit, or
        another start fits nearly as well, or the aligned points cover too small a part of a face to be placed
        (``MIN_INLIERS``, ``MIN_RUNNER_UP_RATIO``, ``MIN_SPAN``). Not asked of an alignment from landmarks,
        which answer it."""
        if self.landmark_rms is not None:
            return None
        if self.span is not None and self.span < MIN_SPAN:
            return (f"the aligned points span only {self.span:.2f} of a face's size (under {MIN_SPAN:g}): so small a "
                    "part fits somewhere on any head")
        if self.inliers is not None and self.inliers < MIN_INLIERS:
            return (f"only {100 * self.inliers:.0f} % of the points fit the head within {INLIER_DISTANCE * 1000:g} mm "
                    f"(a whole face: nearly all)")
        if self.runner_up_ratio is not None and self.runner_up_ratio < MIN_RUNNER_UP_RATIO:
            return (f"another orientation fits nearly as well (its cost {self.runner_up_ratio:.2f} times the "
                    f"best's, under {MIN_RUNNER_UP_RATIO:g})")
        return None

    @property
    def rotation_degrees(self) -> float:
        """The angle of the similarity's rotation, degrees (0 to 180)."""
        return _angle_degrees(self.matrix[:3, :3] / self.scale)

    def to_input(self, points: Any) -> np.ndarray:
        """Points ``(P, 3)`` in the head's frame (meters) back in the input's own frame and units:
        the inverse of the similarity, so a result lands on the input as the user gave it."""
        p = np.asarray(points, dtype=np.float64)
        inverse = np.linalg.inv(self.matrix)
        return p @ inverse[:3, :3].T + inverse[:3, 3]

    def summary(self) -> str:
        """One line for a command's output: the scale, rotation and residual found."""
        inliers = "" if self.inliers is None else (f", {100 * self.inliers:.0f} % of the points within "
                                                    f"{INLIER_DISTANCE * 1000:g} mm")
        if self.landmark_rms is not None:
            inliers += f", landmarks {self.landmark_rms * 1000:.1f} mm from the model's"
        if self.runner_up_ratio is not None:
            inliers += f", the runner-up {self.runner_up_ratio:.1f}x the cost"
        return (f"aligned to the template: scale {self.scale:.6g}, rotation {self.rotation_degrees:.1f} deg, "
                f"residual {self.rms * 1000:.2f} mm RMS{inliers}")


def _angle_degrees(rotation: np.ndarray) -> float:
    """The angle of a rotation matrix, degrees (0 to 180)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))


def landmark_points(landmarks: Mapping[str, Any], verts: np.ndarray, model: MorphableModel
                    ) -> tuple[list[str], np.ndarray]:
    """The names and ``(L, 3)`` input-frame points of ``landmarks``: each a vertex index of the input or a point.

    The names are the model's landmarks (``model.landmarks``: on the ICT head ``multipie_00`` ...
    ``multipie_67`` of the 68-point markup, ``nose_tip``, and region centres such as ``left_eye``).

    Raises:
        ValueError: fewer than 3, an unknown name, an index outside the input, a point that is not 3
            finite numbers, or landmarks on one line.
    """
    if len(landmarks) < 3:
        raise ValueError(f"landmarks: give at least 3 (got {len(landmarks)}), e.g. nose_tip and the eye corners")
    names, points = [], []
    for name, value in landmarks.items():
        if name not in model.landmarks:
            known = ", ".join(k for k in ("nose_tip", "multipie_36", "multipie_45", "multipie_48", "multipie_54",
                                          "multipie_08", "left_eye", "right_eye", "chin") if k in model.landmarks)
            raise ValueError(f"landmarks: {name!r} is not a landmark of the model {model.name!r} (some it has: {known})")
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            if not 0 <= int(value) < len(verts):
                raise ValueError(f"landmarks: {name} is vertex {value}, outside the input's {len(verts)} vertices")
            point = verts[int(value)]
        else:
            point = np.asarray(value, dtype=np.float64)
            if point.shape != (3,) or not np.isfinite(point).all():
                raise ValueError(f"landmarks: {name} must be a vertex index or 3 finite coordinates, got {value!r}")
        names.append(name)
        points.append(point)
    pts = np.array(points, dtype=np.float64)
    if np.linalg.svd(pts - pts.mean(0), compute_uv=False)[1] < 1e-9 * max(np.ptp(pts), 1e-300):
        raise ValueError("landmarks: they lie on one line; give 3 or more that span the face")
    return names, pts


def _similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``(4, 4)``: the rotation, uniform scale and translation best taking ``src`` onto ``dst`` (Umeyama)."""
    cs, cd = src.mean(0), dst.mean(0)
    a, b = src - cs, dst - cd
    u, sv, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    scale = float(np.trace(np.diag(sv) @ d) / np.sum(a * a))
    matrix = np.eye(4)
    matrix[:3, :3] = scale * rot
    matrix[:3, 3] = cd - scale * rot @ cs
    return matrix


def _principal_axes(p: np.ndarray) -> np.ndarray:
    c = p - p.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return vt  # rows: axes by decreasing spread


def _candidate_rotations(src: np.ndarray, dst: np.ndarray) -> list[np.ndarray]:
    """The identity and every proper rotation mapping ``src``'s principal axes onto ``dst``'s."""
    a, b = _principal_axes(src), _principal_axes(dst)
    rotations = [np.eye(3)]
    for signs in itertools.product((1.0, -1.0), repeat=3):
        r = b.T @ np.diag(signs) @ a
        if np.linalg.det(r) > 0:
            rotations.append(r)
    return rotations


def _coefficient_range(model: MorphableModel) -> tuple[np.ndarray, np.ndarray]:
    """``(low (K,), high (K,))``: the range the refinement keeps each coefficient in: identities within
    ``MAX_COEFFICIENT`` std, expressions too, or in [0, 1] on a head of blend weights (ICT)."""
    low = np.full(model.n_shape + model.n_expr, -MAX_COEFFICIENT)
    high = np.full(model.n_shape + model.n_expr, MAX_COEFFICIENT)
    if model.expression_prior == "blendshape":
        low[model.n_shape:], high[model.n_shape:] = 0.0, 1.0
    return low, high


def _skew(q: np.ndarray) -> np.ndarray:
    """``(P, 3) -> (P, 3, 3)``: the matrices ``[q]_x`` with ``[q]_x w = q x w``."""
    z = np.zeros(len(q))
    return np.stack([np.stack([z, -q[:, 2], q[:, 1]], -1), np.stack([q[:, 2], z, -q[:, 0]], -1),
                     np.stack([-q[:, 1], q[:, 0], z], -1)], 1)


def _model_refine(p: np.ndarray, model: MorphableModel, matrix: np.ndarray,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Fit the similarity and the model's coefficients together (``MODEL_ROUNDS`` Gauss-Newton rounds).

    Each round takes the aligned points' closest points on the model's current surface and solves
    one linear least-squares problem, point to plane, for a small rotation, scale and translation
    about the points' centroid and the coefficients at once (a ridge on the coefficients, of
    ``MODEL_NOISE``): solved apart, pose and shape trade against each other and the pose creeps. Returns
    ``(matrix (4, 4), coefficients (K,), rms m over every point)``.
    """
    faces = model.faces.cpu().numpy()
    template = model.v_template.detach().cpu().double().numpy()
    dirs = model.shapedirs.detach().cpu().double().numpy()  # (N, 3, K)
    k = dirs.shape[2]
    sub = p[rng.choice(len(p), MODEL_POINTS, replace=False)] if len(p) > MODEL_POINTS else p
    coef = np.zeros(k)
    low, high = _coefficient_range(model)
    ridge = np.zeros(7 + k)
    ridge[7:] = MODEL_NOISE ** 2  # a N(0, 1) prior on each coefficient against MODEL_NOISE of misfit
    for _ in range(MODEL_ROUNDS):
        moved = sub @ matrix[:3, :3].T + matrix[:3, 3]
        surface = template + dirs @ coef
        _, face_id, bary, _ = closest_point(surface, faces, moved)
        corners = faces[face_id]
        tri = surface[corners]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-30
        basis = np.einsum("pj,pjck->pck", bary, dirs[corners])  # (P, 3, K)
        base = np.einsum("pj,pjc->pc", bary, template[corners])
        centre = moved.mean(0)
        q = moved - centre
        jac = np.concatenate([-_skew(q), q[:, :, None], np.broadcast_to(np.eye(3), (len(q), 3, 3)), -basis], 2)
        # Point to plane: only the gap along the surface normal counts, so the points slide along the
        # surface freely and a turn converges in a few rounds, not dozens.
        a = np.einsum("pc,pcu->pu", normal, jac)
        # Bounded: unbounded, the coefficients can run off while the points shrink to meet them. The
        # coefficients stay in the model's range, each round's change of scale small; the ridge rows
        # are the prior.
        rows = np.concatenate([a, np.diag(np.sqrt(ridge))[7:]])
        rhs = np.concatenate([np.einsum("pc,pc->p", normal, base - moved), np.zeros(k)])
        bounds = (np.concatenate([[-np.inf] * 3, [-MAX_SCALE_STEP], [-np.inf] * 3, low]),
                  np.concatenate([[np.inf] * 3, [MAX_SCALE_STEP], [np.inf] * 3, high]))
        x = lsq_linear(rows, rhs, bounds=bounds, method="bvls").x
        step = np.eye(4)
        step[:3, :3] = (1 + x[3]) * Rotation.from_rotvec(x[:3]).as_matrix()
        step[:3, 3] = centre + x[4:7] - step[:3, :3] @ centre
        matrix, coef = step @ matrix, x[7:]
    moved = p @ matrix[:3, :3].T + matrix[:3, 3]
    _, _, _, dist = closest_point(template + dirs @ coef, faces, moved)
    return matrix, coef, float(np.sqrt(np.mean(dist ** 2))), float(np.mean(dist <= INLIER_DISTANCE))


def align_to_template(verts: Any, model: MorphableModel, *, faces: Any = None, max_iterations: int = 40,
                      max_rms: float = 0.01, seed: int = 0, landmarks: Mapping[str, Any] | None = None) -> Alignment:
    """Similarity-align a face (mesh or point cloud) onto ``model``'s template surface.

    Args:
        verts: ``(N, 3)`` points in any frame and unit (a mesh's vertices or a cloud).
        model: the morphable model whose template defines the head's frame.
        faces: optional ``(F, 3)`` indices, only checked (the alignment uses the points).
        max_iterations: ICP iterations per starting guess and for the final refinement.
        max_rms: meters; ``converged`` is whether the final RMS distance is within it.
        seed: picks the subset of points used while searching over guesses.
        landmarks: a few named points of the input (:func:`landmark_points`): the similarity that puts them
            on the model's landmarks is the one start, instead of the search (a partial face, a mask or a
            frontal scan, which the search can match to another part of the head). ``converged`` then also
            asks that they end within :data:`MAX_LANDMARK_DISTANCE` of the fitted model's.

    Returns:
        :class:`Alignment`.

    Raises:
        ValueError: empty, non-finite or degenerate input (all points in a plane
            or on a line give no orientation to match), or bad landmarks.
    """
    validate_mesh(verts, faces, name="align_to_template input")
    p = np.asarray(verts.detach().cpu().numpy() if hasattr(verts, "detach") else verts, dtype=np.float64)
    if len(p) < 4:
        raise ValueError(f"align_to_template: {len(p)} points are too few to align (need at least 4)")
    centred = p - p.mean(0)
    spread = np.linalg.svd(centred, compute_uv=False)
    if not spread[2] > 1e-9 * max(spread[0], 1e-300):
        raise ValueError("align_to_template: the points lie on a line or in a plane; no orientation to match")
    template = trimesh.Trimesh(model.v_template.detach().cpu().double().numpy(),
                               model.faces.cpu().numpy(), process=False)
    t_verts = template.vertices
    t_centre = t_verts.mean(0)
    t_rms = np.sqrt(((t_verts - t_centre) ** 2).sum(1).mean())
    rms = np.sqrt((centred ** 2).sum(1).mean())
    rng = np.random.default_rng(seed)
    sub = p[rng.choice(len(p), SEARCH_POINTS, replace=False)] if len(p) > SEARCH_POINTS else p

    # The search runs against dense surface samples (a k-d tree: fast); the winner is refined on the mesh.
    dense, _, _ = sample_point_cloud(t_verts, template.faces, TEMPLATE_SAMPLES, seed=seed)
    named = landmark_points(landmarks, p, model) if landmarks is not None else None
    starts = [] if named is None else [_similarity(named[1], t_verts[[model.landmarks[n] for n in named[0]]])]
    best: tuple[float, np.ndarray] | None = None
    ends: list[tuple[float, np.ndarray]] = []
    for initial in starts:
        matrix, _, cost = trimesh.registration.icp(sub, dense, initial=initial, max_iterations=max_iterations,
                                                   reflection=False, scale=True)
        best = (cost, matrix)
    for scale in sorted({1.0, float(t_rms / rms)}) if named is None else ():
        # A start at scale 1 keeps a face mask (smaller than the head) at its size; the RMS
        # ratio rescues other units (millimetres) and other sizes.
        for r in _candidate_rotations(centred * scale, t_verts):
            initial = np.eye(4)
            initial[:3, :3] = scale * r
            initial[:3, 3] = t_centre - scale * r @ p.mean(0)
            matrix, moved, cost = trimesh.registration.icp(sub, dense, initial=initial,
                                                           max_iterations=max_iterations, reflection=False,
                                                           scale=True)
            ends.append((cost, matrix))
            if best is None or cost < best[0]:
                best = (cost, matrix)
    assert best is not None
    runner_up = _runner_up_ratio(best, ends)
    matrix, coef, final, inliers = _model_refine(p, model, best[1], rng)
    moved = p @ matrix[:3, :3].T + matrix[:3, 3]
    scale = float(np.cbrt(np.linalg.det(matrix[:3, :3])))
    landmark_rms = None
    if named is not None:
        fitted = t_verts + model.shapedirs.detach().cpu().double().numpy() @ coef
        ends = named[1] @ matrix[:3, :3].T + matrix[:3, 3]
        landmark_rms = float(np.sqrt(np.mean(np.sum((ends - fitted[[model.landmarks[n] for n in named[0]]]) ** 2, 1))))
    converged = final <= max_rms and (landmark_rms is None or landmark_rms <= MAX_LANDMARK_DISTANCE)
    return Alignment(verts=np.asarray(moved), matrix=np.asarray(matrix), scale=scale, rms=final,
                     converged=converged, coefficients=coef, inliers=inliers, landmark_rms=landmark_rms,
                     runner_up_ratio=runner_up, span=_span(np.asarray(moved), model))


def _span(aligned: np.ndarray, model: MorphableModel) -> float:
    """The aligned points' RMS radius about their centroid over the model's face region's (or the template's)."""
    template = model.v_template.detach().cpu().double().numpy()
    region = model.regions.get("face")
    reference = template if region is None or len(region) < 4 else template[region.cpu().numpy()]
    radius = lambda x: float(np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean()))  # noqa: E731
    return radius(aligned) / radius(reference)


def _runner_up_ratio(best: tuple[float, np.ndarray], ends: list[tuple[float, np.ndarray]]) -> float | None:
    """The lowest ICP cost among the starts that ended ``_DISTINCT_DEGREES`` or more from the winner's rotation,
    over the winner's cost (None: every start ended at the winner)."""
    def rotation(matrix: np.ndarray) -> np.ndarray:
        return matrix[:3, :3] / np.cbrt(np.linalg.det(matrix[:3, :3]))

    r0 = rotation(best[1])
    others = [cost for cost, matrix in ends if _angle_degrees(rotation(matrix) @ r0.T) >= _DISTINCT_DEGREES]
    return float(min(others) / max(best[0], 1e-300)) if others else None
