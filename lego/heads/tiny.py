"""The tiny synthetic head: a FLAME-layout morphable model generated procedurally.

The head is the zero level set of a signed distance field built from smooth
unions of ellipsoids, capsules and spheres (cranium, jaw, neck, brow ridge,
eye sockets with closed-lid eyeballs, nose with alae and nostrils, arched lips
with a mouth line, chin, cheeks, ears). Vertices are found by casting rays
from fixed origins along fixed directions and keeping the last surface
crossing: the head's upper half from a centre point (a polar grid), the
lower half horizontally from the neck axis (a cylindrical grid), so the neck
opening is a clean ring. The column spacing is denser on the face.

The bases are landmark-anchored smooth displacement fields (head width, nose
length, jaw open, smile, ...) orthonormalized in vertex space and scaled by
decreasing standard deviations, so that coefficients are unit normals as in
FLAME. Everything is deterministic: ``lego build-data`` rewrites
``data/synthetic/tiny_head.npz`` byte for byte.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lego.morphable import MorphableModel

__all__ = [
    "head_sdf", "HeadGrid", "build_head_mesh", "FEATURES", "head_regions", "EXPRESSION_PEAK",
    "EXPRESSION_PEAK_DEFAULT", "build_tiny_head",
]

# -- signed distance primitives (numpy, p is (..., 3), meters) --------------------------


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum: a union whose seam is rounded over width k."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smin(-a, -b, k)


def _ellipsoid(p: np.ndarray, c, r) -> np.ndarray:
    # Inigo Quilez's bound: not exact, but its zero set is the ellipsoid and it is smooth.
    c, r = np.asarray(c, float), np.asarray(r, float)
    q = (p - c) / r
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / r, axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _sphere(p: np.ndarray, c, r: float) -> np.ndarray:
    return np.linalg.norm(p - np.asarray(c, float), axis=-1) - r


def _round_cone(p: np.ndarray, a, b, r1: float, r2: float | None = None) -> np.ndarray:
    """A capsule from a to b whose radius goes linearly from r1 to r2."""
    r2 = r1 if r2 is None else r2
    a, b = np.asarray(a, float), np.asarray(b, float)
    pa, ba = p - a, b - a
    h = np.clip((pa @ ba) / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(pa - h[..., None] * ba, axis=-1) - (r1 + (r2 - r1) * h)


def head_sdf(p: np.ndarray) -> np.ndarray:
    """Signed distance (approximately, meters) to the synthetic head; negative inside."""
    d = _ellipsoid(p, [0, 0.03, -0.012], [0.074, 0.088, 0.097])  # cranium
    d = _smin(d, _ellipsoid(p, [0, -0.04, 0.03], [0.056, 0.066, 0.066]), 0.03)  # jaw and face mass
    d = _smin(d, _ellipsoid(p, [0, -0.088, 0.064], [0.024, 0.02, 0.02]), 0.02)  # chin
    for s in (-1, 1):  # cheeks
        d = _smin(d, _ellipsoid(p, [s * 0.04, -0.012, 0.06], [0.022, 0.024, 0.022]), 0.02)
    d = _smin(d, _round_cone(p, [0, -0.25, -0.02], [0, -0.03, -0.025], 0.05), 0.03)  # neck
    for s in (-1, 1):  # arched brow ridge
        d = _smin(d, _round_cone(p, [s * 0.052, 0.040, 0.062], [s * 0.018, 0.050, 0.083], 0.007, 0.010), 0.012)
        d = _smin(d, _round_cone(p, [s * 0.018, 0.050, 0.083], [0, 0.046, 0.086], 0.010, 0.009), 0.012)
    for s in (-1, 1):  # eye sockets, then the closed-lid eyeballs inside them
        d = _smax(d, -_sphere(p, [s * 0.032, 0.026, 0.098], 0.02), 0.008)
    for s in (-1, 1):
        d = _smin(d, _sphere(p, [s * 0.032, 0.025, 0.070], 0.0175), 0.004)
    d = _smin(d, _round_cone(p, [0, 0.03, 0.088], [0, -0.018, 0.116], 0.006, 0.011), 0.008)  # nose
    for s in (-1, 1):  # alae, then nostrils
        d = _smin(d, _sphere(p, [s * 0.0135, -0.022, 0.099], 0.0085), 0.005)
    for s in (-1, 1):
        d = _smax(d, -_sphere(p, [s * 0.007, -0.034, 0.106], 0.0045), 0.003)
    for s in (-1, 1):  # upper lip, lower lip, the mouth line between them
        d = _smin(d, _round_cone(p, [s * 0.025, -0.049, 0.084], [0, -0.0445, 0.097], 0.0035, 0.0068), 0.006)
        d = _smin(d, _round_cone(p, [s * 0.023, -0.052, 0.083], [0, -0.0595, 0.094], 0.0035, 0.0078), 0.006)
        d = _smax(d, -_round_cone(p, [s * 0.027, -0.0505, 0.090], [0, -0.0515, 0.1045], 0.0015, 0.0032), 0.002)
    for s in (-1, 1):  # ears with a concha
        d = _smin(d, _ellipsoid(p, [s * 0.077, 0.005, -0.012], [0.014, 0.032, 0.019]), 0.006)
        d = _smax(d, -_sphere(p, [s * 0.093, 0.0, -0.008], 0.011), 0.004)
    return d


# -- the grid of rays ------------------------------------------------------------------


def _warped(n: int, lo: float, hi: float, peaks: list[tuple[float, float, float]]) -> np.ndarray:
    """n values from lo to hi (inclusive) spaced by a density 1 + sum a*gauss((x-c)/w)."""
    x = np.linspace(lo, hi, 4001)
    dens = np.ones_like(x)
    for c, w, a in peaks:
        dens += a * np.exp(-0.5 * ((x - c) / w) ** 2)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(x))])
    return np.interp(np.linspace(0.0, 1.0, n), cdf / cdf[-1], x)


@dataclass(frozen=True)
class HeadGrid:
    """Resolution of the ray grid: columns around, rows on the cranium and below."""

    columns: int = 52
    upper_rows: int = 18
    lower_rows: int = 26
    neck_bottom: float = 0.19  # meters below the head centre

    @property
    def n_verts(self) -> int:
        return 1 + self.columns * (self.upper_rows + self.lower_rows)


def build_head_mesh(grid: HeadGrid = HeadGrid()) -> tuple[np.ndarray, np.ndarray]:
    """Template vertices ``(N, 3)`` (meters) and faces ``(F, 3)`` of the neutral head."""
    if grid.columns % 2:
        raise ValueError("columns must be even so the grid is left-right symmetric")
    half = _warped(grid.columns // 2 + 1, 0.0, np.pi, [(0.0, 0.9, 2.2)])
    azimuth = np.mod(np.concatenate([half, -half[1:-1][::-1]]), 2 * np.pi)  # column c mirrors C - c
    centre = np.array([0.0, 0.0, -0.005])
    polar = _warped(grid.upper_rows, np.radians(9), np.radians(88), [(np.radians(70), np.radians(15), 1.0)])
    t, a = np.meshgrid(polar, azimuth, indexing="ij")
    dir_up = np.stack([np.sin(t) * np.sin(a), np.cos(t), np.sin(t) * np.cos(a)], -1).reshape(-1, 3)
    heights = -_warped(grid.lower_rows, 0.006, grid.neck_bottom, [(0.05, 0.025, 2.0)])
    y, a = np.meshgrid(heights, azimuth, indexing="ij")
    dir_lo = np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], -1).reshape(-1, 3)
    org_lo = np.stack([np.zeros_like(a), y, np.full_like(a, -0.015)], -1).reshape(-1, 3)
    dirs = np.concatenate([[[0.0, 1.0, 0.0]], dir_up, dir_lo])
    origins = np.concatenate([[centre], np.broadcast_to(centre, dir_up.shape), org_lo])

    # March each ray, keep the last inside->outside crossing, refine by bisection.
    radii = np.linspace(0.0, 0.2, 801)
    pts = origins[:, None] + radii[None, :, None] * dirs[:, None, :]
    inside = head_sdf(pts.reshape(-1, 3)).reshape(len(dirs), len(radii)) < 0
    last = len(radii) - 1 - np.argmax(inside[:, ::-1], axis=1)
    lo, hi = radii[last], radii[np.minimum(last + 1, len(radii) - 1)]
    for _ in range(25):
        mid = 0.5 * (lo + hi)
        neg = head_sdf(origins + mid[:, None] * dirs) < 0
        lo, hi = np.where(neg, mid, lo), np.where(neg, hi, mid)
    verts = origins + 0.5 * (lo + hi)[:, None] * dirs

    cols, rows = grid.columns, grid.upper_rows + grid.lower_rows
    ring = np.arange(rows)[:, None] * cols + np.arange(cols)[None, :] + 1  # (rows, cols)
    # Grazing rays can round differently on the two sides: copy the +x half's mirror image.
    mirror = (cols - np.arange(cols)) % cols
    right = np.arange(cols) > cols // 2
    verts[ring[:, right]] = verts[ring[:, mirror[right]]] * np.array([-1.0, 1.0, 1.0])
    verts[ring[:, [0, cols // 2]], 0] = 0.0
    verts[0, 0] = 0.0
    nxt = np.roll(ring, -1, axis=1)
    cap = np.stack([np.zeros(cols, int), ring[0], nxt[0]], 1)
    a_, b_, c_, e_ = ring[:-1], nxt[:-1], ring[1:], nxt[1:]
    # Mirror the quad diagonal across the midline so the mesh itself is symmetric.
    left = np.arange(cols) < cols // 2
    t1 = np.where(left[None, :, None], np.stack([a_, c_, e_], -1), np.stack([a_, c_, b_], -1))
    t2 = np.where(left[None, :, None], np.stack([a_, e_, b_], -1), np.stack([b_, c_, e_], -1))
    faces = np.concatenate([cap, np.stack([t1, t2], 2).reshape(-1, 3)])
    return verts, faces.astype(np.int64)


# -- landmarks and regions ---------------------------------------------------------------

#: Feature centres on the neutral head, meters (x toward the subject's left).
FEATURES = {
    "left_eye": (0.032, 0.025, 0.086), "right_eye": (-0.032, 0.025, 0.086),
    "nose_tip": (0.0, -0.018, 0.125), "nose": (0.0, 0.0, 0.11),
    "mouth": (0.0, -0.051, 0.1), "chin": (0.0, -0.092, 0.08), "forehead": (0.0, 0.08, 0.08),
    "left_ear": (0.09, 0.005, -0.012), "right_ear": (-0.09, 0.005, -0.012),
    "left_cheek": (0.05, -0.02, 0.075), "right_cheek": (-0.05, -0.02, 0.075),
    "left_mouth_corner": (0.025, -0.05, 0.086), "right_mouth_corner": (-0.025, -0.05, 0.086),
    "left_brow": (0.032, 0.05, 0.085), "right_brow": (-0.032, 0.05, 0.085),
}
_REGION_RADIUS = {"left_eye": 0.02, "right_eye": 0.02, "nose": 0.028, "mouth": 0.03, "chin": 0.022,
                  "forehead": 0.035, "left_ear": 0.03, "right_ear": 0.03, "left_cheek": 0.025,
                  "right_cheek": 0.025}


def head_regions(verts: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Named vertex regions and single landmarks of the synthetic head."""
    regions: dict[str, np.ndarray] = {}
    for key, radius in _REGION_RADIUS.items():
        regions[key] = np.flatnonzero(np.linalg.norm(verts - np.array(FEATURES[key]), axis=1) < radius)
    # The face mask used by "crop": in front of the ears, above the neck.
    regions["face"] = np.flatnonzero((verts[:, 2] > 0.02) & (verts[:, 1] > -0.115) & (verts[:, 1] < 0.095))
    regions["neck"] = np.flatnonzero(verts[:, 1] < -0.12)
    landmarks = {k: int(np.argmin(np.linalg.norm(verts - np.array(c), axis=1))) for k, c in FEATURES.items()}
    nose = regions["nose"]
    landmarks["nose_tip"] = int(nose[np.argmax(verts[nose, 2])])
    return regions, landmarks


# -- smooth fields ------------------------------------------------------------------------


def _gauss(p: np.ndarray, c, s: float) -> np.ndarray:
    return np.exp(-0.5 * np.sum((p - np.asarray(c, float)) ** 2, axis=-1) / s**2)


def _bump(p: np.ndarray, c, r: float) -> np.ndarray:
    """Compactly supported C1 bump: exactly zero beyond radius r."""
    q = np.sum((p - np.asarray(c, float)) ** 2, axis=-1) / r**2
    return np.clip(1.0 - q, 0.0, None) ** 2


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _pair(p: np.ndarray, c, s: float, vec_left, vec_right=None) -> np.ndarray:
    """A symmetric pair of Gaussian-weighted displacements at (+x, y, z) and (-x, y, z)."""
    c = np.asarray(c, float)
    vl = np.asarray(vec_left, float)
    vr = vl * np.array([-1.0, 1.0, 1.0]) if vec_right is None else np.asarray(vec_right, float)
    cr = c * np.array([-1.0, 1.0, 1.0])
    return _gauss(p, c, s)[:, None] * vl + _gauss(p, cr, s)[:, None] * vr


def _identity_fields(p: np.ndarray, n: np.ndarray) -> list[tuple[str, np.ndarray]]:
    x, y, z = p.T
    above_neck = _smoothstep(-0.16, -0.09, y)[:, None]
    front = _smoothstep(0.0, 0.06, z)[:, None]
    lower = _smoothstep(-0.01, -0.06, y)[:, None]
    zero = np.zeros_like(x)
    f = [
        ("head width", np.stack([x, zero, zero], 1) * above_neck),
        ("head depth", np.stack([zero, zero, z + 0.012], 1) * above_neck),
        ("cranium height", np.stack([zero, np.clip(y - 0.02, 0, None), zero], 1)),
        ("face length", np.stack([zero, -_smoothstep(-0.02, -0.09, y), zero], 1) * front * above_neck),
        ("jaw width", np.stack([x, zero, zero], 1) * lower * above_neck),
        ("chin protrusion", _gauss(p, FEATURES["chin"], 0.02)[:, None] * [0, 0, 1.0]),
        ("nose length", _gauss(p, FEATURES["nose_tip"], 0.018)[:, None] * [0, -0.3, 1.0]),
        ("nose width", _pair(p, (0.014, -0.022, 0.1), 0.012, (1.0, 0, 0))),
        ("eye spacing", _pair(p, FEATURES["left_eye"], 0.016, (1.0, 0, 0))),
        ("cheek fullness", (_gauss(p, FEATURES["left_cheek"], 0.022) + _gauss(p, FEATURES["right_cheek"], 0.022))[:, None] * n),
        ("brow ridge", (_gauss(p, FEATURES["left_brow"], 0.016) + _gauss(p, FEATURES["right_brow"], 0.016))[:, None] * [0, 0.3, 1.0]),
        ("forehead slope", (_gauss(p, FEATURES["forehead"], 0.035) * np.clip((y - 0.04) / 0.05, 0, None))[:, None] * [0, 0, 1.0]),
        ("lip fullness", _gauss(p, FEATURES["mouth"], 0.014)[:, None] * n),
        ("mouth width", _pair(p, FEATURES["left_mouth_corner"], 0.01, (1.0, 0, -0.3))),
        ("ear size", (_gauss(p, FEATURES["left_ear"], 0.022) + _gauss(p, FEATURES["right_ear"], 0.022))[:, None]
         * (p - np.where(x[:, None] > 0, FEATURES["left_ear"], FEATURES["right_ear"])) * [0, 1.0, 1.0]),
        ("ear protrusion", _pair(p, FEATURES["left_ear"], 0.02, (1.0, 0, 0))),
        ("occiput", _gauss(p, (0, 0.02, -0.11), 0.05)[:, None] * [0, 0, -1.0]),
        ("neck thickness", np.stack([x, zero, z + 0.02], 1) * (1 - above_neck)),
        ("jaw angle", _pair(p, (0.05, -0.06, 0.0), 0.02, (1.0, -0.5, 0))),
        ("nose bridge", _gauss(p, (0, 0.025, 0.095), 0.012)[:, None] * [0, 0, 1.0]),
        ("eye depth", _pair(p, FEATURES["left_eye"], 0.014, (0, 0, -1.0))),
        ("eye height", _pair(p, FEATURES["left_eye"], 0.018, (0, 1.0, 0))),
        ("cheekbones", _pair(p, (0.055, 0.0, 0.055), 0.018, (1.0, 0.3, 0.5))),
        ("chin height", _gauss(p, FEATURES["chin"], 0.022)[:, None] * [0, -1.0, 0]),
    ]
    return f


def _expression_fields(p: np.ndarray, n: np.ndarray, jaw_weight: np.ndarray) -> list[tuple[str, np.ndarray]]:
    x, y, z = p.T
    jaw = np.array(_JOINTS["jaw"])
    lips = _gauss(p, FEATURES["mouth"], 0.016)[:, None]
    upper_lip = (lips[:, 0] * (y > -0.0505))[:, None]
    lower_lip = (lips[:, 0] * (y <= -0.0505))[:, None]
    corners = lambda s: _pair(p, FEATURES["left_mouth_corner"], s, (1.0, 0, 0))  # noqa: E731
    f = [
        # Rotation of the jaw-weighted region about the jaw's x axis, linearized.
        ("jaw open", jaw_weight[:, None] * np.stack([np.zeros_like(x), -(z - jaw[2]), y - jaw[1]], 1)),
        ("smile", _pair(p, FEATURES["left_mouth_corner"], 0.012, (0.5, 1.0, -0.6))
         + _pair(p, FEATURES["left_cheek"], 0.015, (0.0, 0.4, 0.2))),
        ("mouth corners down", _pair(p, FEATURES["left_mouth_corner"], 0.011, (0.0, -1.0, 0.0)) + lower_lip * [0, -0.5, 0]),
        ("pucker", lips * [0, 0, 1.0] - corners(0.01) * 0.8),
        ("brow raise", (_gauss(p, FEATURES["left_brow"], 0.02) + _gauss(p, FEATURES["right_brow"], 0.02))[:, None] * [0, 1.0, 0]),
        ("brow furrow", _pair(p, (0.014, 0.046, 0.09), 0.011, (-0.7, -1.0, 0.0))),
        ("blink", _pair(p, (0.032, 0.034, 0.082), 0.009, (0, -1.0, 0.3))),
        ("cheek puff", (_gauss(p, (0.045, -0.04, 0.07), 0.018) + _gauss(p, (-0.045, -0.04, 0.07), 0.018))[:, None] * n),
        ("lip press", upper_lip * [0, -0.5, -1.0] + lower_lip * [0, 0.5, -1.0]),
        ("nose wrinkle", _pair(p, (0.014, -0.01, 0.1), 0.01, (0, 1.0, 0)) + upper_lip * [0, 0.6, 0]),
        ("mouth sideways", lips * [1.0, 0, 0]),
        ("squint", _pair(p, (0.032, 0.013, 0.085), 0.009, (0, 1.0, 0.2))),
    ]
    return f


def _orthonormal_basis(fields: list[np.ndarray]) -> np.ndarray:
    """Gram-Schmidt (via QR) of flattened fields, in order, signs kept: ``(3N, K)``."""
    mat = np.stack([f.reshape(-1) for f in fields], 1)
    q, r = np.linalg.qr(mat)
    q *= np.sign(np.diag(r))[None, :]
    return q


# -- skinning -----------------------------------------------------------------------------

#: Rest joint locations, meters: FLAME's order (global, neck, jaw, left eye, right eye).
_JOINTS = {"global": (0.0, -0.15, -0.018), "neck": (0.0, -0.07, -0.02), "jaw": (0.0, -0.012, 0.0),
           "left_eye": (0.032, 0.025, 0.070), "right_eye": (-0.032, 0.025, 0.070)}


def _skinning_weights(p: np.ndarray) -> np.ndarray:
    """``(N, 5)`` weights; the jaw and eye weights are exactly zero outside their regions."""
    x, y, z = p.T
    neck = _smoothstep(-0.16, -0.11, y)  # the bottom of the neck follows the global joint only
    jaw = (_smoothstep(-0.043, -0.054, y)  # below the mouth line
           * _smoothstep(0.0, 0.035, z)  # in front of the ears
           * _smoothstep(-0.135, -0.105, y))  # above the throat
    eyes = [_bump(p, np.array(_JOINTS[k]) + [0, 0, 0.016], 0.012) for k in ("left_eye", "right_eye")]
    w = np.zeros((len(p), 5))
    w[:, 2] = jaw * neck
    w[:, 3] = eyes[0] * neck
    w[:, 4] = eyes[1] * neck
    w[:, 1] = neck - w[:, 2:].sum(1)
    w[:, 0] = 1.0 - neck
    return w


def _joint_regressor(verts: np.ndarray, weights: np.ndarray, k: int = 24) -> np.ndarray:
    """``(5, N)``: each joint a sum-to-one combination of its k most influenced vertices.

    Chosen with the least-norm correction of uniform weights, so the regressor
    reproduces the rest joints exactly and follows the vertices when the shape
    changes (FLAME's ``J_regressor`` plays the same role).
    """
    reg = np.zeros((5, len(verts)))
    for j, key in enumerate(_JOINTS):
        target = np.array(_JOINTS[key])
        # The jaw joint sits in front of the ears: regress it from both ears' fronts.
        if key == "jaw":
            idx = np.argsort(np.abs(np.abs(verts[:, 0]) - 0.07) + np.abs(verts[:, 1] - target[1]) + np.abs(verts[:, 2] - 0.02))[:k]
        else:
            idx = np.argsort(np.linalg.norm(verts - target, axis=1))[:k]
        a = np.vstack([verts[idx].T, np.ones(k)])  # (4, k)
        w0 = np.full(k, 1.0 / k)
        w = w0 + a.T @ np.linalg.solve(a @ a.T, np.append(target, 1.0) - a @ w0)
        reg[j, idx] = w
    return reg


def _pose_correctives(p: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``(N, 3, 36)`` small, smooth corrective shapes, local to their joint's vertices.

    Learned from scans in FLAME; here a plausible hand-made stand-in: opening the
    jaw stretches the skin under the chin forward, turning the neck bulges its side.
    """
    pd = np.zeros((len(p), 3, 36))
    jaw_w = weights[:, 2]
    # Feature index 9*(joint-1) + 3*row + col of (R - I); rotation about x fills (1,2) and (2,1).
    under_chin = jaw_w * _gauss(p, (0, -0.1, 0.05), 0.02)
    pd[:, :, 9 * 1 + 3 * 2 + 1] = under_chin[:, None] * [0, 0.0, 0.004]
    pd[:, :, 9 * 1 + 3 * 1 + 1] = under_chin[:, None] * [0, 0.003, 0.0]
    neck_w = weights[:, 1] * _bump(p, (0, -0.1, -0.02), 0.05)
    pd[:, :, 9 * 0 + 3 * 0 + 2] = neck_w[:, None] * np.stack([np.sign(p[:, 0]) * 0.003, 0 * p[:, 0], 0 * p[:, 0]], 1)
    return pd


# -- the model ---------------------------------------------------------------------------

#: Peak displacement (meters) of one standard deviation of each kind of field:
#: whole-head proportions move most, local features a few millimetres.
_GLOBAL_FIELDS = {"head width", "head depth", "cranium height", "face length", "jaw width", "neck thickness", "occiput"}
IDENTITY_PEAK_GLOBAL, IDENTITY_PEAK_LOCAL = 0.006, 0.0025
EXPRESSION_PEAK = {"jaw open": 0.012}
EXPRESSION_PEAK_DEFAULT = 0.004


def _scaled_basis(named: list[tuple[str, np.ndarray]], peaks: list[float]) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Orthonormal directions scaled to their peak displacement, by decreasing std.

    Returns ``(3N, K)`` columns ``std_k * u_k`` (u orthonormal), their names and stds.
    """
    u = _orthonormal_basis([f for _, f in named])
    peak_of_unit = np.linalg.norm(u.reshape(-1, 3, u.shape[1]), axis=1).max(0)
    std = np.asarray(peaks) / peak_of_unit
    order = np.argsort(-std, kind="stable")  # as PCA: component 0 varies most
    return u[:, order] * std[order], [named[i][0] for i in order], std[order]


def build_tiny_head(grid: HeadGrid = HeadGrid()) -> MorphableModel:
    """Build the embedded default model (deterministic, about 2,300 vertices).

    Returns:
        A ``MorphableModel`` with 24 identity and 12 expression components,
        FLAME's 5 joints and skinning, and named regions and landmarks.
    """
    import trimesh  # trimesh's vertex normals: the fields push along the surface normal

    verts, faces = build_head_mesh(grid)
    normals = np.asarray(trimesh.Trimesh(verts, faces, process=False).vertex_normals)
    weights = _skinning_weights(verts)
    ident = _identity_fields(verts, normals)
    expr = _expression_fields(verts, normals, weights[:, 2])
    id_peaks = [IDENTITY_PEAK_GLOBAL if k in _GLOBAL_FIELDS else IDENTITY_PEAK_LOCAL for k, _ in ident]
    ex_peaks = [EXPRESSION_PEAK.get(k, EXPRESSION_PEAK_DEFAULT) for k, _ in expr]
    b_id, names_id, _ = _scaled_basis(ident, id_peaks)
    b_ex, names_ex, _ = _scaled_basis(expr, ex_peaks)
    shapedirs = np.concatenate([b_id, b_ex], 1).reshape(len(verts), 3, -1)
    regions, landmarks = head_regions(verts)
    parents = np.array([[-1, 0, 1, 1, 1], [0, 1, 2, 3, 4]])
    model = MorphableModel(verts, faces, shapedirs, b_id.shape[1], _pose_correctives(verts, weights),
                           _joint_regressor(verts, weights), weights, parents, regions, landmarks,
                           name="tiny-synthetic-head",
                           component_names={"identity": names_id, "expression": names_ex})
    return model
