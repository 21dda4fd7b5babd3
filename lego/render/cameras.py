"""Cameras: the pinhole camera batch, ``look_at``, projection, and the input checks they share.

Owns the conventions every other module of :mod:`lego.render` follows:

* World: metres, y up; the tiny head looks toward +z.
* Camera (OpenGL): x right, y up, the camera looks down its **-z** axis;
  ``x_cam = R @ x_world + T``. ``depth`` is the distance along the optical axis,
  ``-z_cam`` (positive in front; the same quantity pyrender returns), not the
  Euclidean ray length.
* Screen: pixels, x to the right, **y downward** (image row 0 is the top row);
  pixel ``(row j, column i)`` is sampled at its centre ``(x, y) = (i + 0.5, j + 0.5)``.
  Images are square, ``H = W = image_size``; ``fov`` is the vertical (= horizontal)
  field of view in **degrees**.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import torch
from torch import Tensor

__all__ = ["Cameras", "look_at", "project"]

# Corners closer than this to the camera plane (in metres of depth) make a face
# unprojectable; such faces are dropped rather than clipped.
_MIN_DEPTH = 1e-6


def _as_float_tensor(x: Any, name: str, device: torch.device | None = None, dtype: torch.dtype | None = None) -> Tensor:
    """``x`` as a finite floating-point tensor (``dtype`` if given); ``name`` is for the error message."""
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
    """``verts`` if it is a finite float ``(B, N, 3)`` tensor, ``B, N >= 1``; else a ValueError saying why."""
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

