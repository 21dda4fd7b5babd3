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

The fit is rigid plus scale, so it cannot remove a face's own shape: what is
left (``fit.rms``) is the face's difference from the template plus any
misfit; a result far above a face's usual few millimetres means a failed
alignment (``fit.converged`` is False beyond ``max_rms``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh

from lego.mesh import validate_mesh
from lego.morphable import MorphableModel
from lego.remesh import closest_point
from lego.sampling import sample_point_cloud

__all__ = ["Alignment", "align_to_template"]

#: Points used while searching over starting guesses (the winner is refined with all points).
SEARCH_POINTS = 600
#: Template surface samples the search aligns to.
TEMPLATE_SAMPLES = 8000
#: ICP iterations of the final refinement on the template mesh (exact closest points, slower).
REFINE_ITERATIONS = 10


@dataclass(frozen=True)
class Alignment:
    """The result of :func:`align_to_template`.

    Attributes:
        verts: ``(N, 3)`` the input in the head's frame, meters.
        matrix: ``(4, 4)`` the similarity taking input coordinates to the head's frame.
        scale: its uniform scale factor (1000 x 0.001: millimetres to meters).
        rms: meters, RMS distance from the aligned points to the template surface.
        converged: ``rms <= max_rms`` (what the caller asked for).
    """

    verts: np.ndarray
    matrix: np.ndarray
    scale: float
    rms: float
    converged: bool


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


def _rms_to_surface(mesh: trimesh.Trimesh, points: np.ndarray) -> float:
    _, _, _, dist = closest_point(mesh.vertices, mesh.faces, points)
    return float(np.sqrt(np.mean(dist ** 2)))


def align_to_template(verts: Any, model: MorphableModel, *, faces: Any = None, max_iterations: int = 40,
                      max_rms: float = 0.01, seed: int = 0) -> Alignment:
    """Similarity-align a face (mesh or point cloud) onto ``model``'s template surface.

    Args:
        verts: ``(N, 3)`` points in any frame and unit (a mesh's vertices or a cloud).
        model: the morphable model whose template defines the head's frame.
        faces: optional ``(F, 3)`` indices, only checked (the alignment uses the points).
        max_iterations: ICP iterations per starting guess and for the final refinement.
        max_rms: meters; ``converged`` is whether the final RMS distance is within it.
        seed: picks the subset of points used while searching over guesses.

    Returns:
        :class:`Alignment`.

    Raises:
        ValueError: empty, non-finite or degenerate input (all points in a plane
            or on a line give no orientation to match).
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
    best: tuple[float, np.ndarray] | None = None
    for scale in sorted({1.0, float(t_rms / rms)}):
        # A start at scale 1 keeps a face mask (smaller than the head) at its size; the RMS
        # ratio rescues other units (millimetres) and other sizes.
        for r in _candidate_rotations(centred * scale, t_verts):
            initial = np.eye(4)
            initial[:3, :3] = scale * r
            initial[:3, 3] = t_centre - scale * r @ p.mean(0)
            matrix, moved, cost = trimesh.registration.icp(sub, dense, initial=initial,
                                                           max_iterations=max_iterations, reflection=False,
                                                           scale=True)
            if best is None or cost < best[0]:
                best = (cost, matrix)
    assert best is not None
    matrix, moved, _ = trimesh.registration.icp(p, template, initial=best[1], max_iterations=REFINE_ITERATIONS,
                                                reflection=False, scale=True)
    final = _rms_to_surface(template, moved)
    scale = float(np.cbrt(np.linalg.det(matrix[:3, :3])))
    return Alignment(verts=np.asarray(moved), matrix=np.asarray(matrix), scale=scale, rms=final,
                     converged=final <= max_rms)
