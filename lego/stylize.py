"""The main job: a face in any topology, stylized by a D_T, in the topology you want.

    from lego.stylize import Stylizer
    s = Stylizer.default()                       # the ICT head's model, D_S, MAGE (head="tiny": the procedural one)
    out = s.stylize(mesh, "goblin")              # the template topology (the paper's output)
    out = s.stylize(mesh, "goblin", topology="input")      # the input's own vertices and faces
    out = s.stylize(mesh, "goblin", topology=loop2_mesh)   # a desired topology on the template surface
    dt = blend([s.style("goblin"), s.style("elf")], [0.5, 0.5])   # a new style between two

The face goes through MAGE to a latent ``z`` (:mod:`lego.mage`), polished on
the face by :func:`lego.mage.refine_latent` (``refine_steps``, beyond the
paper: five times closer to the true face, measured), then D_T deforms the
chosen topology with it:

* ``"template"``: D_T at the template's vertices;
* a :class:`~lego.mesh.Mesh` lying on the template surface (a remesh of the
  template, a user's desired template): D_T at its vertices, its faces kept
  (the paper's *desired topology*);
* ``"input"``: the input's own vertices, each moved by the style's
  displacement ``D_T - D_S`` at its closest point on the reconstruction
  ``D_S(template; z)``. This is what the paper lists as a limitation. A point
  cloud comes back as a point cloud, with its points moved.

``expression`` replaces the expression MAGE read with the model's ``psi``
(``z_e = M_exp(psi)``), which is how a stylized face is animated.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lego.assets import (
    DEFAULT_HEAD,
    DEFAULT_STYLE_PRESET,
    SHIPPED_PRESETS,
    STYLE_PRESETS,
    head_files,
    load_ds,
    load_mage,
    load_model,
    load_style,
)
from lego.mage.fit import (
    DEFAULT_REFINE_LR,
    DEFAULT_REFINE_STEPS,
    MAX_FIT_POINTS,
    MAX_FIT_RESIDUAL_MM,
    at_most,
    fit_residual_mm,
    refine_latent,
)
from lego.mage.model import MAGE
from lego.mesh import Mesh, load_mesh
from lego.morphable import MorphableModel, check_coefficients
from lego.nets import SurfaceDeformationNetwork
from lego.remesh import STRAY_FACTOR, STRAY_NEIGHBOURS, closest_point, decimate, stray_points

#: Larger faces are refused (``check_input_size``): a 579k-vertex mesh took 3.5 GB through MAGE.
MAX_INPUT_VERTICES = 2_000_000
#: MAGE reads larger faces reduced to this many vertices (``reduced_for_mage``): its operators grow
#: faster than the vertex count (a 145k-vertex scan took 62 s and 1.6 GB whole).
MAGE_MAX_VERTICES = 20_000

__all__ = ["MAX_INPUT_VERTICES", "MAGE_MAX_VERTICES", "FrameError", "check_input_size", "reduced_for_mage", "Stylized", "Stylizer", "blend", "check_blend_weights", "BLEND_WEIGHT_RANGE", "TOPOLOGIES", "locate_points",
           "displace_points"]

#: The range of each weight of :func:`blend`: from 0 to 1 interpolates; beyond it, up to one style's length
#: past either end, extrapolates (weights far outside give networks that no longer make a face).
BLEND_WEIGHT_RANGE = (-1.0, 2.0)

#: The named output topologies of :meth:`Stylizer.stylize` (a :class:`Mesh` is the third way).
TOPOLOGIES = ("template", "input")


@dataclass
class Stylized:
    """A stylized face.

    Attributes:
        verts: ``(M, 3)`` meters, the stylized vertices of the chosen topology.
        faces: ``(F, 3)`` its faces, or None for a point cloud.
        z: ``(1, Z)`` the latent D_T was evaluated at.
        topology: ``"template"``, ``"input"`` or ``"mesh"``.
        timings: seconds per stage (``"mage"``, ``"dt"``).
    """

    verts: np.ndarray
    faces: np.ndarray | None
    z: Tensor
    topology: str
    timings: dict[str, float] = field(default_factory=dict)

    def mesh(self) -> Mesh:
        return Mesh(self.verts, self.faces)


def check_blend_weights(weights: Sequence[float], count: int, what: str = "blend") -> list[float]:
    """``weights`` as floats if they are ``count`` finite numbers in ``BLEND_WEIGHT_RANGE`` summing to 1;
    else a ``ValueError`` naming ``what`` (the library call, or the command's option)."""
    if count < 1 or count != len(weights):
        raise ValueError(f"{what}: give one weight per style, got {count} styles and {len(weights)} weights")
    w = [float(x) for x in weights]
    if not all(np.isfinite(w)) or abs(sum(w) - 1.0) > 1e-6:
        raise ValueError(f"{what}: the weights must be finite and sum to 1, got {w} (sum {sum(w):.6g})")
    lo, hi = BLEND_WEIGHT_RANGE
    if not all(lo <= x <= hi for x in w):
        raise ValueError(f"{what}: the weights must be each in [{lo:g}, {hi:g}] (interpolation, or extrapolation "
                         f"by up to one style's length), got {w}")
    return w


def blend(dts: Sequence[SurfaceDeformationNetwork], weights: Sequence[float]) -> SurfaceDeformationNetwork:
    """A D_T whose weights are ``sum_i w_i theta_i``: styles interpolated (N-way).

    All networks must be fine-tuned from one D_S (same config and tensors);
    the weights must sum to 1 (an affine combination keeps what the D_T share,
    D_S's latent space, where it is). Weight 1 on one style and 0 on the others
    gives back that style's weights exactly.

    Raises:
        ValueError: fewer than one network, a weight count that differs,
            non-finite weights, weights that do not sum to 1 or leave ``BLEND_WEIGHT_RANGE``,
            or networks of different configs.
    """
    w = check_blend_weights(weights, len(dts))
    first = dts[0]
    states = [d.state_dict() for d in dts]
    for i, d in enumerate(dts[1:], 1):
        if d.cfg != first.cfg or states[i].keys() != states[0].keys():
            raise ValueError(f"blend: D_T number {i} has another config than the first; blend only styles "
                             "fine-tuned from one D_S")
    mixed = {}
    for key, value in states[0].items():
        if not value.is_floating_point():
            mixed[key] = value.clone()
            continue
        acc = torch.zeros_like(value)
        for wi, state in zip(w, states):
            if wi != 0.0:  # an exact zero never touches the sum: weight 1 reproduces a style bit for bit
                acc = acc + wi * state[key]
        mixed[key] = acc
    out = copy.deepcopy(first)  # same config, frame and device
    out.load_state_dict(mixed)
    return out.eval()


class Stylizer:
    """The shipped pipeline: a morphable model, its D_S, a MAGE, and D_T by style name.

    Args:
        model: the morphable model (its template defines the head's frame).
        ds: the D_S the styles and MAGE belong to.
        mage: the encoder (bound to ``ds``).
        preset: the recipe of the D_T files a style name loads (``dt_NAME_PRESET.pt``, ``lego.recipes``):
            ``auto`` by default (``DEFAULT_STYLE_PRESET``), or any of ``SHIPPED_PRESETS``.
        refine_steps: steps of :func:`lego.mage.refine_latent` after MAGE (0: MAGE
            alone; ``benchmarks/mage_quality.py`` measures what they buy).
        head: the shipped head (``lego.assets.HEADS``) whose style files a name loads.
        refine_lr: the refinement's learning rate (``lego.assets.Head.refine_lr`` for a shipped head).
        refine_points: at most this many of the face's points take part in the refinement
            (``lego.assets.Head.refine_points``).
        max_fit_mm: after the refinement, a face whose points lie farther than this (RMS, mm) from the
            fitted surface is refused: rotated, mirrored, upside down or in other units, it needs
            :func:`lego.mage.align_to_template` (``--align``) first. None: no check (nor with
            ``refine_steps=0``: MAGE alone lies 2-2.5 mm from a face in the right frame). The
            residual of the last face encoded is ``last_fit_mm``.

    Raises:
        ValueError: a negative ``refine_steps`` or an unknown ``preset``.
    """

    def __init__(self, model: MorphableModel, ds: SurfaceDeformationNetwork, mage: MAGE,
                 preset: str = DEFAULT_STYLE_PRESET, refine_steps: int = DEFAULT_REFINE_STEPS,
                 head: str = "tiny", refine_lr: float = DEFAULT_REFINE_LR,
                 refine_points: int = MAX_FIT_POINTS, max_fit_mm: float | None = MAX_FIT_RESIDUAL_MM) -> None:
        if refine_steps < 0:
            raise ValueError(f"refine_steps must be >= 0, got {refine_steps}")
        if max_fit_mm is not None and not 0 < max_fit_mm < float("inf"):
            raise ValueError(f"max_fit_mm (--max-fit-mm) must be a positive number of mm (0 on the command line: "
                             f"no check), got {max_fit_mm}")
        if preset not in STYLE_PRESETS:
            # Any fine-tuning preset: a user's own dt_STYLE_paper.pt (lego finetune --preset paper) loads too.
            raise ValueError(f"unknown preset {preset!r}: choose from {', '.join(sorted(STYLE_PRESETS))} "
                             f"(the shipped styles come as {', '.join(SHIPPED_PRESETS)})")
        self.model, self.ds, self.mage, self.preset, self.head = model, ds, mage, preset, head
        self.refine_steps, self.refine_lr, self.refine_points = refine_steps, refine_lr, refine_points
        self.max_fit_mm, self.last_fit_mm = max_fit_mm, None
        self._styles: dict[str, SurfaceDeformationNetwork] = {}

    @classmethod
    def default(cls, refine_steps: int | None = None, preset: str | None = None,
                head: str = DEFAULT_HEAD, max_fit_mm: float | None = MAX_FIT_RESIDUAL_MM) -> Stylizer:
        """A head's model, D_S and MAGE (``lego.assets``: a shipped head's name or a model file of one's
        own); style names load ``preset``'s D_T (None: ``DEFAULT_STYLE_PRESET``); the refinement runs
        ``refine_steps`` (None: the head's ``Head.refine_steps``) at the head's ``Head.refine_lr`` on at most
        ``Head.refine_points`` of the face's points."""
        model = load_model(head)  # first: a missing data folder is reported with how to rebuild it
        ds = load_ds(head)
        entry = head_files(head)
        return cls(model, ds.eval(), load_mage(head, ds=ds), preset=preset or DEFAULT_STYLE_PRESET,
                   refine_steps=entry.refine_steps if refine_steps is None else refine_steps, head=head,
                   refine_lr=entry.refine_lr, refine_points=entry.refine_points, max_fit_mm=max_fit_mm)

    def style(self, name_or_path: str | PathLike | SurfaceDeformationNetwork) -> SurfaceDeformationNetwork:
        """A D_T: a shipped style's name, a D_T file (checked against this D_S), or a network as is."""
        if isinstance(name_or_path, SurfaceDeformationNetwork):
            return name_or_path
        key = str(name_or_path)
        if key not in self._styles:
            self._styles[key] = load_style(key, self.ds, preset=self.preset, head_name=self.head)
        return self._styles[key]

    def expression_latent(self, expression: Any) -> Tensor:
        """``z_e = M_exp(psi)``: ``(B, <=E)`` (or ``(<=E,)``) coefficients, the rest zero -> ``(B, z_e)``."""
        psi = torch.as_tensor(np.asarray(expression, dtype=np.float32))
        psi = psi.reshape(1, -1) if psi.ndim < 2 else psi
        check_coefficients(psi, "expression coefficients")
        if psi.shape[1] > self.model.n_expr:
            raise ValueError(f"expression has {psi.shape[1]} coefficients, the model {self.model.n_expr}")
        psi = torch.nn.functional.pad(psi, (0, self.model.n_expr - psi.shape[1]))
        with torch.no_grad():
            return self.ds.encode(torch.zeros(len(psi), self.model.n_shape), psi)[:, self.mage.z_shape:]

    def with_expression(self, z: Tensor, expression: Any) -> Tensor:
        """``(B, Z)``: the identity part of ``z (1, Z)`` with ``z_e`` from each row of ``expression``."""
        z_e = self.expression_latent(expression)
        return torch.cat([z[:, :self.mage.z_shape].expand(len(z_e), -1), z_e], -1)

    def encode(self, verts: Any, faces: Any = None, expression: Any = None) -> Tensor:
        """``(1, Z)``: MAGE's latent of a face, refined on the face (``refine_steps``), with
        ``z_e`` replaced by ``M_exp(expression)`` if given."""
        verts, faces = _drop_unreferenced(verts, faces)
        check_input_size(len(verts))
        verts = _without_stray_points(verts, faces)
        with torch.no_grad():
            if len(verts) > MAGE_MAX_VERTICES:  # a reduced copy, not cached: it will not come back
                z = self.mage.encode(*reduced_for_mage(verts, faces), cache=False)
            else:
                z = self.mage.encode(verts, faces)
        self.last_fit_mm = None
        if self.refine_steps:
            z = refine_latent(self.ds, self.model, z, verts, steps=self.refine_steps, lr=self.refine_lr,
                              max_points=self.refine_points)
            self.last_fit_mm = fit_residual_mm(self.ds, self.model, z, verts)
            if self.max_fit_mm is not None and self.last_fit_mm > self.max_fit_mm:
                raise FrameError(self.last_fit_mm, self.max_fit_mm)
        return z if expression is None else self.with_expression(z, expression)

    def stylize(self, face: Mesh | str | PathLike, style: Any, *, topology: str | Mesh = "template",
                expression: Any = None, z: Tensor | None = None) -> Stylized:
        """Stylize one face (a :class:`Mesh`, a point cloud ``Mesh(verts, None)``, or a file path).

        Args:
            face: meters in the head's frame (see :func:`lego.mage.align_to_template` otherwise).
            style: a style name, a D_T file, or a D_T network (e.g. from :func:`blend`).
            topology: ``"template"``, ``"input"``, or a :class:`Mesh` on the template surface.
            expression: optional ``psi`` replacing the face's own expression.
            z: a latent to use instead of encoding ``face`` (e.g. from an earlier call).

        Raises:
            ValueError: an unknown topology name, a bad input face (MAGE's checks), an unknown style.
        """
        import time

        if isinstance(face, (str, PathLike)):
            face = load_mesh(face)
        if isinstance(topology, str) and topology not in TOPOLOGIES:
            raise ValueError(f"unknown topology {topology!r}: give one of {', '.join(TOPOLOGIES)} or a Mesh "
                             "lying on the template surface")
        dt = self.style(style)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        if z is None:
            z = self.encode(face.verts, face.faces, expression)
        timings["mage"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with torch.no_grad():
            if isinstance(topology, Mesh):
                verts = dt.deform_mesh(torch.as_tensor(topology.verts), z)[0].numpy()
                out = Stylized(verts, topology.faces, z, "mesh")
            elif topology == "template":
                verts = dt.deform_template(self.model, z)[0].numpy()
                out = Stylized(verts, self.model.faces.numpy(), z, "template")
            else:
                out = Stylized(self._move_input(face, dt, z), face.faces, z, "input")
        timings["dt"] = time.perf_counter() - t0
        out.timings = timings
        return out

    def reconstruct(self, face: Mesh | str | PathLike, *, topology: str | Mesh = "template",
                    expression: Any = None, z: Tensor | None = None) -> Stylized:
        """The 3DMM fit of a face in any topology: ``D_S(template; z)`` with ``z`` MAGE's latent of the
        face, refined on it. The same arguments and result as :meth:`stylize`, with D_S for D_T."""
        return self.stylize(face, self.ds, topology=topology, expression=expression, z=z)

    def _move_input(self, face: Mesh, dt: SurfaceDeformationNetwork, z: Tensor) -> np.ndarray:
        """The input's vertices plus the style displacement at their closest points on ``D_S(template; z)``."""
        recon = self.ds.deform_template(self.model, z)[0].double().numpy()
        styled = dt.deform_template(self.model, z)[0].double().numpy()
        tf = self.model.faces.numpy()
        return displace_points(face.verts, locate_points(recon, tf, face.verts), styled - recon, tf)


class FrameError(ValueError):
    """A face the refined fit lies too far from (:attr:`Stylizer.max_fit_mm`): not in the head's frame.

    Attributes:
        residual_mm, bound_mm: the fit's RMS distance from the face's points, and the bound it passed.
    """

    def __init__(self, residual_mm: float, bound_mm: float) -> None:
        self.residual_mm, self.bound_mm = residual_mm, bound_mm
        super().__init__(
            f"{self.finding}: it is not in the head's frame (rotated, mirrored, upside down, or in other units); "
            "pass --align (lego.mage.align_to_template) to bring it there. A face this unlike the model "
            "(hair, shoulders) may pass a larger --max-fit-mm")

    @property
    def finding(self) -> str:
        """What was measured, in words."""
        return (f"the face's points lie {self.residual_mm:.1f} mm RMS from the head fitted to them (at most "
                f"{self.bound_mm:g} mm expected)")


def check_input_size(n_verts: int) -> None:
    """ValueError for a face of more than :data:`MAX_INPUT_VERTICES` vertices (before it exhausts memory)."""
    if n_verts > MAX_INPUT_VERTICES:
        raise ValueError(f"the face has {n_verts:,} vertices; lego reads faces of at most {MAX_INPUT_VERTICES:,} "
                         "(decimate it first, e.g. lego.remesh.decimate(verts, faces, vertex_count=100_000))")


def reduced_for_mage(verts: Any, faces: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """What MAGE reads of a face over :data:`MAGE_MAX_VERTICES` vertices: a mesh quadric-decimated to that
    many vertices (``lego.remesh.decimate``), a cloud (or a mesh that will not decimate) a seeded subsample
    of that many points. The refinement and the outputs still use every vertex."""
    if faces is not None:
        try:
            return decimate(verts, faces, vertex_count=MAGE_MAX_VERTICES)
        except ValueError:  # degenerate or non-manifold: read it as a cloud
            pass
    return at_most(verts, MAGE_MAX_VERTICES), None


def _without_stray_points(verts: Any, faces: Any) -> Any:
    """A cloud's points without its strays (:func:`~lego.remesh.stray_points`: a scan's outliers, which
    put MAGE's latent 76 mm off on the tiny head); warns how many. A mesh comes back as it is."""
    if faces is not None or len(verts) <= STRAY_NEIGHBOURS:
        return verts
    stray = stray_points(np.asarray(verts.detach().cpu() if isinstance(verts, torch.Tensor) else verts))
    if not stray.any():
        return verts
    warnings.warn(f"{int(stray.sum())} of the cloud's {len(verts)} points lie far from the rest (more than "
                  f"{STRAY_FACTOR:g} times its median spacing from their neighbours); they are ignored when reading "
                  "its latent", stacklevel=3)
    keep = np.flatnonzero(~stray)
    return verts[torch.as_tensor(keep)] if isinstance(verts, torch.Tensor) else np.asarray(verts)[keep]


def _drop_unreferenced(verts: Any, faces: Any) -> tuple[Any, Any]:
    """A mesh's vertices that some face uses, and its faces renumbered; warns how many were dropped.
    (A point cloud, or a mesh that uses every vertex, comes back as it is.)"""
    if faces is None:
        return verts, faces
    f = np.asarray(faces)
    n = len(verts)
    used = np.unique(f.ravel())
    if len(used) == n:
        return verts, faces
    warnings.warn(f"{n - len(used)} of the face's {n} vertices are used by no triangle; they are ignored when "
                  "reading its latent", stacklevel=3)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v = verts[torch.as_tensor(used)] if isinstance(verts, torch.Tensor) else np.asarray(verts)[used]
    return v, remap[f]


def locate_points(surface: np.ndarray, faces: np.ndarray, points: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(face_id (P,), bary (P, 3))``: where each point's closest point lies on a template-topology surface.

    The exact search (:func:`~lego.remesh.closest_point`): the one-ring shortcut that
    :func:`~lego.mage.refine_latent` matches with is ten times faster here but put a 10k-vertex face's
    goblin up to 4.5 mm off (0.13 mm RMS), where a vertex's nearest template vertex lies on another part."""
    _, fid, bary, _ = closest_point(surface, faces, np.asarray(points, dtype=np.float64))
    return fid, bary


def displace_points(points: Any, located: tuple[np.ndarray, np.ndarray], offsets: np.ndarray,
                    faces: np.ndarray) -> np.ndarray:
    """``(P, 3)`` float32: ``points`` moved by per-template-vertex ``offsets (N, 3)`` interpolated where ``located``."""
    fid, bary = located
    offset = (np.asarray(offsets, dtype=np.float64)[faces[fid]] * bary[:, :, None]).sum(1)
    return (np.asarray(points, dtype=np.float64) + offset).astype(np.float32)
