"""The main job: a face in any topology, stylized by a D_T, in the topology you want.

    from lego.stylize import Stylizer
    s = Stylizer.default()                       # shipped model, D_S, MAGE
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
from collections.abc import Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lego.mage.fit import DEFAULT_REFINE_STEPS, refine_latent
from lego.mesh import Mesh, load_mesh
from lego.nets import SurfaceDeformationNetwork
from lego.remesh import closest_point

#: The preset of the shipped D_T files a style name loads (``lego.finetune.SHIPPED_PRESETS``).
DEFAULT_STYLE_PRESET = "auto"

__all__ = ["Stylized", "Stylizer", "blend", "TOPOLOGIES", "locate_points", "displace_points"]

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


def blend(dts: Sequence[SurfaceDeformationNetwork], weights: Sequence[float]) -> SurfaceDeformationNetwork:
    """A D_T whose weights are ``sum_i w_i theta_i``: styles interpolated (N-way).

    All networks must be fine-tuned from one D_S (same config and tensors);
    the weights must sum to 1 (an affine combination keeps what the D_T share,
    D_S's latent space, where it is). Weight 1 on one style and 0 on the others
    gives back that style's weights exactly.

    Raises:
        ValueError: fewer than one network, a weight count that differs,
            non-finite weights, weights that do not sum to 1, or networks of
            different configs.
    """
    if len(dts) < 1 or len(dts) != len(weights):
        raise ValueError(f"blend: give one weight per D_T, got {len(dts)} networks and {len(weights)} weights")
    w = [float(x) for x in weights]
    if not all(np.isfinite(w)) or abs(sum(w) - 1.0) > 1e-6:
        raise ValueError(f"blend: the weights must be finite and sum to 1, got {w} (sum {sum(w):.6g})")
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
        preset: the D_T files' preset (``dt_NAME_PRESET.pt``): ``auto`` by default
            (``DEFAULT_STYLE_PRESET``: fitted to ``lego.priors.HybridTransfer`` with the field
            settings three validation pairs of the style chose, ahead of the copy and of
            Deformation Transfer on every shipped style), ``hybrid`` (the same at the field's
            default settings, one-shot), ``field`` (fitted to the landmark field alone), ``copy``
            (as accurate as copying the exemplar's displacement, the prior for styles that ride
            on the surface), ``tiny`` for the paper's losses at CPU size.
        refine_steps: steps of :func:`lego.mage.refine_latent` after MAGE (0: MAGE
            alone). Measured in ``benchmarks/mage_quality.py``: the refinement takes
            a 2,289-vertex face from about 1.7 mm to 0.21 mm in about 2.8 s.

    Raises:
        ValueError: a negative ``refine_steps`` or an unknown ``preset``.
    """

    def __init__(self, model: Any, ds: SurfaceDeformationNetwork, mage: Any, preset: str = DEFAULT_STYLE_PRESET,
                 refine_steps: int = DEFAULT_REFINE_STEPS) -> None:
        from lego.finetune import PRESETS, SHIPPED_PRESETS

        if refine_steps < 0:
            raise ValueError(f"refine_steps must be >= 0, got {refine_steps}")
        if preset not in PRESETS + ("auto",):
            # Any fine-tuning preset: a user's own dt_STYLE_paper.pt (lego finetune --preset paper) loads too.
            raise ValueError(f"unknown preset {preset!r}: choose from {', '.join(sorted(PRESETS + ('auto',)))} "
                             f"(the shipped styles come as {', '.join(SHIPPED_PRESETS)})")
        self.model, self.ds, self.mage, self.preset = model, ds, mage, preset
        self.refine_steps = refine_steps
        self._styles: dict[str, SurfaceDeformationNetwork] = {}

    @classmethod
    def default(cls, refine_steps: int = DEFAULT_REFINE_STEPS, preset: str | None = None) -> Stylizer:
        """The shipped tiny head, ``ds_tiny.pt`` and ``mage_tiny.pt``; style names load ``preset``'s D_T
        (None: ``DEFAULT_STYLE_PRESET``)."""
        from lego.checkpoints import load_network
        from lego.mage import load_mage
        from lego.synthetic import load_tiny_head
        from lego.utils import data_dir

        model = load_tiny_head()  # first: a missing data folder is reported with how to rebuild it
        path = data_dir() / "ds_tiny.pt"
        if not path.is_file():
            raise FileNotFoundError(f"the shipped D_S is missing ({path}); restore it from git or retrain it "
                                    "with `lego pretrain --preset tiny --force`")
        ds, _ = load_network(path)
        return cls(model, ds.eval(), load_mage(ds=ds), preset=preset or DEFAULT_STYLE_PRESET,
                   refine_steps=refine_steps)

    def style(self, name_or_path: str | PathLike | SurfaceDeformationNetwork) -> SurfaceDeformationNetwork:
        """A D_T: a shipped style's name, a D_T file (checked against this D_S), or a network as is."""
        from lego.finetune import finetuned_path, load_finetuned
        from lego.styles import STYLES

        if isinstance(name_or_path, SurfaceDeformationNetwork):
            return name_or_path
        key = str(name_or_path)
        if key not in self._styles:
            if key in STYLES:
                path = finetuned_path(key, self.preset)
            elif Path(key).suffix == ".pt":
                path = Path(key)
            else:
                raise ValueError(f"unknown style {key!r}: give one of {', '.join(STYLES)} or a D_T file (.pt)")
            if not path.is_file():
                raise FileNotFoundError(f"no D_T at {path}; make it with `lego finetune`")
            self._styles[key] = load_finetuned(path, self.ds)[0].eval()
        return self._styles[key]

    def expression_latent(self, expression: Any) -> Tensor:
        """``z_e = M_exp(psi)``: ``(B, <=E)`` (or ``(<=E,)``) coefficients, the rest zero -> ``(B, z_e)``."""
        psi = torch.as_tensor(np.asarray(expression, dtype=np.float32))
        psi = psi.reshape(1, -1) if psi.ndim < 2 else psi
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
        with torch.no_grad():
            z = self.mage.encode(verts, faces)
        if self.refine_steps:
            z = refine_latent(self.ds, self.model, z, verts, steps=self.refine_steps)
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

    def _move_input(self, face: Mesh, dt: SurfaceDeformationNetwork, z: Tensor) -> np.ndarray:
        """The input's vertices plus the style displacement at their closest points on ``D_S(template; z)``."""
        recon = self.ds.deform_template(self.model, z)[0].double().numpy()
        styled = dt.deform_template(self.model, z)[0].double().numpy()
        tf = self.model.faces.numpy()
        return displace_points(face.verts, locate_points(recon, tf, face.verts), styled - recon, tf)


def locate_points(surface: np.ndarray, faces: np.ndarray, points: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(face_id (P,), bary (P, 3))``: where each point's closest point lies on a template-topology surface."""
    _, fid, bary, _ = closest_point(surface, faces, np.asarray(points, dtype=np.float64))
    return fid, bary


def displace_points(points: Any, located: tuple[np.ndarray, np.ndarray], offsets: np.ndarray,
                    faces: np.ndarray) -> np.ndarray:
    """``(P, 3)`` float32: ``points`` moved by per-template-vertex ``offsets (N, 3)`` interpolated where ``located``."""
    fid, bary = located
    offset = (np.asarray(offsets, dtype=np.float64)[faces[fid]] * bary[:, :, None]).sum(1)
    return (np.asarray(points, dtype=np.float64) + offset).astype(np.float32)


def _parse_floats(text: str | None, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"{what} must be comma-separated numbers, got {text!r}") from None
    if not values or not all(np.isfinite(values)):
        raise ValueError(f"{what} must be finite numbers, got {text!r}")
    return values


def run_stylize(input_path: str | PathLike, out: str | PathLike, *, styles: Sequence[str],
                weights: Sequence[float] | str | None = None, topology: str = "template",
                expression: str | None = None, align: bool = False, force: bool = False,
                refine_steps: int | None = None, preset: str | None = None) -> dict[str, Any]:
    """``lego stylize`` / ``lego blend``: read a face, stylize it, write the result (OBJ, PLY or GLB).

    ``preset`` picks which shipped D_T a style name loads (``lego.finetune.SHIPPED_PRESETS``;
    default ``DEFAULT_STYLE_PRESET``).

    Every input is read and checked, and the output checked writable and new
    (or ``force``), before any work; the output file appears only when complete.

    Returns:
        A report: the output path, its vertex count, the topology, seconds per stage.
    """
    import time

    from lego.mesh import save_mesh
    from lego.utils import check_new_output

    start = time.perf_counter()
    out = check_new_output(Path(out), force=force, what="output mesh")
    if out.suffix.lower() not in (".obj", ".ply", ".glb"):
        raise ValueError(f"{out}: the output must end in .obj, .ply or .glb")
    face = load_mesh(input_path)
    target: str | Mesh = topology
    if topology not in TOPOLOGIES:
        if not Path(topology).is_file():
            raise ValueError(f"--topology must be template, input or a mesh file on the template surface; "
                             f"{topology!r} is none of these")
        target = load_mesh(topology)
        if target.faces is None:
            raise ValueError(f"{topology}: a desired topology must be a mesh with faces, not a point cloud")
    psi = _parse_floats(expression, "--expression")
    stylizer = Stylizer.default(DEFAULT_REFINE_STEPS if refine_steps is None else refine_steps, preset=preset)
    if len(styles) > 1:
        w = _parse_floats(weights, "--weights") if isinstance(weights, str) or weights is None else list(weights)
        if w is None:
            w = [1.0 / len(styles)] * len(styles)
        style: Any = blend([stylizer.style(s) for s in styles], w)
    else:
        style = stylizer.style(styles[0])
    load_time = time.perf_counter() - start
    if align:
        from lego.mage import align_to_template

        fit = align_to_template(face.verts, stylizer.model)
        if not fit.converged:
            raise ValueError(f"{input_path}: could not align the input to the template ({fit.rms * 1000:.1f} mm "
                             "RMS after ICP); is it a head?")
        face = Mesh(fit.verts, face.faces)
    result = stylizer.stylize(face, style, topology=target, expression=psi)
    t0 = time.perf_counter()
    save_mesh(out, result.verts, result.faces)
    timings = {"load": load_time, **result.timings, "write": time.perf_counter() - t0}
    return {"path": str(out), "vertices": int(len(result.verts)), "topology": result.topology,
            "seconds": {k: round(v, 3) for k, v in timings.items()}}
