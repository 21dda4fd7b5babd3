"""What a surface looks like before lighting: default colours, sRGB handling, UVs, the checker.

Both backends take their surface colours from here, so a checkerboard or a
per-vertex colour comes out the same from pyrender and from matplotlib:

* :func:`cylindrical_uv` and the seam split give topology-independent UVs;
* ``_checker_tone`` is the one parity rule (light where ``floor(2u) + floor(2v)``
  is even), used per texel for pyrender's texture and per face by matplotlib.
"""

from __future__ import annotations

import numpy as np

from lego.viz.inputs import ArrayLike, _check_verts

__all__ = ["DEFAULT_COLOR", "DEFAULT_POINT_COLOR", "cylindrical_uv"]

DEFAULT_COLOR = (0.75, 0.72, 0.68)
DEFAULT_POINT_COLOR = (0.85, 0.12, 0.10)
# Checker tones, multiplied into the surface colour (sRGB-ish space).
_CHECK_LIGHT = 1.0
_CHECK_DARK = 0.22
_WIRE_COLOR = (0.06, 0.06, 0.07)


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    # pyrender gamma-encodes its output with a 2.2 power (not the sRGB curve), so
    # the inverse of that same power makes the displayed colour match the request.
    return np.power(np.clip(c, 0.0, 1.0), 2.2)


def cylindrical_uv(verts: ArrayLike) -> np.ndarray:
    """Cylindrical UVs about the vertical (y) axis through the bounding-box centre.

    ``u = atan2(x - cx, z - cz) / 2pi + 1/2`` (so the seam sits at the back, -z) and
    ``v = (y - y_min) / (pi * (w_x + w_z) / 2)``, i.e. ``y`` measured in units of the
    approximate circumference, so one unit of ``u`` and of ``v`` span about the same
    arc length and checker squares come out square. Only the bounding box enters,
    so two topologies of the same surface get (nearly) the same pattern.

    Args:
        verts: (N, 3) positions, metres.

    Returns:
        (N, 2) float64; ``u`` in [0, 1], ``v`` >= 0.
    """
    v = _check_verts(verts)
    lo, hi = v.min(0), v.max(0)
    c = 0.5 * (lo + hi)
    u = np.arctan2(v[:, 0] - c[0], v[:, 2] - c[2]) / (2 * np.pi) + 0.5
    circ = np.pi * 0.5 * ((hi[0] - lo[0]) + (hi[2] - lo[2]))
    circ = circ if circ > 1e-12 else 1.0
    return np.stack([u, (v[:, 1] - lo[1]) / circ], axis=1)


def _split_seam(
    faces: np.ndarray, uv: np.ndarray, extra: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Unweld faces that straddle the u = 0/1 wrap so the texture does not run backwards.

    A face with corners at u = 0.98 and 0.02 would otherwise interpolate through the
    whole texture. Its low-u corners get duplicated vertices with u + 1; a REPEAT
    sampler maps those to the right texels. ``extra`` are per-vertex arrays
    (positions, normals, colours) duplicated alongside.

    Args:
        faces: (F, 3) int64; uv: (N, 2); extra: arrays of N rows each.

    Returns:
        (faces (F, 3), uv (N', 2), extra with N' rows each), N' >= N.
    """
    uf = uv[faces, 0]
    seam = (uf.max(1) - uf.min(1)) > 0.5
    if not seam.any():
        return faces, uv, extra
    faces = faces.copy()
    idx = faces[seam]
    low = uv[idx, 0] < 0.5
    src, inv = np.unique(idx[low], return_inverse=True)
    n = uv.shape[0]
    idx[low] = n + inv
    faces[seam] = idx
    uv_new = uv[src].copy()
    uv_new[:, 0] += 1.0
    uv = np.concatenate([uv, uv_new])
    extra = [np.concatenate([a, a[src]]) for a in extra]
    return faces, uv, extra


def _checker_tone(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Checker multiplier at UV coordinates in tile units (one unit = 2 x 2 squares); same shape as u, v."""
    par = (np.floor(2 * u) + np.floor(2 * v)) % 2
    return np.where(par == 0, _CHECK_LIGHT, _CHECK_DARK)


def _checker_texture(px: int = 32) -> np.ndarray:
    """A 2x2-square RGB tile, (2px, 2px, 3) uint8; tiled by a REPEAT sampler.

    Row 0 is v = 1 because pyrender flips the image on upload.
    """
    n = 2 * px
    uu = (np.arange(n) + 0.5) / n
    vv = 1.0 - (np.arange(n) + 0.5) / n
    tone = _checker_tone(uu[None, :], vv[:, None])
    return np.repeat((tone * 255).round().astype(np.uint8)[:, :, None], 3, axis=2)
