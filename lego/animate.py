"""Animating a stylized face: expression clips through D_T, the jaw through the model's skinning.

A clip is a sequence of frames, each ``(psi, jaw)``: expression coefficients
of the morphable model and a jaw opening in radians. A frame of a stylized
face is D_T at the template's vertices with the face's own identity latent
``z_s`` and ``z_e = M_exp(psi)`` (LeGO keeps D_S's latent space, so the
model's expressions drive the style), then the model's linear blend skinning
with the jaw rotated (:meth:`~lego.morphable.MorphableModel.pose_vertices`)::

    clip = make_clip("talk", model)                  # (T, E) psi and (T,) jaw
    frames = animate(stylizer, face, "goblin", clip) # (T, N, 3) meters
    save_gif("talk.gif", [render_mesh(f, model.faces) for f in frames])

Named clips (:data:`CLIPS`) are built from the expression components by name
(``model.component_names["expression"]``), so they mean the same on the tiny
head and on any model with those names; a user's own array works on any model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lego.morphable import MAX_JAW_RADIANS, MorphableModel, check_coefficients
from lego.stylize import Stylizer
from lego.utils import atomic_path
from lego.viz import save_gif

__all__ = ["Clip", "CLIPS", "make_clip", "animate", "open_jaw", "JAW_JOINT", "write_video", "require_mp4_writer"]

#: Named clips of :func:`make_clip`.
CLIPS = ("talk", "smile", "surprise", "jaw")
#: The jaw's joint in FLAME's layout (global, neck, jaw, left eye, right eye).
JAW_JOINT = 2


@dataclass(frozen=True)
class Clip:
    """``psi (T, E)`` expression coefficients and ``jaw (T,)`` radians, one row per frame."""

    psi: Tensor
    jaw: Tensor

    def __post_init__(self) -> None:
        if self.psi.ndim != 2 or self.jaw.shape != (self.psi.shape[0],) or self.psi.shape[0] < 1:
            raise ValueError(f"Clip: psi must be (T, E) and jaw (T,) with T >= 1, got {tuple(self.psi.shape)} "
                             f"and {tuple(self.jaw.shape)}")
        if not (torch.isfinite(self.psi).all() and torch.isfinite(self.jaw).all()):
            raise ValueError("Clip: psi and jaw must be finite")

    def __len__(self) -> int:
        return int(self.psi.shape[0])


def _component(model: MorphableModel, name: str) -> int | None:
    names = model.component_names.get("expression", [])
    return names.index(name) if name in names else None


def make_clip(name: str | Any, model: MorphableModel, frames: int = 24) -> Clip:
    """A named clip (:data:`CLIPS`) on ``model``'s expression basis, or a user's array.

    Args:
        name: ``"talk"`` (the mouth and jaw open and close three times),
            ``"smile"``, ``"surprise"`` (brows up, jaw drops), ``"jaw"`` (the jaw
            alone, by skinning; by ``jawOpen`` on a head without a jaw joint); each
            drives the tiny head's components by their names and ICT's ARKit shapes
            by theirs; or an array ``(T, E)`` of psi, or ``(T, E + 1)``
            whose last column is the jaw in radians.
        frames: frames of a named clip.

    Raises:
        ValueError: an unknown name, or an array of the wrong width.
    """
    e = model.n_expr
    if not isinstance(name, str):
        a = torch.as_tensor(np.asarray(name, dtype=np.float32))
        if a.ndim != 2 or a.shape[1] not in (e, e + 1):
            raise ValueError(f"a clip array must be (T, {e}) psi or (T, {e + 1}) psi + jaw, got {tuple(a.shape)}")
        jaw = a[:, e] if a.shape[1] == e + 1 else torch.zeros(len(a))
        check_coefficients(a[:, :e], "a clip's expression coefficients")
        check_coefficients(jaw, "a clip's jaw angles", MAX_JAW_RADIANS)
        return Clip(a[:, :e].contiguous(), jaw.contiguous())
    if name not in CLIPS:
        raise ValueError(f"unknown clip {name!r}: one of {', '.join(CLIPS)}, or a (T, E) array")
    if frames < 2:
        raise ValueError(f"a named clip needs at least 2 frames, got {frames}")
    t = torch.linspace(0, 1, frames)
    envelope = torch.sin(math.pi * t)  # starts and ends at rest, so the clip loops
    psi, jaw = torch.zeros(frames, e), torch.zeros(frames)

    def drive(components: str | tuple[str, ...], curve: Tensor) -> None:
        for component in (components,) if isinstance(components, str) else components:
            i = _component(model, component)
            if i is not None:
                psi[:, i] = curve

    # The same clip on a head of PCA expressions (the tiny head's names, in std units, plus the
    # skinned jaw) and on a head of ARKit blend shapes (ICT: weights in [0, 1], the jaw a shape).
    skinned = model.n_joints > JAW_JOINT
    weight = envelope.clamp(min=0)  # blend weights stay in [0, 1]: sin(pi) is -9e-8 in float32
    if name == "talk":
        syllables = torch.sin(3 * 2 * math.pi * t).abs()
        pucker = torch.sin(3 * 2 * math.pi * t + 1.0) * envelope
        drive("jaw open", 1.0 * syllables)
        drive("pucker", 0.8 * pucker)
        drive("jawOpen", 0.45 * syllables)
        drive(("mouthPucker", "mouthFunnel"), 0.5 * pucker.clamp(min=0))
        jaw[:] = 0.06 * syllables
    elif name == "smile":
        drive("smile", 2.5 * envelope)
        drive("squint", 0.8 * envelope)
        drive(("mouthSmile_L", "mouthSmile_R"), 0.9 * weight)
        drive(("cheekSquint_L", "cheekSquint_R", "eyeSquint_L", "eyeSquint_R"), 0.4 * weight)
    elif name == "surprise":
        drive("brow raise", 2.5 * envelope)
        drive("jaw open", 1.5 * envelope)
        drive(("browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"), 0.9 * weight)
        drive(("eyeWide_L", "eyeWide_R"), 0.7 * weight)
        drive("jawOpen", 0.5 * weight)
        jaw[:] = 0.15 * envelope
    elif skinned:  # jaw
        jaw[:] = 0.3 * envelope
    else:
        drive("jawOpen", 0.8 * weight)
    return Clip(psi, jaw if skinned else torch.zeros(frames))


def open_jaw(model: MorphableModel, verts: Tensor, jaw: Tensor | float) -> Tensor:
    """``(B, N, 3)`` template-topology vertices with the jaw turned by ``jaw`` radians (``(B,)`` or one value).

    A model without FLAME's jaw joint (the ICT head has one joint) opens its jaw by a blend
    shape (``jawOpen``) instead: a zero ``jaw`` leaves ``verts`` as they are, any other is refused.
    """
    if model.n_joints <= JAW_JOINT:
        if bool((torch.as_tensor(jaw) != 0).any()):
            raise ValueError(f"the model {model.name!r} has no jaw joint (it has {model.n_joints}); its jaw opens "
                             "through its expressions, not by an angle in radians")
        return verts
    pose = torch.zeros(len(verts), 3 * model.n_joints)
    pose[:, 3 * JAW_JOINT] = torch.as_tensor(jaw, dtype=pose.dtype)
    return model.pose_vertices(verts, pose)


def animate(stylizer: Stylizer, face: Any, style: Any, clip: Clip | str, *, z: Tensor | None = None) -> Tensor:
    """Frames ``(T, N, 3)`` meters of ``face`` stylized by ``style`` and driven by ``clip``, in template topology.

    Args:
        stylizer: a :class:`lego.stylize.Stylizer` (model, D_S, MAGE).
        face: a :class:`~lego.mesh.Mesh` (any topology, or a cloud); ignored when ``z`` is given.
        style: a style name, a D_T file or network (a blend).
        clip: a :class:`Clip` or a name of :data:`CLIPS`.
        z: the face's latent, if already encoded (only its ``z_s`` is used).
    """
    model = stylizer.model
    clip = make_clip(clip, model) if isinstance(clip, str) else clip
    if clip.psi.shape[1] != model.n_expr:
        raise ValueError(f"the clip drives {clip.psi.shape[1]} expression components, the model has {model.n_expr}")
    dt = stylizer.style(style)
    with torch.no_grad():
        z = stylizer.encode(face.verts, face.faces) if z is None else z
        rest = dt.deform_template(model, stylizer.with_expression(z, clip.psi))
        return open_jaw(model, rest, clip.jaw)


def require_mp4_writer() -> None:
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg  # noqa: F401  (the writer imageio needs for mp4)
    except ImportError as exc:
        raise ImportError("writing .mp4 needs imageio and imageio-ffmpeg (pip install -e '.[video]'); "
                          "a .gif needs nothing more") from exc


def write_video(path: str | Any, frames: list[np.ndarray], fps: float = 12) -> Any:
    """Write RGB frames as ``.gif`` (PIL) or ``.mp4`` (imageio with its ffmpeg plugin, if installed).

    Raises:
        ValueError: another suffix.
        ImportError: ``.mp4`` without ``imageio-ffmpeg`` (says how to install it; GIF always works).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        return save_gif(path, frames, fps=fps)
    if suffix != ".mp4":
        raise ValueError(f"{path}: an animation must end in .gif or .mp4")
    require_mp4_writer()
    import imageio.v2 as imageio

    with atomic_path(path) as tmp:
        with imageio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=1) as writer:
            for frame in frames:
                writer.append_data(np.asarray(frame))
    return path
