"""Exemplar pairs (M_S, M_T, Phi_ref): the one example LeGO fine-tunes from.

The shipped pairs are the exemplar identity of the tiny head and its
procedural stylizations (``lego.styles``), written by ``lego build-data`` to
``data/synthetic/exemplars/``. A user's own pair is two OBJ files in template
topology (for example sculpted in Blender from ``identity.obj``); its
coefficients are then unknown and come from ``lego.pretrain.fit_latent``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lego.mesh import load_mesh, save_mesh
from lego.morphable import MorphableModel, write_npz_deterministic
from lego.styles import STYLES, apply_style
from lego.utils import atomic_path

__all__ = [
    "SECOND_EXEMPLAR_SEED", "VALIDATION_PAIRS", "Exemplar", "exemplar_coefficients", "make_exemplar",
    "second_exemplar", "validation_exemplars", "second_exemplar_coefficients", "write_exemplars",
    "check_style_name", "read_exemplar", "load_exemplar_pair", "check_exemplar_scale",
]

#: The exemplar identity: beta drawn with this seed, scaled toward the mean.
EXEMPLAR_SEED, EXEMPLAR_SCALE = 7, 0.8
#: The identity of ``second_exemplar``: a neutral face drawn with this seed, in no evaluation set
#: (those of ``lego.metrics`` are drawn with ``HELD_OUT_SEED`` + 0, 1, 2). Validation identity k
#: of ``validation_exemplars`` is drawn with this seed + k, so the first is ``second_exemplar``'s.
SECOND_EXEMPLAR_SEED = 20240620
#: How many validation pairs ``validation_exemplars`` makes for a procedural style by default.
VALIDATION_PAIRS = 3


@dataclass(frozen=True)
class Exemplar:
    """One paired example in template topology.

    Attributes:
        source: ``(N, 3)`` M_S, the identity exemplar, meters.
        target: ``(N, 3)`` M_T, its stylized version.
        shape, expression: ``(1, S)``, ``(1, E)`` Phi_ref when known (procedural pairs), else None.
        style: the style name, or a label for a user's pair.
    """

    source: Tensor
    target: Tensor
    shape: Tensor | None
    expression: Tensor | None
    style: str


def exemplar_coefficients(model: MorphableModel) -> tuple[Tensor, Tensor]:
    """Phi_ref of the shipped pairs: a fixed identity, neutral expression."""
    g = torch.Generator().manual_seed(EXEMPLAR_SEED)
    beta = torch.randn(1, model.n_shape, generator=g) * EXEMPLAR_SCALE
    return beta, torch.zeros(1, model.n_expr)


def make_exemplar(model: MorphableModel, style: str) -> Exemplar:
    """The procedural pair for a named style."""
    return _procedural_pair(model, style, *exemplar_coefficients(model))


def second_exemplar(model: MorphableModel, style: str) -> Exemplar:
    """The same procedural style on another identity: the first of ``validation_exemplars``."""
    return _procedural_pair(model, style, *second_exemplar_coefficients(model))


def validation_exemplars(model: MorphableModel, style: str, n: int = VALIDATION_PAIRS) -> list[Exemplar]:
    """The same procedural style on ``n`` other identities: the validation pairs
    ``lego.transfers.choose_prior`` decides with (``lego finetune --style NAME --preset auto``).

    Identity k is a neutral face drawn with seed ``SECOND_EXEMPLAR_SEED + k`` (the first is
    ``second_exemplar``'s), none of them the exemplar's or in an evaluation set.
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    return [_procedural_pair(model, style, *_validation_coefficients(model, k)) for k in range(n)]


def second_exemplar_coefficients(model: MorphableModel) -> tuple[Tensor, Tensor]:
    """The identity of ``second_exemplar``: ``(beta (1, S), psi (1, E))``, neutral."""
    return _validation_coefficients(model, 0)


def _validation_coefficients(model: MorphableModel, k: int) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(SECOND_EXEMPLAR_SEED + k)
    return model.sample_coefficients(1, expression_std=0.0, generator=g)


def _procedural_pair(model: MorphableModel, style: str, beta: Tensor, psi: Tensor) -> Exemplar:
    with torch.no_grad():
        source = model(beta, psi)[0]
    return Exemplar(source, apply_style(style, model, source), beta, psi, style)


def write_exemplars(model: MorphableModel, out: str | PathLike, *, meshes: bool = True) -> list[Path]:
    """Write ``STYLE.npz`` for every style into ``out`` (deterministic bytes), and with ``meshes`` the pair
    as ``identity.obj`` and ``STYLE.obj`` too (to look at, or to give ``lego finetune --exemplar``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    faces = model.faces.numpy()
    written = []
    for style in STYLES:
        ex = make_exemplar(model, style)
        if meshes and not written:
            written.append(save_mesh(out / "identity.obj", ex.source.numpy(), faces))
        if meshes:
            written.append(save_mesh(out / f"{style}.obj", ex.target.numpy(), faces))
        path = out / f"{style}.npz"
        with atomic_path(path) as tmp:
            write_npz_deterministic(tmp, {
                "source": ex.source.numpy(), "target": ex.target.numpy(), "shape": ex.shape.numpy(),
                "expression": ex.expression.numpy(), "style": np.frombuffer(style.encode(), dtype=np.uint8)})
        written.append(path)
    return written


def check_style_name(style: str) -> None:
    """Refuse a style name that is not a plain name (a path, say), pointing to ``--exemplar`` for one's own pair."""
    if not isinstance(style, str) or not re.fullmatch(r"[A-Za-z0-9_-]+", style):
        raise ValueError(f"style must be a plain name such as {sorted(STYLES)[0]!r}, got {style!r}; "
                         "for your own pair of meshes use --exemplar IDENTITY.obj STYLE.obj")


def read_exemplar(path: str | PathLike, *, hint: str = "") -> Exemplar:
    """A procedural pair written by :func:`write_exemplars` (``STYLE.npz``; shipped ones load through
    ``lego.assets.load_exemplar``). ``hint`` says how to make a missing file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing" + (f"; {hint}" if hint else ""))
    with np.load(path, allow_pickle=False) as d:
        return Exemplar(torch.as_tensor(d["source"]), torch.as_tensor(d["target"]), torch.as_tensor(d["shape"]),
                        torch.as_tensor(d["expression"]), d["style"].tobytes().decode())


def load_exemplar_pair(model: MorphableModel, identity_path: str | PathLike, style_path: str | PathLike,
                       label: str | None = None) -> Exemplar:
    """A user's pair: two meshes in the model's template topology (same vertex count, same faces).

    Raises ``ValueError`` naming the file and what does not match.
    """
    meshes = []
    for path in (identity_path, style_path):
        mesh = load_mesh(path)
        if mesh.faces is None:
            raise ValueError(f"{path}: a point cloud; an exemplar needs the template's faces")
        if mesh.verts.shape[0] != model.n_verts:
            raise ValueError(f"{path}: {mesh.verts.shape[0]} vertices, the template has {model.n_verts}; "
                             "exemplars must be in template topology (start from data/synthetic/exemplars/identity.obj)")
        if mesh.faces.shape != tuple(model.faces.shape) or not np.array_equal(mesh.faces, model.faces.numpy()):
            raise ValueError(f"{path}: faces differ from the template's; exemplars must keep the template's "
                             "triangles and vertex order")
        meshes.append(torch.as_tensor(mesh.verts, dtype=torch.float32))
    pair = Exemplar(meshes[0], meshes[1], None, None, label or Path(style_path).stem)
    check_exemplar_scale(model, pair, names=(str(identity_path), str(style_path)))
    return pair


def check_exemplar_scale(model: MorphableModel, exemplar: Exemplar,
                         names: tuple[str, str] = ("the identity mesh", "the stylized mesh")) -> None:
    """Refuse a pair that is not in the template's frame and units.

    The identity must span 1/2x to 2x the template's bounding-box diagonal and
    sit within one diagonal of it; the stylized mesh, being a style, may span
    1/4x to 4x. Anything else is almost surely other units (mm, cm) or a
    collapsed mesh, and would train a D_T on nonsense without a warning.
    """
    ref = model.v_template.detach().double().cpu()
    ref_diag = float((ref.amax(0) - ref.amin(0)).norm())
    ref_centre = ref.mean(0)
    for verts, name, (lo, hi) in ((exemplar.source, names[0], (0.5, 2.0)), (exemplar.target, names[1], (0.25, 4.0))):
        v = verts.detach().double().cpu()
        if not torch.isfinite(v).all():
            raise ValueError(f"{name}: non-finite vertices")
        diag = float((v.amax(0) - v.amin(0)).norm())
        offset = float((v.mean(0) - ref_centre).norm())
        if not lo * ref_diag <= diag <= hi * ref_diag:
            raise ValueError(f"{name}: its bounding box spans {diag:.3g} m, the template's {ref_diag:.3g} m; "
                             "exemplars must be in the template's frame and in meters (other units? collapsed?)")
        if offset > ref_diag:
            raise ValueError(f"{name}: its centre is {offset:.3g} m from the template's; exemplars must be "
                             "in the template's frame (start from data/synthetic/exemplars/identity.obj)")
