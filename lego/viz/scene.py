"""Camera, lights and framing: what both backends agree on so they draw the same picture.

Conventions (FLAME): metres, y up, the face looks toward +z. The camera looks at
the bounding-box centre from the +z side; ``azimuth`` (degrees) swings it about
the y axis toward +x, ``elevation`` (degrees) raises it above the xz plane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lego.viz.inputs import _rgb

__all__ = ["camera_pose"]

# Lights live in the camera frame (x right, y up, +z toward the viewer) so the face
# reads the same from every azimuth. The key comes from the upper left at a fairly
# oblique angle (relief: nose, brows, lips get soft gradients), a weaker fill from
# the right keeps that side out of black, and a faint frontal light plus a little
# ambient lift the crevices. Intensities are pyrender's (linear radiance); ambient
# is a fraction of the albedo.
_LIGHTS_CAM = (
    (np.array([-0.5, 0.7, 0.7]), 3.6),
    (np.array([0.9, 0.0, 0.5]), 1.0),
    (np.array([0.0, 0.0, 1.0]), 0.6),
)
_AMBIENT = 0.08
_ROUGHNESS = 0.75


@dataclass
class _View:
    size: int
    pose: np.ndarray  # (4, 4) camera-to-world, OpenGL convention (looks along -z)
    fov: float  # radians, vertical (= horizontal: square images)
    znear: float
    zfar: float
    distance: float
    background: np.ndarray  # (3,) in [0, 1]


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def camera_pose(
    center: np.ndarray, distance: float, azimuth: float = 0.0, elevation: float = 0.0
) -> np.ndarray:
    """Camera-to-world (4, 4) pose looking at ``center`` from ``distance`` metres.

    At azimuth = elevation = 0 the camera sits on the +z side looking toward -z
    (at the face). Positive azimuth (degrees) moves it toward +x about the y axis;
    positive elevation (degrees) moves it up. Composing rotations (instead of a
    look-at) keeps it well defined at elevation = +-90.

    Args:
        center: (3,) look-at point, metres.
        distance: metres from ``center``.

    Returns:
        (4, 4) float64, OpenGL convention (the camera looks along its -z).
    """
    rot = _rot_y(math.radians(azimuth)) @ _rot_x(-math.radians(elevation))
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = np.asarray(center, dtype=np.float64) + distance * rot[:, 2]
    return pose


def _make_view(
    points: np.ndarray,
    size: int,
    azimuth: float,
    elevation: float,
    distance: float | None,
    fov: float,
    background: Any,
) -> _View:
    """Frame ``points`` ((K, 3), metres) for a ``size`` px square image; angles in degrees."""
    for name, val in (("azimuth", azimuth), ("elevation", elevation), ("fov", fov)):
        if not np.isfinite(val):
            raise ValueError(f"{name} must be finite, got {val}")
    if not 1.0 <= fov <= 170.0:
        raise ValueError(f"fov must be in [1, 170] degrees, got {fov}")
    lo, hi = points.min(0), points.max(0)
    center = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(points - center, axis=1).max())
    radius = max(radius, 1e-6)
    half = math.radians(fov) / 2
    if distance is None:
        # The bounding sphere (not the box) so the framing does not change with azimuth
        # and turntables do not breathe; 5% margin keeps silhouettes off the edge.
        distance = 1.05 * radius / math.sin(half)
    elif not np.isfinite(distance) or distance <= 0:
        raise ValueError(f"distance must be a positive number, got {distance}")
    distance = float(distance)
    # Tight clip planes keep depth precision high enough for the wireframe offset.
    znear = max(distance - 1.5 * radius, 0.01 * distance)
    zfar = distance + 1.5 * radius
    return _View(
        size=size,
        pose=camera_pose(center, distance, azimuth, elevation),
        fov=2 * half,
        znear=znear,
        zfar=zfar,
        distance=distance,
        background=_rgb(background, "background"),
    )


def _world_radius(view: _View, point_px: float) -> float:
    # Radius that spans point_px pixels (diameter) at the look-at distance.
    return 0.5 * point_px * 2 * view.distance * math.tan(view.fov / 2) / view.size


def _wire_alpha(view: _View, positions: np.ndarray, faces: np.ndarray) -> float:
    """Line opacity in [0.2, 1] from how far apart edges land on screen.

    Dense meshes (a Loop-subdivided head at 256 px has edges ~1 px apart) would
    otherwise turn solid black; fading their lines keeps the surface (and its
    checker) readable while the density still shows which topology it is.
    Edges 10+ px long get fully opaque lines, shorter ones proportionally less,
    down to 20% (edges of 2 px or less).
    """
    e = np.linalg.norm(positions[faces[:, 1]] - positions[faces[:, 0]], axis=1)
    px = float(np.median(e)) / (2 * view.distance * math.tan(view.fov / 2)) * view.size
    return float(np.clip(px / 10.0, 0.2, 1.0))
