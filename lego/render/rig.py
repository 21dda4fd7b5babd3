"""The hierarchical camera rig (LeGO's hierarchical rendering): levels x views anchored on the mesh.

``HierarchicalRig.default`` places wide, medium and close-up cameras whose
targets are centroids of template regions *on the rendered mesh*, with
optional per-call jitter (:class:`RigJitter`), and renders every mesh from
every view in one batched :func:`lego.render.render` call. The rig keeps the
:class:`~lego.render.MeshTopology` of the faces it renders, so the soft
silhouettes' face adjacency is computed once per face list.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import torch
from torch import Tensor

from lego.morphable import MorphableModel

from .cameras import Cameras, _as_float_tensor, _check_verts, look_at
from .pipeline import RenderOutput, render
from .shade import Light
from .silhouette import MeshTopology

__all__ = ["HierarchicalRig", "RigJitter", "RigView"]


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
        # Built from the first faces rendered and rebuilt only if they change.
        self._topology: MeshTopology | None = None

    # ---- constructors

    @staticmethod
    def _regions(model: MorphableModel, names: Sequence[str]) -> dict[str, Tensor]:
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
        model: MorphableModel,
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
        cls, model: MorphableModel, image_size: int = 128, jitter: RigJitter | None = RigJitter(), fov_deg: float = 30.0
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
        ``render_kwargs`` go to :func:`render` (``soft_edges``, ``albedo``, ``background``, ...);
        ``topology`` defaults to the rig's own (:meth:`topology`).
        """
        verts = self._check(verts)
        cams, light = self._cameras_and_light(verts, generator, shared_jitter)
        if render_kwargs.get("topology") is None:
            render_kwargs["topology"] = self.topology(faces)
        return render(verts, faces, cams, light=light, **render_kwargs)

    def render(
        self, verts: Tensor, faces: Tensor, generator: torch.Generator | None = None, *,
        shared_jitter: bool = False, **render_kwargs: Any
    ) -> Tensor:
        """Images ``(B, V, H, W, 3)`` in [0, 1] of every mesh from every view (one rasterization).

        ``shared_jitter``: see :meth:`render_full`.
        """
        return self.render_full(verts, faces, generator, shared_jitter=shared_jitter, **render_kwargs).image

    def topology(self, faces: Tensor) -> MeshTopology:
        """The :class:`MeshTopology` of ``faces`` this rig keeps: built on first use, rebuilt if the faces change."""
        topo = self._topology
        if topo is None or not topo.matches(faces):
            topo = self._topology = MeshTopology(faces)
        return topo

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
