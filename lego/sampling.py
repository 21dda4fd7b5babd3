"""Where on a template surface a loss or network looks: barycentric surface samples.

A :class:`SurfaceSamples` is a list of points fixed *on the surface* as
``(face_id, bary)`` rather than as positions, so the same samples follow the
mesh through any deformation: :meth:`SurfaceSamples.evaluate` turns them into
positions on whatever vertex positions it is given (differentiably).

Samplers:

* :func:`sims` — Surface-Intensive Mesh Sampling (LeGO): ``4 * N`` points
  drawn area-uniformly, so large, sparsely tessellated regions are not
  under-represented the way they are by the vertices alone;
* :func:`vertex_samples` — exactly the mesh vertices;
* :func:`hybrid` — all vertices plus ``0.1 * N`` area-uniform points.

How evenly a sampler covers the surface: :func:`equal_area_bands` cuts the
faces, in their stored order, into bands of equal total area, and
:func:`band_fractions` counts the samples per band (notebook 01, section 3).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import torch

from lego.mesh import _to_numpy, face_areas, validate_mesh
from lego.remesh import vertex_face_barycentrics

__all__ = ["SurfaceSamples", "sims", "vertex_samples", "hybrid", "make_sampler", "SAMPLERS", "equal_area_bands",
           "band_fractions"]

GeneratorLike = torch.Generator | int | None
ArrayLike = np.ndarray | torch.Tensor


@dataclass(frozen=True, eq=False)  # eq=False: tensor fields have no boolean ==
class SurfaceSamples:
    """Points on a mesh surface as barycentric coordinates on faces.

    Attributes:
        face_id: ``(P,)`` int64 face index per sample.
        bary: ``(P, 3)`` float32 weights of the face's corners (``>= 0``, sum 1),
            in the order of ``faces[face_id]``.
        kind: the sampler that made them ("sims", "vertex", "hybrid", ...).
    """

    face_id: torch.Tensor
    bary: torch.Tensor
    kind: str = "custom"
    # Kept on the host so evaluate() can range-check without a device sync.
    max_face_id: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        face_id = torch.as_tensor(self.face_id)
        bary = torch.as_tensor(self.bary)
        if face_id.ndim != 1:
            raise ValueError(f"face_id must have shape (P,), got {tuple(face_id.shape)}")
        if face_id.is_floating_point() or face_id.is_complex() or face_id.dtype == torch.bool:
            raise ValueError(f"face_id must be integer, got {face_id.dtype}")
        if bary.ndim != 2 or bary.shape[1] != 3 or bary.shape[0] != face_id.shape[0]:
            raise ValueError(
                f"bary must have shape ({face_id.shape[0]}, 3) to match face_id, got {tuple(bary.shape)}"
            )
        object.__setattr__(self, "face_id", face_id.long())
        object.__setattr__(self, "bary", bary.float())
        max_id = int(face_id.max()) if face_id.numel() else -1
        if face_id.numel() and int(face_id.min()) < 0:
            raise ValueError("face_id contains negative face indices")
        object.__setattr__(self, "max_face_id", max_id)

    def __len__(self) -> int:
        return int(self.face_id.shape[0])

    @property
    def device(self) -> torch.device:
        return self.face_id.device

    def to(self, device: torch.device | str) -> SurfaceSamples:
        """A copy with both tensors on ``device``."""
        return replace(self, face_id=self.face_id.to(device), bary=self.bary.to(device))

    def evaluate(self, verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
        """Positions of the samples on the mesh ``(verts, faces)``.

        Args:
            verts: ``(N, 3)`` or ``(B, N, 3)`` float positions (gradients flow to them).
            faces: ``(F, 3)`` long indices; the samples' face ids must be ``< F``.

        Returns:
            ``(P, 3)`` or ``(B, P, 3)`` positions, in ``verts``' dtype and device.
        """
        verts = torch.as_tensor(verts)
        faces = torch.as_tensor(faces, device=verts.device).long()
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
        if self.max_face_id >= faces.shape[0]:
            raise ValueError(
                f"samples reference face {self.max_face_id} but the mesh has only "
                f"{faces.shape[0]} faces (samples made on a different mesh?)"
            )
        corners = faces[self.face_id.to(verts.device)]  # (P, 3)
        tri = verts[..., corners, :]  # (..., P, 3, 3)
        bary = self.bary.to(device=verts.device, dtype=verts.dtype)
        return torch.einsum("...pkd,pk->...pd", tri, bary)


def _generator(generator: GeneratorLike) -> torch.Generator | None:
    if generator is None or isinstance(generator, torch.Generator):
        return generator
    if isinstance(generator, (int, np.integer)) and not isinstance(generator, bool):
        return torch.Generator().manual_seed(int(generator))
    raise TypeError(f"generator must be a torch.Generator, an int seed or None, got {type(generator)}")


def _inputs(verts: ArrayLike, faces: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
    validate_mesh(verts, faces, name="sampling mesh", require_faces=True)
    verts = torch.as_tensor(verts)
    faces = torch.as_tensor(faces, device=verts.device).long()
    return verts, faces


def _area_uniform(
    verts: torch.Tensor, faces: torch.Tensor, n: int, gen: torch.Generator | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` faces drawn proportionally to area and uniform barycentrics on them."""
    # Sample where the generator lives (CPU unless a CUDA generator is given).
    device = gen.device if gen is not None else torch.device("cpu")
    areas = face_areas(verts.detach().to(device=device, dtype=torch.float64), faces.to(device))
    if not torch.isfinite(areas).all() or float(areas.sum()) <= 0:
        raise ValueError("cannot sample the surface: total face area is zero")
    face_id = torch.multinomial(areas, n, replacement=True, generator=gen)
    r = torch.rand(n, 2, generator=gen, device=device, dtype=torch.float64)
    # sqrt(r1) makes the density uniform over the triangle, not clustered at corner 0.
    s = r[:, 0].sqrt()
    bary = torch.stack([1.0 - s, s * (1.0 - r[:, 1]), s * r[:, 1]], dim=1)
    return face_id.to(verts.device), bary.float().to(verts.device)


def sims(
    verts: ArrayLike,
    faces: ArrayLike,
    n_points: int | None = None,
    *,
    generator: GeneratorLike = None,
) -> SurfaceSamples:
    """Surface-Intensive Mesh Sampling: area-uniform random points on the surface.

    Args:
        verts: ``(N, 3)`` positions (numpy or torch).
        faces: ``(F, 3)`` indices.
        n_points: number of samples; default ``4 * N``.
        generator: torch generator, int seed, or ``None`` for torch's global RNG.

    Returns:
        :class:`SurfaceSamples` of kind ``"sims"`` on ``verts``' device.
    """
    verts, faces = _inputs(verts, faces)
    n = 4 * verts.shape[0] if n_points is None else int(n_points)
    if n <= 0:
        raise ValueError(f"n_points must be positive, got {n}")
    face_id, bary = _area_uniform(verts, faces, n, _generator(generator))
    return SurfaceSamples(face_id, bary, "sims")


def vertex_samples(
    verts: ArrayLike, faces: ArrayLike, *, generator: GeneratorLike = None
) -> SurfaceSamples:
    """Every vertex as a sample (one-hot barycentric on one incident face).

    ``evaluate`` on the same mesh returns exactly ``verts``; ``generator`` is
    accepted only so all samplers share one signature.

    Raises:
        ValueError: some vertex is used by no face.
    """
    verts, faces = _inputs(verts, faces)
    face_id, bary = vertex_face_barycentrics(faces.cpu().numpy(), verts.shape[0])
    return SurfaceSamples(
        torch.from_numpy(face_id).to(verts.device),
        torch.from_numpy(bary).float().to(verts.device),
        "vertex",
    )


def hybrid(
    verts: ArrayLike,
    faces: ArrayLike,
    n_face_points: int | None = None,
    generator: GeneratorLike = None,
) -> SurfaceSamples:
    """All vertices, then ``n_face_points`` area-uniform points.

    Args:
        n_face_points: extra surface points; default ``round(0.1 * N)``, so
            about ``1.1 * N`` samples in total. 0 gives just the vertices.

    Returns:
        :class:`SurfaceSamples` of kind ``"hybrid"``; the first ``N`` samples
        are the vertices in order.
    """
    verts, faces = _inputs(verts, faces)
    n = round(0.1 * verts.shape[0]) if n_face_points is None else int(n_face_points)
    if n < 0:
        raise ValueError(f"n_face_points must be >= 0, got {n}")
    vs = vertex_samples(verts, faces)
    if n == 0:
        return replace(vs, kind="hybrid")
    face_id, bary = _area_uniform(verts, faces, n, _generator(generator))
    return SurfaceSamples(torch.cat([vs.face_id, face_id]), torch.cat([vs.bary, bary]), "hybrid")


#: Samplers by name; each is called as ``sampler(verts, faces, generator=...)``.
SAMPLERS: dict[str, Callable[..., SurfaceSamples]] = {
    "sims": sims,
    "hybrid": hybrid,
    "vertex": vertex_samples,
}


def make_sampler(name: str) -> Callable[..., SurfaceSamples]:
    """The sampler called ``name`` ("sims", "hybrid" or "vertex")."""
    try:
        return SAMPLERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown sampler {name!r}; choose one of {', '.join(SAMPLERS)}") from None


def sample_point_cloud(
    verts: ArrayLike, faces: ArrayLike, n: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` area-uniform random points on the surface, deterministic in ``seed``.

    Returns:
        ``(points (n, 3), face_id (n,) int64, bary (n, 3))``; ``points`` and
        ``bary`` in the float dtype of ``verts`` (float32 for integer input).
    """
    v = np.asarray(_to_numpy(verts))
    validate_mesh(v, faces, name="sample_point_cloud input", require_surface=True)
    dtype = v.dtype if np.issubdtype(v.dtype, np.floating) else np.float32
    v = v.astype(np.float64)
    f = np.asarray(_to_numpy(faces), dtype=np.int64)
    samples = sims(v, f, n, generator=seed)
    face_id = samples.face_id.cpu().numpy()
    # SurfaceSamples keeps float32 weights; renormalise in float64 so the points
    # lie on their triangles' planes to float64 precision, not float32's.
    bary = samples.bary.cpu().numpy().astype(np.float64)
    bary /= bary.sum(axis=1, keepdims=True)
    points = np.einsum("pk,pkd->pd", bary, v[f[face_id]])
    return points.astype(dtype), face_id, bary.astype(dtype)


def equal_area_bands(verts: ArrayLike, faces: ArrayLike, n_bands: int = 8) -> np.ndarray:
    """``(F,)`` int64 band index of every face: consecutive faces, ``n_bands`` bands of equal total area.

    Bands follow the faces' stored order. On the tiny head the face grid runs from
    the crown to the neck, so the bands are horizontal slices of the head, each with
    ``1 / n_bands`` of the area: an area-uniform sampler puts about that fraction of
    its points in each (notebook 01).
    """
    if isinstance(n_bands, bool) or not isinstance(n_bands, (int, np.integer)) or n_bands < 1:
        raise ValueError(f"n_bands must be a positive int, got {n_bands!r}")
    v, f = _inputs(verts, faces)
    areas = face_areas(v.detach().cpu().double(), f.cpu()).numpy()
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("cannot cut the surface into bands: total face area is zero")
    # A face belongs to the band its cumulative area ends in; the last face is clipped into the last band.
    return np.minimum((np.cumsum(areas) / total * n_bands).astype(np.int64), n_bands - 1)


def band_fractions(samples: SurfaceSamples, bands: np.ndarray) -> np.ndarray:
    """``(n_bands,)`` fraction of ``samples`` in each band of :func:`equal_area_bands` (sums to 1)."""
    bands = np.asarray(bands)
    if bands.ndim != 1 or len(bands) == 0 or not np.issubdtype(bands.dtype, np.integer) or bands.min() < 0:
        raise ValueError("bands must be a (F,) array of non-negative band indices (see equal_area_bands)")
    face_id = samples.face_id.cpu().numpy()
    if len(face_id) == 0:
        raise ValueError("no samples to count")
    if face_id.max() >= len(bands):
        raise ValueError(f"samples refer to face {face_id.max()}, but bands cover {len(bands)} faces")
    return np.bincount(bands[face_id], minlength=int(bands.max()) + 1) / len(face_id)
