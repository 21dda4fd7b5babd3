"""Differentiable mesh rendering in pure PyTorch, and the hierarchical camera rig.

The renderer is a small nvdiffrast-style rasterizer that runs on any torch
device (CPU or CUDA) without a compiled extension:

1. **Visibility** (not differentiable). All (mesh, view) pairs are flattened into
   one rasterization. Each face is cut into per-row spans (the x-interval where
   the row's sample line crosses the triangle), so only pixel centres that the
   triangle really covers are enumerated, fully vectorized (no loop over faces,
   pixels or views). A z-buffer keeps the nearest fragment per pixel with one
   ``scatter_reduce(reduce="amax")`` over an int64 key that packs the
   fragment's ``1/depth`` (its float32 bits, which order like the floats for
   positive values) above the face id, so the winning face comes out of the
   same reduction. Front faces go first; back faces then go through a
   conservative hierarchical-z test against that buffer and only those that may
   be visible (through the neck opening, say) are rasterized, which halves the
   work on a head without changing the result.
2. **Interpolation** (differentiable). For each face that won a pixel, the
   screen-space barycentrics, the perspective-correct ``u_k = lambda_k / depth_k``
   and the (unnormalized) camera-space normal ``sum_k u_k n_k`` are all affine
   functions of the pixel position; their coefficients are computed once per
   face from the differentiable projected vertices, and each covered pixel
   evaluates them at its centre. Shading is Lambert + ambient with a
   directional light; normals are flipped on back faces. The per-pixel steps
   have hand-written backward passes that scatter straight into the per-face
   tables, so the backward costs about what the forward does.
3. **Soft silhouettes** (differentiable). Pixels within ``soft_edges`` pixels
   of the object/background boundary get a fractional coverage
   ``clamp(0.5 + d / (2 w), 0, 1)`` of their signed screen distance ``d`` to the
   nearest silhouette edge (a mesh boundary edge, or an edge between a front-
   and a back-facing face in that view), and blend the shaded colour with the
   background. This is what gives silhouettes a gradient with respect to the
   vertices; with ``soft_edges=0`` the coverage is the hard 0/1 mask, whose
   gradient is zero. The ramp is symmetric about the edge, so the soft mask has
   the same area as the hard one on average (no dilation bias). Occlusion
   boundaries inside the object (an ear over the cheek) stay hard.

Conventions:

* World: metres, y up; the tiny head looks toward +z.
* Camera (OpenGL): x right, y up, the camera looks down its **-z** axis;
  ``x_cam = R @ x_world + T``. ``depth`` is the distance along the optical axis,
  ``-z_cam`` (positive in front; the same quantity pyrender returns), not the
  Euclidean ray length.
* Screen: pixels, x to the right, **y downward** (image row 0 is the top row);
  pixel ``(row j, column i)`` is sampled at its centre ``(x, y) = (i + 0.5, j + 0.5)``.
  Images are square, ``H = W = image_size``; ``fov`` is the vertical (= horizontal)
  field of view in **degrees**.
* Faces are rasterized from both sides (no culling: the tiny head is open at the
  neck). A face is front-facing when its corners appear counter-clockwise on
  screen with y up (OpenGL's rule); a pixel covered by a back-facing face is
  shaded with the flipped normal.
* Faces with a corner at or behind the camera plane are dropped (no geometric
  clipping); fragments nearer than ``near`` or farther than ``far`` are discarded
  per pixel, as OpenGL does.
"""

from __future__ import annotations

import hashlib
import math
import weakref
from dataclasses import dataclass, replace
from typing import Any, Callable, Sequence

import torch
from torch import Tensor


__all__ = [
    "Cameras",
    "Light",
    "RenderOutput",
    "RigJitter",
    "RigView",
    "HierarchicalRig",
    "look_at",
    "project",
    "render",
    "DEFAULT_ALBEDO",
    "DEFAULT_BACKGROUND",
]

#: Default surface colour (linear RGB in [0, 1]): a light neutral grey-beige.
DEFAULT_ALBEDO = (0.80, 0.76, 0.72)
#: Default background colour: white-ish, like the viz module's renders.
DEFAULT_BACKGROUND = (1.0, 1.0, 1.0)

# Corners closer than this to the camera plane (in metres of depth) make a face
# unprojectable; such faces are dropped rather than clipped.
_MIN_DEPTH = 1e-6
# Screen-space doubled areas below this (pixels^2) are treated as degenerate.
_MIN_AREA = 1e-12


# --------------------------------------------------------------------------- cameras


def _as_float_tensor(x: Any, name: str, device: torch.device | None = None, dtype: torch.dtype | None = None) -> Tensor:
    t = torch.as_tensor(x, device=device)
    if not t.is_floating_point():
        t = t.to(dtype or torch.get_default_dtype())
    elif dtype is not None:
        t = t.to(dtype)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    return t


@dataclass(frozen=True, eq=False)
class Cameras:
    """A batch of pinhole cameras with square images (OpenGL convention).

    Attributes:
        R: ``(..., 3, 3)`` world-to-camera rotations, ``x_cam = R @ x_world + T``.
        T: ``(..., 3)`` world-to-camera translations, metres.
        fov: vertical field of view in **degrees**, a float or a tensor
            broadcastable to the batch shape ``R.shape[:-2]``; stored as a tensor
            of exactly the batch shape.
        image_size: ``H = W`` in pixels.
        near, far: clip distances along the optical axis, metres.

    The batch shape for :func:`render` is ``(B, V)`` (B meshes x V views);
    ``(V,)`` or ``(1, V)`` is shared by every mesh.
    """

    R: Tensor
    T: Tensor
    fov: Tensor | float = 30.0
    image_size: int = 128
    near: float = 0.01
    far: float = 100.0

    def __post_init__(self) -> None:
        R = _as_float_tensor(self.R, "Cameras.R")
        if R.ndim < 2 or R.shape[-2:] != (3, 3):
            raise ValueError(f"Cameras.R must have shape (..., 3, 3), got {tuple(R.shape)}")
        T = _as_float_tensor(self.T, "Cameras.T", device=R.device, dtype=R.dtype)
        if T.shape != R.shape[:-1]:
            raise ValueError(f"Cameras.T must have shape {tuple(R.shape[:-1])} to match R, got {tuple(T.shape)}")
        fov = _as_float_tensor(self.fov, "Cameras.fov", device=R.device, dtype=R.dtype)
        try:
            fov = torch.broadcast_to(fov, R.shape[:-2])
        except RuntimeError as exc:
            raise ValueError(
                f"Cameras.fov of shape {tuple(fov.shape)} does not broadcast to {tuple(R.shape[:-2])}"
            ) from exc
        if bool(((fov <= 0) | (fov >= 180)).any()):
            raise ValueError("Cameras.fov must lie in (0, 180) degrees")
        size = self.image_size
        if isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= 8192:
            raise ValueError(f"Cameras.image_size must be an int in [1, 8192], got {size!r}")
        if not (math.isfinite(self.near) and math.isfinite(self.far) and 0 < self.near < self.far):
            raise ValueError(f"Cameras need 0 < near < far (finite), got near={self.near}, far={self.far}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "T", T)
        object.__setattr__(self, "fov", fov)

    @property
    def batch_shape(self) -> torch.Size:
        """The cameras' batch shape, ``R.shape[:-2]``."""
        return self.R.shape[:-2]

    @property
    def focal_px(self) -> Tensor:
        """Focal length in pixels, ``(H / 2) / tan(fov / 2)``, of the batch shape."""
        return 0.5 * self.image_size / torch.tan(torch.deg2rad(self.fov) * 0.5)

    @property
    def position(self) -> Tensor:
        """Camera centres in world coordinates, ``-R^T T``, shape ``(..., 3)``."""
        return -(self.R.transpose(-1, -2) @ self.T.unsqueeze(-1)).squeeze(-1)

    def camera_to_world(self) -> Tensor:
        """``(..., 4, 4)`` camera-to-world poses (the matrix pyrender's camera node takes)."""
        pose = torch.zeros(*self.batch_shape, 4, 4, dtype=self.R.dtype, device=self.R.device)
        pose[..., :3, :3] = self.R.transpose(-1, -2)
        pose[..., :3, 3] = self.position
        pose[..., 3, 3] = 1.0
        return pose

    def expand(self, *shape: int) -> "Cameras":
        """Broadcast the batch to ``shape`` (a view, no copy)."""
        shape = tuple(shape[0]) if len(shape) == 1 and isinstance(shape[0], (tuple, list, torch.Size)) else shape
        return replace(
            self,
            R=self.R.expand(*shape, 3, 3),
            T=self.T.expand(*shape, 3),
            fov=self.fov.expand(*shape),
        )

    def reshape(self, *shape: int) -> "Cameras":
        """Reshape the batch to ``shape``."""
        shape = tuple(shape[0]) if len(shape) == 1 and isinstance(shape[0], (tuple, list, torch.Size)) else shape
        return replace(
            self,
            R=self.R.reshape(*shape, 3, 3),
            T=self.T.reshape(*shape, 3),
            fov=self.fov.reshape(*shape),
        )

    def __getitem__(self, index: Any) -> "Cameras":
        """Index the batch dimensions (e.g. ``cams[0]``, ``cams[:, 2:3]``)."""
        if not isinstance(index, tuple):
            index = (index,)
        return replace(self, R=self.R[index], T=self.T[index], fov=self.fov[index])

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "Cameras":
        """Move/cast the tensors."""
        return replace(
            self,
            R=self.R.to(device=device, dtype=dtype),
            T=self.T.to(device=device, dtype=dtype),
            fov=self.fov.to(device=device, dtype=dtype),
        )

    def detach(self) -> "Cameras":
        """The same cameras cut from the autograd graph."""
        return replace(self, R=self.R.detach(), T=self.T.detach(), fov=self.fov.detach())


def look_at(
    eye: Tensor | Sequence[float],
    target: Tensor | Sequence[float],
    up: Tensor | Sequence[float] = (0.0, 1.0, 0.0),
    fov_deg: float | Tensor = 30.0,
    image_size: int = 128,
    near: float = 0.01,
    far: float = 100.0,
) -> Cameras:
    """Cameras at ``eye`` looking at ``target`` (OpenGL: the camera looks down its -z).

    The camera's +z axis points from ``target`` to ``eye``, +x is ``up x z`` (to
    the right on screen) and +y completes the frame (up on screen). If ``up`` is
    (nearly) parallel to the viewing direction, world +z (or +x) is used instead,
    so the result is always a proper rotation. Differentiable with respect to
    ``eye`` and ``target``.

    Args:
        eye: ``(..., 3)`` camera centres, metres.
        target: ``(..., 3)`` points to look at (broadcast against ``eye``).
        up: ``(3,)`` or ``(..., 3)`` world up hint.
        fov_deg: vertical field of view in degrees (float or tensor broadcastable
            to the batch shape).
        image_size: H = W in pixels.
        near, far: clip distances, metres.

    Returns:
        :class:`Cameras` with batch shape ``broadcast(eye, target).shape[:-1]``.
    """
    eye_t = torch.as_tensor(eye)
    ref = eye_t if isinstance(eye, Tensor) else torch.as_tensor(target) if isinstance(target, Tensor) else eye_t
    dtype = ref.dtype if ref.is_floating_point() else torch.get_default_dtype()
    eye_t = _as_float_tensor(eye, "eye", device=ref.device, dtype=dtype)
    tgt = _as_float_tensor(target, "target", device=ref.device, dtype=dtype)
    up_t = _as_float_tensor(up, "up", device=ref.device, dtype=dtype)
    if eye_t.shape[-1:] != (3,) or tgt.shape[-1:] != (3,) or up_t.shape[-1:] != (3,):
        raise ValueError(
            f"eye, target and up must end in a dimension of 3, got {tuple(eye_t.shape)}, "
            f"{tuple(tgt.shape)}, {tuple(up_t.shape)}"
        )
    eye_t, tgt = torch.broadcast_tensors(eye_t, tgt)
    up_t = torch.broadcast_to(up_t, eye_t.shape)
    zc = eye_t - tgt
    dist = torch.linalg.vector_norm(zc, dim=-1, keepdim=True)
    if bool((dist < 1e-12).any()):
        raise ValueError("look_at: eye and target coincide")
    zc = zc / dist
    x = torch.linalg.cross(up_t, zc, dim=-1)
    xn = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    # A vertical view makes up x z vanish; fall back to another world axis.
    alt = torch.where(zc[..., 2:3].abs() < 0.9, torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=ref.device),
                      torch.tensor([1.0, 0.0, 0.0], dtype=dtype, device=ref.device))
    x_alt = torch.linalg.cross(alt.expand_as(zc), zc, dim=-1)
    bad = xn < 1e-6 * torch.linalg.vector_norm(up_t, dim=-1, keepdim=True).clamp_min(1e-30)
    x = torch.where(bad, x_alt, x)
    x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    y = torch.linalg.cross(zc, x, dim=-1)
    R = torch.stack([x, y, zc], dim=-2)  # rows are the camera axes in world coordinates
    T = -(R @ eye_t.unsqueeze(-1)).squeeze(-1)
    return Cameras(R=R, T=T, fov=fov_deg, image_size=image_size, near=near, far=far)


def _cams_for(cams: Cameras, batch: int, dtype: torch.dtype, device: torch.device) -> Cameras:
    """Broadcast cameras of batch shape (), (V,), (1, V) or (B, V) to (B, V)."""
    if not isinstance(cams, Cameras):
        raise ValueError(f"cameras must be a lego.render.Cameras, got {type(cams).__name__}")
    bs = tuple(cams.batch_shape)
    if len(bs) == 0:  # a single camera
        cams = cams.reshape(1, 1)
        bs = (1, 1)
    if len(bs) == 1:
        cams = cams.reshape(1, bs[0])
        bs = (1, bs[0])
    if len(bs) != 2 or bs[0] not in (1, batch) or bs[1] < 1:
        raise ValueError(f"cameras must have batch shape (B, V), (1, V) or (V,) with B = {batch}, got {bs}")
    if bs[0] != batch:
        cams = cams.expand(batch, bs[1])
    if cams.R.dtype != dtype or cams.R.device != device:
        cams = cams.to(device=device, dtype=dtype)
    return cams


def _check_verts(verts: Any) -> Tensor:
    if not isinstance(verts, Tensor):
        raise ValueError(f"verts must be a torch.Tensor of shape (B, N, 3), got {type(verts).__name__}")
    if verts.ndim != 3 or verts.shape[-1] != 3 or verts.shape[1] == 0 or verts.shape[0] == 0:
        raise ValueError(f"verts must have shape (B, N, 3) with B, N >= 1, got {tuple(verts.shape)}")
    if not verts.is_floating_point():
        raise ValueError(f"verts must be floating point, got {verts.dtype}")
    if not bool(torch.isfinite(verts).all()):
        bad = (~torch.isfinite(verts)).any(-1).nonzero()
        b, n = (int(v) for v in bad[0])
        raise ValueError(f"verts contain NaN or infinite values ({bad.shape[0]} vertices, first: mesh {b}, vertex {n})")
    return verts


def _check_faces(faces: Any, n_verts: int, device: torch.device) -> Tensor:
    if not isinstance(faces, Tensor):
        try:
            faces = torch.as_tensor(faces)
        except Exception as exc:
            raise ValueError(f"faces must be an (F, 3) integer tensor ({exc})") from exc
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {tuple(faces.shape)}")
    if faces.is_floating_point() or faces.is_complex() or faces.dtype == torch.bool:
        raise ValueError(f"faces must be integer vertex indices, got dtype {faces.dtype}")
    faces = faces.to(device=device, dtype=torch.long)
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= n_verts:
        raise ValueError(f"faces index vertices outside [0, {n_verts}): range {lo}..{hi}")
    return faces


def project(points: Tensor, cameras: Cameras) -> tuple[Tensor, Tensor]:
    """Project world points into every camera.

    Args:
        points: ``(B, N, 3)`` world positions, metres.
        cameras: batch shape ``(B, V)``, ``(1, V)`` or ``(V,)``.

    Returns:
        ``xy (B, V, N, 2)`` screen positions in pixels (x right, y down, pixel
        centres at ``+0.5``) and ``depth (B, V, N)`` distances along the optical
        axis (``-z_cam``, metres; <= 0 behind the camera, where ``xy`` is
        meaningless). Differentiable in points and cameras.
    """
    points = _check_verts(points)
    cams = _cams_for(cameras, points.shape[0], points.dtype, points.device)
    x, y, depth = _project(points, cams)
    return torch.stack([x, y], dim=-1), depth


def _to_camera(points: Tensor, R: Tensor, T: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """``R @ p (+ T)`` for points ``(B, N, 3)`` and ``R (B, V, 3, 3)``: three ``(B, V, N)`` planes."""
    px, py, pz = (c.unsqueeze(1) for c in points.unbind(-1))  # (B, 1, N)
    out = []
    for i in range(3):
        # Plain multiply-adds on (B, V, N) planes: much faster on CPU than an
        # einsum whose innermost dimension is 3.
        c = R[..., i, 0, None] * px + R[..., i, 1, None] * py + R[..., i, 2, None] * pz
        out.append(c if T is None else c + T[..., i, None])
    return out[0], out[1], out[2]


def _vertex_normals(verts: Tensor, faces: Tensor) -> Tensor:
    """Unit area-weighted vertex normals ``(B, N, 3)``: the same as :func:`lego.mesh.vertex_normals`.

    Computed on coordinate planes with 1-D scatters, several times faster on CPU
    than scattering ``(.., 3)`` rows (this runs on every render).
    """
    bsz, n_verts, _ = verts.shape
    p = list(verts.unbind(-1))  # (B, N) planes
    c0, c1, c2 = (faces[:, k] for k in range(3))
    e1 = [t.index_select(1, c1) - t.index_select(1, c0) for t in p]
    e2 = [t.index_select(1, c2) - t.index_select(1, c0) for t in p]
    cross = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]]
    # Each face adds its doubled-area normal to its three corners.
    idx = (faces.t().unsqueeze(0) + (torch.arange(bsz, device=verts.device) * n_verts).view(-1, 1, 1)).reshape(-1)
    acc = [
        torch.zeros(bsz * n_verts, dtype=verts.dtype, device=verts.device).index_add_(
            0, idx, c.unsqueeze(1).expand(bsz, 3, -1).reshape(-1)
        )
        for c in cross
    ]
    n = torch.stack(acc, -1).reshape(bsz, n_verts, 3)
    return n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-12)


def _project(points: Tensor, cams: Cameras) -> tuple[Tensor, Tensor, Tensor]:
    """Screen x, y (pixels) and depth (metres) of every point in every view, each ``(B, V, N)``."""
    xc, yc, zc = _to_camera(points, cams.R, cams.T)
    depth = -zc
    # Points behind the camera would divide by ~0 (and poison gradients); their
    # faces are dropped by the rasterizer, so any finite stand-in works.
    safe = torch.where(depth > _MIN_DEPTH, depth, torch.ones_like(depth))
    f = cams.focal_px.unsqueeze(-1) / safe
    half = 0.5 * cams.image_size
    return half + f * xc, half - f * yc, depth


# --------------------------------------------------------------------------- light & output


@dataclass(frozen=True, eq=False)
class Light:
    """A directional light plus ambient term (Lambert shading).

    ``shade = albedo * (ambient + diffuse * max(0, n . l)) * color``, clamped to [0, 1].

    Attributes:
        direction: unit-free vector pointing from the surface **toward** the
            light, ``(3,)`` or broadcastable to ``(B, V, 3)`` (per mesh and view).
            In camera space by default (x right, y up, +z toward the viewer), so
            the shading reads the same from every view. May require grad.
        ambient: ambient fraction (float or tensor broadcastable to ``(B, V)``).
        diffuse: diffuse intensity (float or tensor broadcastable to ``(B, V)``).
        color: ``(3,)`` light colour multiplier.
        space: ``"camera"`` (default) or ``"world"`` for ``direction``.
    """

    direction: Tensor | Sequence[float] = (-0.35, 0.45, 1.0)
    ambient: Tensor | float = 0.35
    diffuse: Tensor | float = 0.65
    color: Tensor | Sequence[float] = (1.0, 1.0, 1.0)
    space: str = "camera"

    def __post_init__(self) -> None:
        if self.space not in ("camera", "world"):
            raise ValueError(f"Light.space must be 'camera' or 'world', got {self.space!r}")


class RenderOutput:
    """Everything :func:`render` produces; ``B`` meshes x ``V`` views of ``H x W`` pixels.

    Attributes:
        image: ``(B, V, H, W, 3)`` RGB in [0, 1], shaded and composited over the
            background with the soft coverage.
        mask: ``(B, V, H, W)`` soft coverage in [0, 1] (equals ``hard_mask`` when
            ``soft_edges == 0``); differentiable at silhouettes.
        hard_mask: ``(B, V, H, W)`` bool, pixel centre covered by some face.
        depth: ``(B, V, H, W)`` distance along the optical axis (``-z_cam``,
            metres) at covered pixels, **0 where empty** (as pyrender).
        normals: ``(B, V, H, W, 3)`` unit camera-space normals (interpolated vertex
            normals, flipped on back faces so they face the camera), 0 where empty.
        face_id: ``(B, V, H, W)`` long index into ``faces`` of the visible face,
            -1 where empty.
        bary: ``(B, V, H, W, 3)`` perspective-correct barycentrics of the visible
            face (weights of ``faces[face_id]``'s corners), 0 where empty.

    ``depth``, ``normals`` and ``bary`` are assembled on first access (a
    training step that only needs ``image`` does not pay for them); access them
    before calling ``backward`` if you want gradients through them.
    """

    def __init__(
        self, image: Tensor, mask: Tensor, hard_mask: Tensor, face_id: Tensor, lazy: dict[str, Callable[[], Tensor]]
    ) -> None:
        self.image = image
        self.mask = mask
        self.hard_mask = hard_mask
        self.face_id = face_id
        self._lazy = lazy
        self._done: dict[str, Tensor] = {}

    def _get(self, name: str) -> Tensor:
        if name not in self._done:
            self._done[name] = self._lazy[name]()
        return self._done[name]

    @property
    def depth(self) -> Tensor:
        """``(B, V, H, W)`` optical-axis depth in metres, 0 where empty."""
        return self._get("depth")

    @property
    def normals(self) -> Tensor:
        """``(B, V, H, W, 3)`` unit camera-space normals, 0 where empty."""
        return self._get("normals")

    @property
    def bary(self) -> Tensor:
        """``(B, V, H, W, 3)`` perspective-correct barycentrics, 0 where empty."""
        return self._get("bary")

    def __repr__(self) -> str:
        return f"RenderOutput(image={tuple(self.image.shape)}, dtype={self.image.dtype})"


# --------------------------------------------------------------------------- topology

_ADJ_CACHE: dict[tuple, Tensor] = {}
_ADJ_BY_ID: dict[int, tuple[weakref.ref, int, Tensor]] = {}


def _face_adjacency(faces: Tensor) -> Tensor:
    """``(F, 3)`` long: the face across the edge opposite corner k, -1 on a boundary.

    Non-manifold edges (more than two faces) count as boundary, so they always
    act as silhouettes. Cached on the faces' contents because a training loop
    renders the same topology thousands of times.
    """
    ent = _ADJ_BY_ID.get(id(faces))
    if ent is not None and ent[0]() is faces and ent[1] == faces._version:
        return ent[2]  # the same tensor, unmodified: skip even the content hash
    digest = hashlib.blake2b(faces.cpu().numpy().tobytes(), digest_size=16).digest()
    key = (str(faces.device), tuple(faces.shape), digest)
    hit = _ADJ_CACHE.get(key)
    if hit is not None:
        _ADJ_BY_ID[id(faces)] = (weakref.ref(faces), faces._version, hit)
        return hit
    n_faces = faces.shape[0]
    e = faces[:, [1, 2, 0, 2, 0, 1]].reshape(n_faces, 3, 2)  # edge k joins the two corners other than k
    lo, hi = e.min(-1).values, e.max(-1).values
    k = (lo * (int(faces.max()) + 1) + hi).reshape(-1)
    ks, order = torch.sort(k, stable=True)
    m = ks.numel()
    same_next = torch.zeros(m, dtype=torch.bool, device=faces.device)
    same_next[:-1] = ks[1:] == ks[:-1]
    same_prev = torch.zeros_like(same_next)
    same_prev[1:] = same_next[:-1]
    same_next2 = torch.zeros_like(same_next)
    same_next2[:-2] = ks[2:] == ks[:-2]
    pair = same_next & ~same_prev & ~same_next2  # exactly two faces share this edge
    i = pair.nonzero().squeeze(1)
    a, b = order[i], order[i + 1]
    adj = torch.full((3 * n_faces,), -1, dtype=torch.long, device=faces.device)
    adj[a] = b // 3
    adj[b] = a // 3
    adj = adj.reshape(n_faces, 3)
    if len(_ADJ_CACHE) > 16:
        _ADJ_CACHE.clear()
        _ADJ_BY_ID.clear()
    _ADJ_CACHE[key] = adj
    _ADJ_BY_ID[id(faces)] = (weakref.ref(faces), faces._version, adj)
    return adj


# --------------------------------------------------------------------------- rasterizer
#
# Layout note: per-pixel and per-fragment data are kept as separate 1-D planes
# ("structure of arrays"): torch's CPU kernels are several times slower on
# (n, 3)-shaped tensors, whose innermost dimension is too short to vectorize.


def _expand(counts: Tensor, total: int) -> tuple[Tensor, Tensor]:
    """For ``counts (K,)`` summing to ``total``: (owner (total,), offset within owner (total,)).

    ``owner`` is ``repeat_interleave(arange(K), counts)``, built as a cumulative
    sum of run starts, which is about three times cheaper on CPU.
    """
    start = torch.cumsum(counts, 0) - counts
    marks = torch.zeros(total + 1, dtype=counts.dtype, device=counts.device)
    # Empty runs share their start with the next run, which then counts both.
    marks.scatter_add_(0, start, torch.ones_like(start))
    owner = torch.cumsum(marks[:total], 0) - 1
    offset = torch.arange(total, device=counts.device) - start.index_select(0, owner)
    return owner, offset


def _pixel_coords(pix: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Column and row of flat pixel ids ``m * H * W + j * W + i``."""
    if size & (size - 1) == 0:  # power of two: bit operations, far cheaper than int64 division
        sh = size.bit_length() - 1
        return pix & (size - 1), (pix >> sh) & (size - 1)
    loc = pix % (size * size)
    return loc % size, torch.div(loc, size, rounding_mode="floor")


def _view_of(pix: Tensor, hw: int) -> Tensor:
    """View index ``m`` of flat pixel ids."""
    if hw & (hw - 1) == 0:
        return pix >> (hw.bit_length() - 1)
    return torch.div(pix, hw, rounding_mode="floor")


@dataclass
class _Fragments:
    """Visibility result (no gradients).

    fid: ``(M*H*W,)`` local face id ``f`` of the nearest face, -1 where empty.
    hard: ``(M*H*W,)`` bool, covered.
    pix: ``(P,)`` flat ids of the covered pixels, ascending.
    gf: ``(P,)`` their global face ids ``m * F + f``.
    front: ``(M*F,)`` bool, face is front-facing in its view.
    valid: ``(M*F,)`` bool, face could be rasterized (in front of the camera, non-degenerate).
    """

    fid: Tensor
    hard: Tensor
    pix: Tensor
    gf: Tensor
    front: Tensor
    valid: Tensor


def _sort3(ka: Tensor, kb: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
    return torch.where(cond, kb, ka), torch.where(cond, ka, kb)


#: Hierarchical-z tile sizes (pixels, powers of two) used to cull hidden back faces.
_HIZ_TILES = (8, 32)
#: Below this many back faces one pass over all faces is cheaper than culling.
_HIZ_MIN_BACK = 10_000


@torch.no_grad()
def _visibility(
    sx: Tensor, sy: Tensor, sz: Tensor, faces: Tensor, size: int, near: float, far: float, ox: float, oy: float
) -> _Fragments:
    """Rasterize every face of every view at once and z-buffer the fragments.

    Two passes: front faces first, then the back faces that a conservative
    hierarchical-z test cannot prove hidden behind them. On a closed-ish head
    about half the faces are back-facing and almost all are hidden, so this
    halves the enumeration; the neck opening's inside still renders.

    Args:
        sx, sy, sz: ``(M, N)`` screen x, y (pixels) and depth (metres) of the vertices.
        faces: ``(F, 3)`` long.
        size: H = W.
        near, far: per-fragment depth clip range.
        ox, oy: sample position inside a pixel (0.5, 0.5 = centre).
    """
    m_views = sx.shape[0]
    n_faces = faces.shape[0]
    hw = size * size
    dev = sx.device
    corners = [faces[:, k] for k in range(3)]
    x0, x1, x2 = (sx.index_select(1, c) for c in corners)  # (M, F) each
    y0, y1, y2 = (sy.index_select(1, c) for c in corners)
    z0, z1, z2 = (sz.index_select(1, c) for c in corners)
    area2 = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)  # twice the signed area, y-down screen
    zmin = torch.minimum(torch.minimum(z0, z1), z2)
    zmax = torch.maximum(torch.maximum(z0, z1), z2)
    valid = (zmin > _MIN_DEPTH) & (area2.abs() > _MIN_AREA)
    # Counter-clockwise with y up (OpenGL's front) is clockwise with y down.
    front = area2 < 0
    # Rows whose sample line y = j + oy meets the face's y-range (inclusive at
    # both ends, so a sample exactly on a shared edge is never a hole).
    j0 = torch.ceil(torch.minimum(torch.minimum(y0, y1), y2) - oy).clamp_min(0)
    j1 = torch.floor(torch.maximum(torch.maximum(y0, y1), y2) - oy).clamp_max(size - 1)
    i0 = torch.ceil(torch.minimum(torch.minimum(x0, x1), x2) - ox).clamp_min(0)
    i1 = torch.floor(torch.maximum(torch.maximum(x0, x1), x2) - ox).clamp_max(size - 1)
    keep = valid & (j1 >= j0) & (i1 >= i0) & (zmax >= near) & (zmin <= far)
    planes = [t.reshape(-1) for t in (x0, x1, x2, y0, y1, y2, z0, z1, z2, area2, j0, j1, zmin, zmax)]
    zbuf = torch.zeros(m_views * hw, dtype=torch.int64, device=dev)
    back = (keep & ~front).reshape(-1).nonzero().squeeze(1)
    if back.numel() < _HIZ_MIN_BACK:  # too few to pay for a second pass
        _raster_pass(keep.reshape(-1).nonzero().squeeze(1), planes, zbuf, n_faces, size, near, far, ox, oy)
    else:
        _raster_pass((keep & front).reshape(-1).nonzero().squeeze(1), planes, zbuf, n_faces, size, near, far, ox, oy)
        # 1/depth of the nearest front fragment per pixel (0 where empty), then
        # per tile its minimum: everything in the tile is at least that near.
        wimg = (zbuf >> 32).to(torch.int32).view(torch.float32)
        w_back = (1.0 / zmin.reshape(-1).index_select(0, back)).float()  # nearest possible point of the face
        hidden = torch.zeros(back.numel(), dtype=torch.bool, device=dev)
        todo = torch.ones_like(hidden)
        bi0, bi1 = i0.reshape(-1).index_select(0, back).long(), i1.reshape(-1).index_select(0, back).long()
        bj0, bj1 = j0.reshape(-1).index_select(0, back).long(), j1.reshape(-1).index_select(0, back).long()
        bm = torch.div(back, n_faces, rounding_mode="floor")
        tmin = wimg.reshape(m_views, size, size)
        done = 1
        for tile in _HIZ_TILES:  # powers of two: tile indices are shifts
            if tile >= size or size % tile:
                break
            sh = tile.bit_length() - 1
            nt = size // tile
            # Min-pool from the previous (finer) level.
            k = tile // done
            tmin = tmin.reshape(m_views, nt, k, nt, k).amin(4).amin(2)
            done = tile
            tflat = tmin.reshape(-1)
            ti0, ti1, tj0, tj1 = bi0 >> sh, bi1 >> sh, bj0 >> sh, bj1 >> sh
            # The four corner tiles cover the face's box when it spans <= 2 tiles per axis.
            fits = todo & (ti1 - ti0 <= 1) & (tj1 - tj0 <= 1)
            r0 = bm * (nt * nt) + tj0 * nt
            r1 = r0 + (tj1 - tj0) * nt
            occ = torch.minimum(
                torch.minimum(tflat.index_select(0, r0 + ti0), tflat.index_select(0, r0 + ti1)),
                torch.minimum(tflat.index_select(0, r1 + ti0), tflat.index_select(0, r1 + ti1)),
            )
            # A margin keeps the test conservative against rounding in the fragments' 1/depth.
            hidden |= fits & (w_back * (1.0 + 1e-5) < occ)
            todo &= ~fits
        back = back[~hidden]
        _raster_pass(back, planes, zbuf, n_faces, size, near, far, ox, oy)

    fid = (zbuf & 0xFFFFFFFF) - 1
    hard = zbuf > 0
    pix = hard.nonzero().squeeze(1)
    gf = fid.index_select(0, pix) + _view_of(pix, hw) * n_faces
    return _Fragments(fid, hard, pix, gf, front.reshape(-1), valid.reshape(-1))


def _raster_pass(
    fidx: Tensor,
    planes: list[Tensor],
    zbuf: Tensor,
    n_faces: int,
    size: int,
    near: float,
    far: float,
    ox: float,
    oy: float,
) -> None:
    """Rasterize the faces ``fidx`` (global ids) into ``zbuf`` (amax of packed keys)."""
    if fidx.numel() == 0:
        return
    hw = size * size
    x0, x1, x2, y0, y1, y2, z0, z1, z2, a2, j0f, j1f, zmin, zmax = (t.index_select(0, fidx) for t in planes)
    # Per-fragment clipping is only needed where a face straddles a clip plane.
    straddle = bool(((zmin < near) | (zmax > far)).any())

    # Corners sorted by y (a top, b middle, c bottom) by a 3-element sorting
    # network. A row's span is bounded by the long edge a-c and by a-b above b,
    # b-c below. Every edge is evaluated from its upper endpoint with the same
    # slope expression, so an edge shared by two faces gives bit-identical
    # crossings in both: no cracks between faces.
    xa, xb, xc, ya, yb, yc = x0, x1, x2, y0, y1, y2
    c = yb < ya
    xa, xb = _sort3(xa, xb, c)
    ya, yb = _sort3(ya, yb, c)
    c = yc < yb
    xb, xc = _sort3(xb, xc, c)
    yb, yc = _sort3(yb, yc, c)
    c = yb < ya
    xa, xb = _sort3(xa, xb, c)
    ya, yb = _sort3(ya, yb, c)
    one = torch.ones_like(ya)
    s_ac = (xc - xa) / (yc - ya)  # yc > ya: the face has non-zero area
    dab, dbc = yb - ya, yc - yb
    s_ab = torch.where(dab > 0, (xb - xa) / torch.where(dab > 0, dab, one), 0.0)
    s_bc = torch.where(dbc > 0, (xc - xb) / torch.where(dbc > 0, dbc, one), 0.0)
    # 1/depth is affine in screen space: w(p) = wc + wgx * px + wgy * py.
    w0, w1, w2 = 1.0 / z0, 1.0 / z1, 1.0 / z2
    dw1, dw2 = (w1 - w0) / a2, (w2 - w0) / a2
    wgx = dw1 * (y2 - y0) - dw2 * (y1 - y0)
    wgy = dw2 * (x1 - x0) - dw1 * (x2 - x0)
    wc = w0 - wgx * x0 - wgy * y0
    nrows = (j1f - j0f + 1).long()
    m_f = torch.div(fidx, n_faces, rounding_mode="floor")
    # The key's low bits hold f + 1, so an empty pixel (key 0) decodes to -1.
    f1 = fidx - m_f * n_faces + 1
    base = m_f * hw  # first pixel of the face's view

    # ---- faces -> rows
    k2 = int(nrows.sum())
    rface, roff = _expand(nrows, k2)
    ya, xa, s_ac, yb, xb, s_ab, s_bc, j0r, wc, wgx, wgy = (
        t.index_select(0, rface) for t in (ya, xa, s_ac, yb, xb, s_ab, s_bc, j0f, wc, wgx, wgy)
    )
    jr = j0r + roff.to(ya.dtype)
    ys = jr + oy
    x_long = xa + (ys - ya) * s_ac
    x_short = torch.where(ys < yb, xa + (ys - ya) * s_ab, xb + (ys - yb) * s_bc)
    ci0 = torch.ceil(torch.minimum(x_long, x_short) - ox).clamp_min(0)
    ci1 = torch.floor(torch.maximum(x_long, x_short) - ox).clamp_max(size - 1)
    ncols = (ci1 - ci0 + 1).clamp_min(0).long()
    wrow = wc + wgx * (ci0 + ox) + wgy * ys  # 1/depth at the row's first sample
    prow0 = base.index_select(0, rface) + jr.long() * size + ci0.long()
    f1_r = f1.index_select(0, rface)

    # ---- rows -> pixels
    k3 = int(ncols.sum())
    prow, poff = _expand(ncols, k3)
    pix = prow0.index_select(0, prow) + poff
    wv = torch.addcmul(wrow.index_select(0, prow), wgx.index_select(0, prow), poff.to(wrow.dtype))
    # The float32 bits of a positive float order like the float itself: pack them
    # above the face id so one amax finds both the nearest depth and its face.
    key = (wv.float().view(torch.int32).to(torch.int64) << 32) | f1_r.index_select(0, prow)
    if straddle:
        key = key * ((wv >= 1.0 / far) & (wv <= 1.0 / near))
    zbuf.scatter_reduce_(0, pix, key, reduce="amax", include_self=True)


class _AffineEval(torch.autograd.Function):
    """Per-pixel affine rows from a per-face table.

    ``out[r, p] = T[3r, i_p] * dx_p + T[3r + 1, i_p] * dy_p + T[3r + 2, i_p]``
    for a table ``T (3R, U)``, face rows ``i (P,)`` and pixel offsets ``dx, dy (P,)``.
    The hand-written backward sums the per-pixel gradients straight into the
    table with 1-D scatters and saves nothing but the indices and offsets.
    """

    @staticmethod
    def forward(ctx: Any, tab: Tensor, index: Tensor, dx: Tensor, dy: Tensor) -> Tensor:
        n_rows = tab.shape[0] // 3
        out = torch.empty(n_rows, index.numel(), dtype=tab.dtype, device=tab.device)
        for r in range(n_rows):
            c0, c1, c2 = (tab[3 * r + k].index_select(0, index) for k in range(3))
            torch.addcmul(c2, c0, dx, out=out[r])
            out[r].addcmul_(c1, dy)
        ctx.save_for_backward(index, dx, dy)
        ctx.n_faces = tab.shape[1]
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None, None, None]:
        index, dx, dy = ctx.saved_tensors
        n_rows = grad.shape[0]
        gt = torch.zeros(3 * n_rows, ctx.n_faces, dtype=grad.dtype, device=grad.device)
        for r in range(n_rows):
            g = grad[r]
            gt[3 * r].scatter_add_(0, index, g * dx)
            gt[3 * r + 1].scatter_add_(0, index, g * dy)
            gt[3 * r + 2].scatter_add_(0, index, g)
        return gt, None, None, None


def _affine_rows(tab: Tensor, index: Tensor, dx: Tensor, dy: Tensor) -> Tensor:
    """``(R, P)`` rows ``T[3r] dx + T[3r+1] dy + T[3r+2]`` gathered at ``index`` (no autograd)."""
    n_rows = tab.shape[0] // 3
    out = torch.empty(n_rows, index.numel(), dtype=tab.dtype, device=tab.device)
    for r in range(n_rows):
        c0, c1, c2 = (tab[3 * r + k].index_select(0, index) for k in range(3))
        torch.addcmul(c2, c0, dx, out=out[r])
        out[r].addcmul_(c1, dy)
    return out


def _scatter_row(gt: Tensor, r: int, g: Tensor, index: Tensor, dx: Tensor, dy: Tensor) -> None:
    """Accumulate the gradient ``g (P,)`` of affine row ``r`` into its 3 table rows."""
    gt[3 * r].scatter_add_(0, index, g * dx)
    gt[3 * r + 1].scatter_add_(0, index, g * dy)
    gt[3 * r + 2].scatter_add_(0, index, g)


class _Shade(torch.autograd.Function):
    """Lambert shading of the covered pixels, with a hand-written backward.

    Inputs: ``tab (12, U)`` affine rows of the (unnormalized) camera-space normal
    ``nu`` (3 rows) and of ``diffuse * (nu . l)`` (1 row); ``amb (U,)``; the
    pixels' face rows ``index (P,)`` and offsets ``dx, dy (P,)``; ``rgb (3,)``
    albedo times light colour (constant).

    Outputs: ``color (3, P) = rgb * (amb + relu(nu . l) / |nu|)`` and
    ``normals (3, P) = nu / |nu|``. Writing the backward by hand avoids the
    dozens of full-size temporaries autograd would keep for the same maths.
    """

    @staticmethod
    def forward(ctx: Any, tab: Tensor, amb: Tensor, index: Tensor, dx: Tensor, dy: Tensor, rgb: Tensor):
        ctx.set_materialize_grads(False)
        val = _affine_rows(tab, index, dx, dy)
        nu, nl = val[:3], val[3]
        inv_len = torch.rsqrt((nu * nu).sum(0).clamp_min(1e-30))
        n = nu * inv_len
        shade = amb.index_select(0, index) + nl.clamp_min(0.0) * inv_len
        color = rgb.unsqueeze(1) * shade
        ctx.save_for_backward(index, dx, dy, n, inv_len, nl, rgb)
        ctx.n_faces = tab.shape[1]
        return color, n

    @staticmethod
    def backward(ctx: Any, g_color: Tensor | None, g_n: Tensor | None):
        index, dx, dy, n, inv_len, nl, rgb = ctx.saved_tensors
        gt = torch.zeros(12, ctx.n_faces, dtype=n.dtype, device=n.device)
        g_amb = None
        g_nu = None
        if g_color is not None:
            g_shade = g_color[0] * rgb[0] + g_color[1] * rgb[1] + g_color[2] * rgb[2]
            g_amb = torch.zeros(ctx.n_faces, dtype=n.dtype, device=n.device).index_add_(0, index, g_shade)
            gs = g_shade * inv_len
            _scatter_row(gt, 3, gs * (nl > 0), index, dx, dy)
            # d(relu(nl) / |nu|) / d nu = -relu(nl) nu / |nu|^3
            g_nu = n * (-gs * nl.clamp_min(0.0) * inv_len)
        if g_n is not None:
            # d(nu / |nu|) / d nu = (I - n n^T) / |nu|
            g2 = (g_n - n * (g_n * n).sum(0)) * inv_len
            g_nu = g2 if g_nu is None else g_nu + g2
        if g_nu is not None:
            for c in range(3):
                _scatter_row(gt, c, g_nu[c], index, dx, dy)
        return gt, g_amb, None, None, None, None


class _Interp(torch.autograd.Function):
    """Perspective-correct barycentrics and depth of the covered pixels.

    Input ``tab (9, U)``: affine rows of ``u_k = lambda_k / depth_k``; outputs
    ``bary (3, P) = u / sum(u)`` and ``depth (P,) = 1 / sum(u)``.
    """

    @staticmethod
    def forward(ctx: Any, tab: Tensor, index: Tensor, dx: Tensor, dy: Tensor):
        ctx.set_materialize_grads(False)
        u = _affine_rows(tab, index, dx, dy)
        inv_s = 1.0 / (u[0] + u[1] + u[2])
        bary = u * inv_s
        ctx.save_for_backward(index, dx, dy, bary, inv_s)
        ctx.n_faces = tab.shape[1]
        return bary, inv_s

    @staticmethod
    def backward(ctx: Any, g_bary: Tensor | None, g_depth: Tensor | None):
        index, dx, dy, bary, inv_s = ctx.saved_tensors
        g_u = 0.0
        if g_bary is not None:
            g_u = (g_bary - (g_bary * bary).sum(0)) * inv_s
        if g_depth is not None:
            g_u = g_u - (g_depth * inv_s * inv_s)
        gt = torch.zeros(9, ctx.n_faces, dtype=bary.dtype, device=bary.device)
        if isinstance(g_u, Tensor):
            g_u = g_u.expand(3, -1)
            for k in range(3):
                _scatter_row(gt, k, g_u[k], index, dx, dy)
        return gt, None, None, None


def _seg_dist(px: Tensor, py: Tensor, ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    """Distance from points ``p`` to segments ``a b`` (all coordinates broadcast), differentiable."""
    abx, aby = bx - ax, by - ay
    apx, apy = px - ax, py - ay
    t = ((apx * abx + apy * aby) / (abx * abx + aby * aby).clamp_min(1e-20)).clamp(0.0, 1.0)
    dx, dy = apx - t * abx, apy - t * aby
    # eps under the root: the gradient of |d| at d = 0 would be NaN.
    return torch.sqrt(dx * dx + dy * dy + 1e-12)


def _rgb(value: Any, name: str, dtype: torch.dtype, device: torch.device) -> Tensor:
    c = _as_float_tensor(value, name, device=device, dtype=dtype)
    if c.shape != (3,):
        raise ValueError(f"{name} must be an RGB triple, got shape {tuple(c.shape)}")
    if bool(((c < 0) | (c > 1)).any()):
        raise ValueError(f"{name} must lie in [0, 1], got {c.tolist()}")
    return c


def render(
    verts: Tensor,
    faces: Tensor,
    cameras: Cameras,
    *,
    light: Light | None = None,
    soft_edges: float = 1.0,
    albedo: Tensor | Sequence[float] = DEFAULT_ALBEDO,
    background: Tensor | Sequence[float] = DEFAULT_BACKGROUND,
    sample_offset: tuple[float, float] = (0.5, 0.5),
) -> RenderOutput:
    """Render ``B`` meshes from ``V`` views each, in one batched rasterization.

    Args:
        verts: ``(B, N, 3)`` world positions, metres (float32 or float64; the
            computation follows this dtype and device).
        faces: ``(F, 3)`` integer vertex indices, shared by the batch.
        cameras: batch shape ``(B, V)``, ``(1, V)``, ``(V,)`` or ``()`` (see :class:`Cameras`).
        light: shading (defaults to ``Light()``: key light from the upper left
            in camera space).
        soft_edges: half-width ``w`` of the silhouette antialiasing ramp in
            pixels: coverage is ``clamp(0.5 + d / (2w), 0, 1)`` at signed distance
            ``d`` (pixels, positive inside) from the object/background
            boundary. ``0`` gives the hard mask (no silhouette gradients).
        albedo: ``(3,)`` surface colour, or ``(N, 3)`` / ``(B, N, 3)`` per-vertex
            colours, linear RGB in [0, 1].
        background: ``(3,)`` RGB in [0, 1] (a constant: no gradient).
        sample_offset: where inside a pixel the sample sits, in pixels from its
            top-left corner; ``(0.5, 0.5)`` is the centre (default). (Another value
            reproduces e.g. the first sample of an MSAA rasterizer.)

    Returns:
        :class:`RenderOutput`; ``image``, ``mask``, ``depth``, ``normals`` and
        ``bary`` are differentiable with respect to ``verts``, the cameras and the
        light (``face_id`` and ``hard_mask`` are not).

    Raises:
        ValueError: malformed shapes, NaN/inf vertices, out-of-range faces,
            negative ``soft_edges``, colours outside [0, 1].
    """
    verts = _check_verts(verts)
    bsz, n_verts, _ = verts.shape
    dev, dt = verts.device, verts.dtype
    faces = _check_faces(faces, n_verts, dev)
    cams = _cams_for(cameras, bsz, dt, dev)
    if isinstance(soft_edges, bool) or not (
        isinstance(soft_edges, (int, float)) and math.isfinite(soft_edges) and soft_edges >= 0
    ):
        raise ValueError(f"soft_edges must be a finite number >= 0 (pixels), got {soft_edges!r}")
    light = Light() if light is None else light
    if not isinstance(light, Light):
        raise ValueError(f"light must be a lego.render.Light, got {type(light).__name__}")
    ox, oy = (float(v) for v in sample_offset)
    if not (0.0 <= ox < 1.0 and 0.0 <= oy < 1.0):
        raise ValueError(f"sample_offset must lie in [0, 1) x [0, 1) pixels, got {sample_offset}")
    bg = _rgb(background, "background", dt, dev)
    lcol = _as_float_tensor(light.color, "Light.color", device=dev, dtype=dt)
    if lcol.shape != (3,):
        raise ValueError(f"Light.color must be an RGB triple, got shape {tuple(lcol.shape)}")
    alb = _albedo(albedo, bsz, n_verts, dt, dev)
    n_views = cams.batch_shape[1]
    size = cams.image_size
    hw = size * size
    n_faces = faces.shape[0]
    m_views = bsz * n_views
    total = m_views * hw

    # ---- projection (differentiable) and visibility (not)
    sx, sy, sz = (t.reshape(m_views, n_verts) for t in _project(verts, cams))  # (M, N) planes
    fr = _visibility(sx.detach(), sy.detach(), sz.detach(), faces, size, cams.near, cams.far, ox, oy)
    pix, gf = fr.pix, fr.gf

    # ---- per-face interpolation tables, only for faces that won a pixel
    with torch.no_grad():
        present = torch.zeros(m_views * n_faces, dtype=torch.bool, device=dev)
        present[gf] = True
        ufaces = present.nonzero().squeeze(1)
        n_u = ufaces.numel()
        # Row of each winning face in the per-face tables (-1 for the others).
        urow = torch.full((m_views * n_faces,), -1, dtype=torch.long, device=dev)
        urow[ufaces] = torch.arange(n_u, device=dev)
        inv = urow.index_select(0, gf)
    m_u = torch.div(ufaces, n_faces, rounding_mode="floor")
    f_u = ufaces - m_u * n_faces
    crow = (faces.index_select(0, f_u) + (m_u * n_verts).unsqueeze(1)).t().reshape(-1)  # corner-major (3U,)
    cx, cy, cz = (t.reshape(-1).index_select(0, crow).reshape(3, n_u) for t in (sx, sy, sz))
    x0, y0 = cx[0], cy[0]
    # Per-pixel offsets are taken from the image centre, a constant: no per-pixel
    # anchor gather, and offsets of at most size/2 keep float32 barycentrics to ~1e-6.
    anchor = 0.5 * size
    ex1, ey1 = cx[1] - x0, cy[1] - y0
    ex2, ey2 = cx[2] - x0, cy[2] - y0
    ia2 = 1.0 / (ex1 * ey2 - ey1 * ex2)
    # Screen barycentrics lambda_k = L_k . (p - anchor, 1).
    l1x, l1y = ey2 * ia2, -ex2 * ia2
    l2x, l2y = -ey1 * ia2, ex1 * ia2
    offx, offy = anchor - x0, anchor - y0
    l1c = l1x * offx + l1y * offy
    l2c = l2x * offx + l2y * offy
    lam = torch.stack([
        torch.stack([-(l1x + l2x), -(l1y + l2y), 1.0 - l1c - l2c]),
        torch.stack([l1x, l1y, l1c]),
        torch.stack([l2x, l2y, l2c]),
    ])  # (corner k, coefficient j, U)
    # Perspective correction: u_k = lambda_k / depth_k is affine too, sum_k u_k = 1/depth.
    umat = lam / cz.unsqueeze(1)

    # Camera-space vertex normals, flipped on back faces. n(p) ~ sum_k u_k n_k is
    # affine in p as well (the 1/depth scale drops out when normalizing).
    vn = _vertex_normals(verts, faces)  # (B, N, 3) world, area weighted as lego.mesh.vertex_normals
    ncam = torch.stack([t.reshape(-1) for t in _to_camera(vn, cams.R, None)])  # (3, M*N)
    nk = ncam.index_select(1, crow).reshape(3, 3, n_u)  # (xyz c, corner k, U)
    sign = torch.where(fr.front.index_select(0, ufaces), 1.0, -1.0).to(dt)
    # nmat[c, j] = sign * sum_k n_k[c] * u_k[j]: (xyz c, coefficient j, U)
    nmat = (nk.unsqueeze(2) * umat.unsqueeze(0)).sum(1) * sign

    ldir = _as_light_tensor(light.direction, "Light.direction", dt, dev, (bsz, n_views, 3))
    if light.space == "world":
        ldir = torch.einsum("bvij,bvj->bvi", cams.R, ldir)
    ldir = ldir / torch.linalg.vector_norm(ldir, dim=-1, keepdim=True).clamp_min(1e-12)
    amb = _as_light_tensor(light.ambient, "Light.ambient", dt, dev, (bsz, n_views)).reshape(-1)
    dif = _as_light_tensor(light.diffuse, "Light.diffuse", dt, dev, (bsz, n_views)).reshape(-1)
    l_u = (ldir.reshape(m_views, 3) * dif.unsqueeze(1)).index_select(0, m_u).t()  # (3, U)
    nl = (nmat * l_u.unsqueeze(1)).sum(0)  # diffuse * (n . l), unnormalized: (coefficient, U)
    shade_tab = torch.cat([nmat.reshape(9, n_u), nl], 0)  # rows: n_x, n_y, n_z, diffuse n.l
    geom_tab = umat.reshape(9, n_u)

    # ---- per-pixel evaluation
    pi, pj = _pixel_coords(pix, size)
    dx = pi.to(dt) + (ox - anchor)
    dy = pj.to(dt) + (oy - anchor)
    amb_u = amb.index_select(0, m_u)
    if alb.ndim == 3:  # per-vertex colours: sum_k u_k a_k / sum_k u_k
        shade, normals = _Shade.apply(shade_tab, amb_u, inv, dx, dy, lcol)
        arow = (faces.index_select(0, f_u)
                + (torch.div(m_u, n_views, rounding_mode="floor") * n_verts).unsqueeze(1)).t().reshape(-1)
        ak = alb.reshape(-1, 3).t().index_select(1, arow).reshape(3, 3, n_u)
        atab = (ak.unsqueeze(2) * umat.unsqueeze(0)).sum(1).reshape(9, n_u)
        u = _AffineEval.apply(geom_tab, inv, dx, dy)
        color = shade * _AffineEval.apply(atab, inv, dx, dy) / (u[0] + u[1] + u[2])
        peak = float((amb + dif).max()) * float(lcol.max())
    else:
        color, normals = _Shade.apply(shade_tab, amb_u, inv, dx, dy, alb * lcol)
        peak = float((amb + dif).max()) * float((alb * lcol).max())
    if peak > 1.0 or float(amb.min()) < 0.0 or float(dif.min()) < 0.0:
        color = color.clamp(0.0, 1.0)  # only then can the shading leave [0, 1]

    # ---- images, channel-first planes (3, M*H*W)
    hard = fr.hard
    image = torch.empty(3, total, dtype=dt, device=dev)
    for ch in range(3):
        image[ch].fill_(float(bg[ch]))
    mask = hard.to(dt)
    if soft_edges > 0 and pix.numel() > 0:
        p_band, c_band, q_band, q_cov, q_col = _soft_band(
            cx, cy, urow, fr, color, faces, size, m_views, float(soft_edges), ox, oy
        )
        bgc = bg.unsqueeze(1)
        # Covered band pixels blend toward the background; the others keep their colour.
        color = color.index_copy(1, p_band, c_band * color.index_select(1, p_band) + (1.0 - c_band) * bgc)
        image.index_copy_(1, torch.cat([pix, q_band]), torch.cat([color, q_cov * q_col + (1.0 - q_cov) * bgc], 1))
        mask.index_copy_(0, torch.cat([pix.index_select(0, p_band), q_band]), torch.cat([c_band, q_cov]))
    else:
        image.index_copy_(1, pix, color)

    shp = (bsz, n_views, size, size)

    def channels_last(t: Tensor) -> Tensor:
        # A contiguous copy (about a millisecond for 40 views): callers may .view() it.
        return t.reshape(3, *shp).permute(1, 2, 3, 4, 0).contiguous()

    interp: list[tuple[Tensor, Tensor]] = []

    def geometry() -> tuple[Tensor, Tensor]:
        if not interp:
            interp.append(_Interp.apply(geom_tab, inv, dx, dy))
        return interp[0]

    def depth_img() -> Tensor:
        return torch.zeros(total, dtype=dt, device=dev).index_copy_(0, pix, geometry()[1]).reshape(shp)

    def bary_img() -> Tensor:
        return channels_last(torch.zeros(3, total, dtype=dt, device=dev).index_copy_(1, pix, geometry()[0]))

    def normals_img() -> Tensor:
        return channels_last(torch.zeros(3, total, dtype=dt, device=dev).index_copy_(1, pix, normals))

    return RenderOutput(
        image=channels_last(image),
        mask=mask.reshape(shp),
        hard_mask=hard.reshape(shp),
        face_id=fr.fid.reshape(shp),
        lazy={"depth": depth_img, "bary": bary_img, "normals": normals_img},
    )


def _as_light_tensor(value: Any, name: str, dt: torch.dtype, dev: torch.device, shape: tuple[int, ...]) -> Tensor:
    t = _as_float_tensor(value, name, device=dev, dtype=dt)
    try:
        return torch.broadcast_to(t, shape)
    except RuntimeError as exc:
        raise ValueError(f"{name} of shape {tuple(t.shape)} does not broadcast to {shape}") from exc


def _albedo(albedo: Any, bsz: int, n_verts: int, dt: torch.dtype, dev: torch.device) -> Tensor:
    a = _as_float_tensor(albedo, "albedo", device=dev, dtype=dt)
    if a.shape == (3,):
        pass
    elif a.shape == (n_verts, 3):
        a = a.unsqueeze(0).expand(bsz, n_verts, 3)
    elif a.shape != (bsz, n_verts, 3):
        raise ValueError(f"albedo must have shape (3,), ({n_verts}, 3) or ({bsz}, {n_verts}, 3), got {tuple(a.shape)}")
    if bool(((a < 0) | (a > 1)).any()):
        raise ValueError("albedo must lie in [0, 1]")
    return a


def _dilate(img: Tensor, r: int) -> Tensor:
    """Binary dilation of ``(M, H, W)`` bool images by a (2r+1)^2 square (outside counts as False)."""
    out = img.clone()
    for s in range(1, r + 1):
        out[:, :, s:] |= img[:, :, :-s]
        out[:, :, :-s] |= img[:, :, s:]
    rows = out.clone()
    for s in range(1, r + 1):
        out[:, s:] |= rows[:, :-s]
        out[:, :-s] |= rows[:, s:]
    return out


def _silhouette_edges(g: Tensor, fr: _Fragments, adj: Tensor, n_faces: int) -> Tensor:
    """``(3, C)`` bool: is edge k (opposite corner k) of global face ``g`` a silhouette edge?

    Silhouette edges bound the union of the projected triangles: mesh boundary
    edges, and edges whose neighbour faces the other way (or was dropped).
    """
    m = torch.div(g, n_faces, rounding_mode="floor")
    a = adj.index_select(0, g - m * n_faces).t()  # (3, C) local neighbour ids
    ag = (a.clamp_min(0) + m * n_faces).reshape(-1)
    same = fr.front.index_select(0, ag).reshape(3, -1) == fr.front.index_select(0, g)
    return (a < 0) | ~same | ~fr.valid.index_select(0, ag).reshape(3, -1)


def _edge_dist(px: Tensor, py: Tensor, cx: Tensor, cy: Tensor, rows: Tensor, sil: Tensor) -> Tensor:
    """Distance from ``p (S,)`` to the nearest silhouette edge of face rows ``rows (S,)`` (inf if none)."""
    x = cx.index_select(1, rows)  # (3, S) corners
    y = cy.index_select(1, rows)
    d = torch.stack([
        _seg_dist(px, py, x[(k + 1) % 3], y[(k + 1) % 3], x[(k + 2) % 3], y[(k + 2) % 3]) for k in range(3)
    ])  # edge k joins the two corners other than k
    return torch.where(sil, d, math.inf).amin(0)


def _soft_band(
    cx: Tensor,
    cy: Tensor,
    urow: Tensor,
    fr: _Fragments,
    color: Tensor,
    faces: Tensor,
    size: int,
    m_views: int,
    width: float,
    ox: float,
    oy: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Fractional coverage in a band of ``width`` pixels around the object/background boundary.

    Args:
        cx, cy: ``(3, U)`` screen corners of the faces that won a pixel (differentiable).
        urow: ``(M*F,)`` row of each global face in ``cx, cy`` (-1 if it won no pixel).
        fr: the visibility result.
        color: ``(3, P)`` shaded colours of the covered pixels ``fr.pix``.

    Returns:
        ``(p_band (S,), cov (S,))``: indices into ``fr.pix`` of covered pixels
        in the band and their coverage in [0.5, 1]; ``(q_band (Q,), q_cov (Q,),
        q_col (3, Q))``: background pixels in the band, their coverage in
        (0, 0.5) and the colour they blend toward.
    """
    dev, dt = cx.device, cx.dtype
    n_faces = faces.shape[0]
    r = max(1, math.ceil(width))
    with torch.no_grad():
        adj = _face_adjacency(faces)
        hard = fr.hard.reshape(m_views, size, size)
        near_cov = _dilate(hard, r).reshape(-1)
        near_bg = _dilate(~hard, r).reshape(-1)
        hard = hard.reshape(-1)

        # Covered pixels next to the background: their own face's silhouette edges.
        ps = (hard & near_bg).nonzero().squeeze(1)
        p_band = torch.searchsorted(fr.pix, ps)  # fr.pix is sorted: a pixel's column in color
        gs = fr.gf.index_select(0, p_band)
        sil_s = _silhouette_edges(gs, fr, adj, n_faces)
        si, sj = _pixel_coords(ps, size)

        # Background pixels near the object: silhouette edges of the faces seen
        # at neighbouring pixels.
        q = (near_cov & ~hard).nonzero().squeeze(1)
        qi, qj = _pixel_coords(q, size)
        offs = torch.arange(-r, r + 1, device=dev)
        oj, oi = torch.meshgrid(offs, offs, indexing="ij")
        ring = (oj != 0) | (oi != 0)
        oj, oi = oj[ring], oi[ring]
        nj = qj.unsqueeze(1) + oj
        ni = qi.unsqueeze(1) + oi
        inb = (nj >= 0) & (nj < size) & (ni >= 0) & (ni < size)
        npix = (q - qj * size - qi).unsqueeze(1) + nj.clamp(0, size - 1) * size + ni.clamp(0, size - 1)
        ncov = inb & hard[npix]  # (Q, K) covered neighbours
        cq, ck = ncov.nonzero().unbind(1)
        cp = torch.searchsorted(fr.pix, npix[cq, ck])  # the neighbour's column in fr.pix / color
        cf = fr.gf.index_select(0, cp)
        sil_c = _silhouette_edges(cf, fr, adj, n_faces)

    d_s = _edge_dist(si.to(dt) + ox, sj.to(dt) + oy, cx, cy, urow.index_select(0, gs), sil_s)
    has = torch.isfinite(d_s)
    cov_s = torch.where(has, (0.5 + torch.where(has, d_s, 0.0) / (2 * width)).clamp(max=1.0), 1.0)
    if cq.numel() == 0:
        return p_band, cov_s, q[:0], cov_s[:0], color[:, :0]
    qx = qi.index_select(0, cq).to(dt) + ox
    qy = qj.index_select(0, cq).to(dt) + oy
    d_c = _edge_dist(qx, qy, cx, cy, urow.index_select(0, cf), sil_c)  # (C,)
    dmin = torch.full((q.numel(),), math.inf, dtype=dt, device=dev).scatter_reduce(
        0, cq, d_c, reduce="amin", include_self=True
    )
    with torch.no_grad():
        # The nearest candidate's neighbour pixel lends its colour.
        cand = torch.arange(cq.numel(), device=dev)
        best = torch.full((q.numel(),), -1, dtype=torch.long, device=dev)
        best.scatter_reduce_(0, cq, torch.where(d_c == dmin.index_select(0, cq), cand, -1), reduce="amax")
        kq = ((best >= 0) & (dmin < width)).nonzero().squeeze(1)
        src = cp.index_select(0, best.index_select(0, kq))
    cov_q = (0.5 - dmin.index_select(0, kq) / (2 * width)).clamp(0.0, 0.5)
    return p_band, cov_s, q.index_select(0, kq), cov_q, color.index_select(1, src)


# --------------------------------------------------------------------------- hierarchical rig


@dataclass(frozen=True)
class RigJitter:
    """Random per-call perturbations of the rig (uniform in ``[-a, +a]``).

    Attributes:
        azimuth_deg: camera azimuth jitter about the view's target, degrees.
        elevation_deg: camera elevation jitter, degrees.
        light_deg: light direction jitter (a random tilt of up to this angle), degrees.
        fixed_seed: when set and no generator is passed, every call draws from a
            fresh ``torch.Generator`` seeded with this value, so the (jittered)
            cameras are identical on every call (evaluation mode).

    Each (mesh, view) pair gets its own draw. Without a generator and without
    ``fixed_seed`` the rig renders its canonical, unjittered views.
    """

    azimuth_deg: float = 6.0
    elevation_deg: float = 6.0
    light_deg: float = 15.0
    fixed_seed: int | None = None

    def __post_init__(self) -> None:
        for name in ("azimuth_deg", "elevation_deg", "light_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 90):
                raise ValueError(f"RigJitter.{name} must be in [0, 90] degrees, got {v!r}")


@dataclass(frozen=True, eq=False)
class RigView:
    """One camera of a rig: it looks at the centroid of ``anchor`` vertices.

    Attributes:
        name: e.g. ``"wide_front"``, ``"close_nose"``.
        level: ``"wide"``, ``"medium"`` or ``"close"``.
        anchor: ``(K,)`` long template vertex indices whose centroid *on the
            rendered mesh* is the camera's target.
        distance: camera-to-target distance, metres (fixed from the template, so
            a grown nose looks bigger).
        azimuth: degrees about the world y axis; 0 looks from +z (the front),
            +90 from +x (the subject's left).
        elevation: degrees above the horizontal.
        fov: vertical field of view, degrees.
    """

    name: str
    level: str
    anchor: Tensor
    distance: float
    azimuth: float = 0.0
    elevation: float = 0.0
    fov: float = 30.0


def _view_dir(az_deg: Tensor, el_deg: Tensor) -> Tensor:
    az, el = torch.deg2rad(az_deg), torch.deg2rad(el_deg)
    return torch.stack([torch.sin(az) * torch.cos(el), torch.sin(el), torch.cos(az) * torch.cos(el)], -1)


class HierarchicalRig:
    """Levels x views camera rig (LeGO's hierarchical rendering).

    ``default`` builds 10 views:

    * ``wide``: the whole head (target: centroid of all vertices) from the front
      and both true profiles (azimuth 0, +90 = subject's left, -90 = right): the
      profile silhouettes carry nose, chin and forehead shape.
    * ``medium``: the face region (``regions["face"]``) from the front and
      +-75 degrees: at this distance a strict profile shows mostly cheek and ear,
      75 degrees keeps the far eye and the mouth corner in view.
    * ``close``: left eye, right eye and mouth from the front, the nose from a
      three-quarter view (azimuth +35) so its length and shape read, each aimed at
      the centroid of its region's vertices *on the rendered mesh*, so a
      close-up follows a stylized face whose features moved.

    Distances are fixed once from the template (framing the region's bounding
    sphere), so a feature that grows also grows in its close-up. All views share
    one fov (30 degrees) and one image size.

    Jitter: with a :class:`RigJitter` and a ``torch.Generator`` passed to
    :meth:`cameras` / :meth:`render`, every (mesh, view) pair gets its own
    azimuth/elevation offset about its target and its own light tilt, drawn from
    that generator (the same seed gives the same cameras). Without a generator
    the canonical cameras are used (or, with ``RigJitter(fixed_seed=...)``, one
    fixed jittered set), so evaluation is deterministic.
    """

    LEVELS = ("wide", "medium", "close")

    def __init__(
        self,
        views: Sequence[RigView],
        n_verts: int,
        image_size: int = 128,
        jitter: RigJitter | None = None,
        light: Light | None = None,
        near: float = 0.01,
        far: float = 10.0,
    ) -> None:
        """Build a rig from explicit views.

        Args:
            views: the cameras; anchors must index vertices in ``[0, n_verts)``.
            n_verts: vertex count of the meshes this rig renders.
            image_size: H = W in pixels.
            jitter: per-call randomization, or ``None`` for fixed cameras.
            light: base light (camera space); the rig jitters its direction.
            near, far: clip distances, metres.
        """
        if len(views) == 0:
            raise ValueError("a rig needs at least one view")
        if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 1:
            raise ValueError(f"image_size must be a positive int, got {image_size!r}")
        names = [v.name for v in views]
        if len(set(names)) != len(names):
            raise ValueError(f"view names must be unique, got {names}")
        weights = torch.zeros(len(views), n_verts)
        for i, v in enumerate(views):
            if v.level not in self.LEVELS:
                raise ValueError(f"view {v.name!r}: level must be one of {self.LEVELS}, got {v.level!r}")
            idx = torch.as_tensor(v.anchor)
            if idx.is_floating_point() or idx.ndim != 1 or idx.numel() == 0:
                raise ValueError(f"view {v.name!r}: anchor must be a non-empty 1-D integer index tensor")
            idx = idx.long()
            if int(idx.min()) < 0 or int(idx.max()) >= n_verts:
                raise ValueError(
                    f"view {v.name!r}: anchor indices out of range [0, {n_verts}): {int(idx.min())}..{int(idx.max())}"
                )
            if not (math.isfinite(v.distance) and v.distance > 0):
                raise ValueError(f"view {v.name!r}: distance must be positive, got {v.distance}")
            if not 0 < v.fov < 180:
                raise ValueError(f"view {v.name!r}: fov must be in (0, 180) degrees, got {v.fov}")
            # A dense (V, N) averaging matrix: all targets in one matmul per batch.
            weights[i, idx] = 1.0
            weights[i] /= weights[i].sum()
        if jitter is not None and not isinstance(jitter, RigJitter):
            raise ValueError(f"jitter must be a RigJitter or None, got {type(jitter).__name__}")
        self.views = list(views)
        self.n_verts = int(n_verts)
        self.image_size = image_size
        self.jitter = jitter
        self.light = Light() if light is None else light
        self.near, self.far = near, far
        self._weights = weights
        self._az = torch.tensor([v.azimuth for v in views], dtype=torch.float64)
        self._el = torch.tensor([v.elevation for v in views], dtype=torch.float64)
        self._dist = torch.tensor([v.distance for v in views], dtype=torch.float64)
        self._fov = torch.tensor([v.fov for v in views], dtype=torch.float64)

    # ---- constructors

    @staticmethod
    def _regions(model: Any, names: Sequence[str]) -> dict[str, Tensor]:
        regions = getattr(model, "regions", None)
        if not isinstance(regions, dict):
            raise ValueError("model has no `regions` dict of template vertex indices")
        out = {}
        n = int(model.v_template.shape[0])
        for name in names:
            if name not in regions:
                raise ValueError(f"model.regions has no {name!r} region (has: {sorted(regions)})")
            idx = torch.as_tensor(regions[name]).long().reshape(-1)
            if idx.numel() == 0 or int(idx.min()) < 0 or int(idx.max()) >= n:
                raise ValueError(f"region {name!r} is empty or indexes outside [0, {n})")
            out[name] = idx
        return out

    @classmethod
    def default(
        cls,
        model: Any,
        image_size: int = 128,
        jitter: RigJitter | None = RigJitter(),
        fov_deg: float = 30.0,
    ) -> "HierarchicalRig":
        """The 3 wide + 3 medium + 4 close views for ``model`` (a MorphableModel).

        Uses ``model.v_template`` (to fix the distances) and ``model.regions``
        ``face``, ``left_eye``, ``right_eye``, ``nose``, ``mouth`` (the anchors).
        """
        reg = cls._regions(model, ("face", "left_eye", "right_eye", "nose", "mouth"))
        tv = torch.as_tensor(model.v_template).detach().double().cpu()
        n = tv.shape[0]
        s = math.sin(math.radians(fov_deg) / 2)

        def frame(idx: Tensor, margin: float) -> float:
            pts = tv[idx]
            radius = float((pts - pts.mean(0)).norm(dim=1).max())
            # Distance at which the region's bounding sphere spans the view, times `margin`.
            return margin * radius / s

        everything = torch.arange(n)
        views = [
            RigView("wide_front", "wide", everything, frame(everything, 1.05), 0.0, 0.0, fov_deg),
            RigView("wide_left", "wide", everything, frame(everything, 1.05), 90.0, 0.0, fov_deg),
            RigView("wide_right", "wide", everything, frame(everything, 1.05), -90.0, 0.0, fov_deg),
            RigView("medium_front", "medium", reg["face"], frame(reg["face"], 0.95), 0.0, 0.0, fov_deg),
            RigView("medium_left", "medium", reg["face"], frame(reg["face"], 0.95), 75.0, 0.0, fov_deg),
            RigView("medium_right", "medium", reg["face"], frame(reg["face"], 0.95), -75.0, 0.0, fov_deg),
            RigView("close_left_eye", "close", reg["left_eye"], frame(reg["left_eye"], 1.6), 0.0, 0.0, fov_deg),
            RigView("close_right_eye", "close", reg["right_eye"], frame(reg["right_eye"], 1.6), 0.0, 0.0, fov_deg),
            RigView("close_nose", "close", reg["nose"], frame(reg["nose"], 1.5), 35.0, 0.0, fov_deg),
            RigView("close_mouth", "close", reg["mouth"], frame(reg["mouth"], 1.4), 0.0, 0.0, fov_deg),
        ]
        return cls(views, n, image_size=image_size, jitter=jitter)

    @classmethod
    def single_view(
        cls, model: Any, image_size: int = 128, jitter: RigJitter | None = RigJitter(), fov_deg: float = 30.0
    ) -> "HierarchicalRig":
        """One canonical frontal view of the whole head (the paper's "w/o hierarchical rendering").

        The same camera as ``default``'s ``wide_front``; the jitter default is the
        same so that the ablation changes only the hierarchy.
        """
        tv = torch.as_tensor(model.v_template).detach().double().cpu()
        n = tv.shape[0]
        everything = torch.arange(n)
        radius = float((tv - tv.mean(0)).norm(dim=1).max())
        dist = 1.05 * radius / math.sin(math.radians(fov_deg) / 2)
        return cls([RigView("wide_front", "wide", everything, dist, 0.0, 0.0, fov_deg)], n,
                   image_size=image_size, jitter=jitter)

    # ---- queries

    @property
    def view_names(self) -> list[str]:
        """Names of the views, in render order."""
        return [v.name for v in self.views]

    @property
    def n_views(self) -> int:
        """Number of views V."""
        return len(self.views)

    def _draws(self, bsz: int, generator: torch.Generator | None,
               shared: bool = False) -> tuple[Tensor, Tensor, Tensor] | None:
        """Uniform [-1, 1] draws (azimuth, elevation, light (B, V, 3)) or None for canonical views.

        ``shared``: one draw for the whole batch, so every mesh is seen from the same cameras.
        """
        j = self.jitter
        if j is None:
            return None
        if generator is None:
            if j.fixed_seed is None:
                return None
            generator = torch.Generator().manual_seed(int(j.fixed_seed))
        u = torch.rand(1 if shared else bsz, self.n_views, 5, generator=generator, dtype=torch.float64,
                       device=generator.device) * 2 - 1
        u = u.expand(bsz, -1, -1)
        return u[..., 0], u[..., 1], u[..., 2:]

    def _check(self, verts: Tensor) -> Tensor:
        verts = _check_verts(verts)
        if verts.shape[1] != self.n_verts:
            raise ValueError(f"this rig's anchors index {self.n_verts} vertices; verts have {verts.shape[1]}")
        return verts

    def cameras(self, verts: Tensor, generator: torch.Generator | None = None, *,
                shared_jitter: bool = False) -> Cameras:
        """The rig's cameras for each mesh: batch shape ``(B, V)``.

        Args:
            verts: ``(B, N, 3)`` the meshes to be rendered (targets are anchor
                centroids on them; differentiable).
            generator: source of the jitter; ``None`` gives the canonical views
                (or the ``fixed_seed`` ones).
            shared_jitter: draw one jitter for the whole batch (every mesh from the
                same cameras and light) instead of one per mesh.
        """
        verts = self._check(verts)
        cams, _ = self._cameras_and_light(verts, generator, shared_jitter)
        return cams

    def _cameras_and_light(self, verts: Tensor, generator: torch.Generator | None,
                           shared_jitter: bool = False) -> tuple[Cameras, Light]:
        bsz = verts.shape[0]
        dev, dt = verts.device, verts.dtype
        targets = torch.einsum("vn,bnd->bvd", self._weights.to(device=dev, dtype=dt), verts)  # (B, V, 3)
        az = self._az.expand(bsz, -1).clone()
        el = self._el.expand(bsz, -1).clone()
        ldir = _as_float_tensor(self.light.direction, "Light.direction", dtype=torch.float64)
        ldir = (ldir / ldir.norm()).expand(bsz, self.n_views, 3)
        draws = self._draws(bsz, generator, shared_jitter)
        if draws is not None:
            ua, ue, ul = (d.cpu() for d in draws)
            az = az + ua * self.jitter.azimuth_deg
            el = el + ue * self.jitter.elevation_deg
            ldir = _tilt(ldir, ul, self.jitter.light_deg)
        direction = _view_dir(az, el).to(device=dev, dtype=dt)
        eye = targets + self._dist.to(device=dev, dtype=dt)[None, :, None] * direction
        cams = look_at(eye, targets, fov_deg=self._fov.to(device=dev, dtype=dt).expand(bsz, -1),
                       image_size=self.image_size, near=self.near, far=self.far)
        light = replace(self.light, direction=ldir.to(device=dev, dtype=dt))
        return cams, light

    def render_full(
        self, verts: Tensor, faces: Tensor, generator: torch.Generator | None = None, *,
        shared_jitter: bool = False, **render_kwargs: Any
    ) -> RenderOutput:
        """All ``B x V`` renders in one batched rasterization, as a :class:`RenderOutput`.

        ``shared_jitter``: one jitter draw for every mesh of the batch (what losses that
        compare renders of different meshes need); by default each mesh draws its own.
        ``render_kwargs`` go to :func:`render` (``soft_edges``, ``albedo``, ``background``).
        """
        verts = self._check(verts)
        cams, light = self._cameras_and_light(verts, generator, shared_jitter)
        return render(verts, faces, cams, light=light, **render_kwargs)

    def render(
        self, verts: Tensor, faces: Tensor, generator: torch.Generator | None = None, *,
        shared_jitter: bool = False, **render_kwargs: Any
    ) -> Tensor:
        """Images ``(B, V, H, W, 3)`` in [0, 1] of every mesh from every view (one rasterization).

        ``shared_jitter``: see :meth:`render_full`.
        """
        return self.render_full(verts, faces, generator, shared_jitter=shared_jitter, **render_kwargs).image

    @property
    def levels(self) -> list[str]:
        """Level (``"wide"``, ``"medium"``, ``"close"``) of each view, in render order."""
        return [v.level for v in self.views]

    def __repr__(self) -> str:
        return f"HierarchicalRig({self.n_views} views: {', '.join(self.view_names)}; {self.image_size}px)"


def _tilt(d: Tensor, u: Tensor, max_deg: float) -> Tensor:
    """Rotate unit vectors ``d (..., 3)`` by up to ``max_deg`` degrees in a random direction.

    ``u (..., 3)`` are uniform [-1, 1] draws: ``u[..., 0]`` picks the direction
    of the tilt around ``d``, ``|u[..., 2]|`` its angle as a fraction of ``max_deg``.
    """
    if max_deg == 0:
        return d
    y = torch.tensor([0.0, 1.0, 0.0], dtype=d.dtype)
    x = torch.tensor([1.0, 0.0, 0.0], dtype=d.dtype)
    ref = torch.where(d[..., 1:2].abs() < 0.9, y, x)  # any axis not parallel to d
    a = torch.linalg.cross(d, ref, dim=-1)
    a = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b = torch.linalg.cross(d, a, dim=-1)
    phi = math.pi * u[..., 0:1]
    axis = torch.cos(phi) * a + torch.sin(phi) * b
    ang = math.radians(max_deg) * u[..., 2:3].abs()
    # Rodrigues with axis perpendicular to d: d cos + (axis x d) sin.
    return d * torch.cos(ang) + torch.linalg.cross(axis, d, dim=-1) * torch.sin(ang)
