"""From one photo to a stylized, animatable 3D face: the paper's image-based avatar, offline, on the ICT head.

The paper reconstructs the face in a photo with MICA (a FLAME fit whose weights need a download)
and stylizes it with D_T. Here every step ships with its packages:

1. :func:`lego.photo.detect_faces` finds the faces and their 68 landmarks (dlib, the ``photo`` extra);
2. :func:`lego.photo.fit_landmarks` fits the ICT head's identity, expression and a pinhole camera to
   them, through the head's calibrated landmark embedding (``lego.assets.load_landmark_embedding``);
3. the fitted coefficients give D_S's latent directly (``z = [M_shape(beta); M_exp(psi)]``: no MAGE,
   the face is already in the model's space), and D_T at that latent is the stylized face; its
   rig is D_T at ``z_s`` with each expression in turn (:func:`lego.export.rig_targets`).

    from lego.avatar import make_avatar
    report = make_avatar("me.jpg", "goblin", "me_goblin")   # writes me_goblin/ (below)

``make_avatar`` writes the folder ``out`` (new, empty, or an earlier avatar's; it appears only
when complete): ``fitted.obj`` (the fitted face), ``stylized.obj``, ``rig.glb`` (the stylized
neutral with one morph target per ARKit expression), ``fit.png`` (the photo with the detected and
the fitted landmarks, the fitted face drawn from the photo's camera, and the stylized one) and
``report.json`` (the faces found, the chosen face's box, ``reprojection_px`` and
``reprojection_share``, the head's turn, the coefficients, timings).

What 68 landmarks hold: the outline, the layout of eyes, nose and mouth, the expression of brows
and mouth. What they do not: the depth of the face (the nose's profile, how deep the eyes sit),
which comes from the model's prior. ``benchmarks/avatar_fit.py`` measures both on renders of known
faces.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lego.assets import DEFAULT_HEAD, load_landmark_embedding
from lego.export import default_amplitude, rig_glb, rig_targets
from lego.mesh import save_mesh
from lego.morphable import MorphableModel, check_coefficients
from lego.photo import Detection, FitSettings, LandmarkEmbedding, LandmarkFit, detect_faces, fit_landmarks
from lego.photo.detect import check_photo, read_photo
from lego.render import Light, render
from lego.stylize import Stylizer
from lego.utils import atomic_dir, check_output_dir
from lego.viz.images import image_grid, save_png

__all__ = ["AVATAR_OWNER", "AVATAR_FILES", "PhotoFit", "choose_face", "fit_photo", "latent_of_fit",
           "fit_picture", "make_avatar"]

AVATAR_OWNER = "lego avatar"
#: What ``make_avatar`` writes into its folder.
AVATAR_FILES = ("fitted.obj", "stylized.obj", "rig.glb", "fit.png", "report.json")
_PICTURE_SIDE = 512  # fit.png's panels are at most this tall


@dataclass
class PhotoFit:
    """A photo's face, found and fitted.

    Attributes:
        image: ``(H, W, 3) uint8`` the photo.
        detections: every face found, most confident first.
        face: the index of the fitted one in ``detections``.
        fit: the landmark fit (:class:`lego.photo.LandmarkFit`).
        seconds: ``{"detect": ..., "fit": ...}``.
    """

    image: np.ndarray
    detections: list[Detection]
    face: int
    fit: LandmarkFit
    seconds: dict[str, float]

    @property
    def detection(self) -> Detection:
        return self.detections[self.face]


def choose_face(detections: list[Detection], face: int | None, what: str = "the photo") -> int:
    """The index of the face to fit: ``face`` if given (0 is the most confident), else 0.

    Raises:
        ValueError: no face was found, or ``face`` is not one of them.
    """
    if not detections:
        raise ValueError(f"no face found in {what}: lego avatar needs a face seen from the front or up to about "
                         "45 degrees turned, at least about 80 pixels tall")
    index = 0 if face is None else int(face)
    if not 0 <= index < len(detections):
        boxes = ", ".join(f"{i}: box {np.round(d.box).astype(int).tolist()} score {d.score:.2f}"
                          for i, d in enumerate(detections))
        raise ValueError(f"--face {face}: {what} has {len(detections)} face(s), numbered by the detector's "
                         f"confidence ({boxes})")
    return index


def fit_photo(image: Any, model: MorphableModel, *, face: int | None = None,
              embedding: LandmarkEmbedding | None = None, settings: FitSettings = FitSettings(),
              what: str = "the photo") -> PhotoFit:
    """Find the faces in ``image`` and fit ``model`` to one (``face``: its index, most confident first).

    Raises:
        ImportError: no ``photo`` extra. ValueError: a bad image, no face, no such face.
    """
    image = check_photo(image, what)
    t0 = time.perf_counter()
    detections = detect_faces(image)
    index = choose_face(detections, face, what)
    t1 = time.perf_counter()
    det = detections[index]
    fit = fit_landmarks(model, det.landmarks, (image.shape[1], image.shape[0]), box_diagonal_px=det.diagonal_px,
                        embedding=embedding, settings=settings)
    seconds = {"detect": t1 - t0, "fit": time.perf_counter() - t1}
    return PhotoFit(image=image, detections=detections, face=index, fit=fit, seconds=seconds)


def latent_of_fit(stylizer: Stylizer, fit: LandmarkFit) -> torch.Tensor:
    """``(1, Z)``: D_S's latent of the fitted coefficients, ``[M_shape(beta); M_exp(psi)]``."""
    with torch.no_grad():
        shape = torch.as_tensor(fit.shape, dtype=torch.float32)[None]
        expression = torch.as_tensor(fit.expression, dtype=torch.float32)[None]
        return stylizer.ds.encode(shape, expression)


def _render_view(verts: np.ndarray, faces: np.ndarray, fit: LandmarkFit, scale: float,
                 window: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The mesh drawn from the photo's camera at ``scale`` times the photo's resolution, cut to ``window``
    (``left, top, right, bottom`` in the scaled photo's pixels): ``(h, w, 3)`` uint8 and ``(h, w)`` coverage."""
    cams, (left, top, _, _) = fit.cameras()
    cams = replace(cams, image_size=max(16, round(cams.image_size * scale)))
    with torch.no_grad():
        out = render(torch.as_tensor(verts, dtype=torch.float32)[None], torch.as_tensor(faces), cams,
                     light=Light(ambient=0.4, diffuse=0.6), albedo=(0.75, 0.72, 0.7))
    x0, y0 = round(left * scale) + window[0], round(top * scale) + window[1]
    crop = (slice(y0, y0 + window[3] - window[1]), slice(x0, x0 + window[2] - window[0]))
    image = np.round(out.image[0, 0].numpy()[crop] ** (1 / 2.2) * 255).astype(np.uint8)
    return image, out.mask[0, 0].numpy()[crop]


def fit_picture(found: PhotoFit, model: MorphableModel, fitted: np.ndarray, stylized: np.ndarray,
                style: str) -> np.ndarray:
    """``fit.png``, three panels around the face: the photo with the face box, the detected (green) and the fitted
    (red) landmarks; the fitted face drawn over the photo from its camera; the stylized face from the same view."""
    from PIL import Image, ImageDraw

    h, w = found.image.shape[:2]
    box = found.detection.box
    half = 1.3 * max(box[2] - box[0], box[3] - box[1])
    cx, cy = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    region = np.array([max(0.0, cx - half), max(0.0, cy - half), min(w, cx + half), min(h, cy + half)])
    # The panels are _PICTURE_SIDE tall (the render at most 2048 pixels square).
    scale = min(_PICTURE_SIDE / (region[3] - region[1]), 2048 / max(h, w))
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    window = tuple(int(v) for v in np.round(region * scale))
    photo = Image.fromarray(found.image).resize(size, Image.Resampling.BILINEAR)
    draw = ImageDraw.Draw(photo)
    draw.rectangle(list(box * scale), outline=(255, 255, 0), width=2)
    dot = 3.0
    for points, colour in ((found.fit.observed_px, (0, 230, 0)), (found.fit.fitted_px, (255, 40, 40))):
        for x, y in points * scale:
            draw.ellipse([x - dot, y - dot, x + dot, y + dot], fill=colour)
    photo = np.asarray(photo)[window[1]:window[3], window[0]:window[2]]
    panels = [photo]
    faces = model.faces.numpy()
    for verts, over in ((fitted, True), (stylized, False)):
        view, mask = _render_view(verts, faces, found.fit, scale, window)
        view, mask = view[: photo.shape[0], : photo.shape[1]], mask[: photo.shape[0], : photo.shape[1], None]
        base = np.asarray(Image.fromarray(photo).resize(view.shape[1::-1])) if over else np.full_like(view, 255)
        panels.append(np.round(mask * view + (1 - mask) * base).astype(np.uint8))
    labels = ["detected (green), fitted (red)", "the fitted face, the photo's view", style]
    return image_grid(panels, labels=labels)


def _report(found: PhotoFit, model: MorphableModel, style: str, embedding: LandmarkEmbedding,
            seconds: dict[str, float]) -> dict[str, Any]:
    fit, det = found.fit, found.detection
    yaw, pitch, roll = fit.yaw_pitch_roll_deg
    names = model.expression_names
    strongest = sorted(((float(v), names[i]) for i, v in enumerate(fit.expression) if v > 0.05), reverse=True)
    return {
        "style": style, "head": model.name, "photo_size": list(fit.image_size),
        "faces_found": [{"box": np.round(d.box, 1).tolist(), "score": round(d.score, 3)} for d in found.detections],
        "face": found.face, "face_box": np.round(det.box, 1).tolist(),
        "reprojection_px": round(fit.reprojection_px, 3), "reprojection_share": round(fit.reprojection_share, 5),
        "worst_landmark_px": round(float(fit.errors_px.max()), 2),
        "turn_deg": {"yaw": round(yaw, 1), "pitch": round(pitch, 1), "roll": round(roll, 1)},
        "focal_px": round(fit.focal_px, 1), "camera_distance_m": round(float(np.linalg.norm(fit.translation)), 3),
        "identity": np.round(fit.shape, 4).tolist(), "expression": np.round(fit.expression, 4).tolist(),
        "strongest_expressions": {n: round(v, 3) for v, n in strongest[:8]},
        "landmarks": embedding.source, "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "files": list(AVATAR_FILES),
    }


def make_avatar(photo: str | PathLike | np.ndarray, style: Any, out: str | PathLike, *,
                stylizer: Stylizer | None = None, head: str = DEFAULT_HEAD, preset: str | None = None,
                face: int | None = None, amplitude: float | None = None,
                settings: FitSettings = FitSettings()) -> dict[str, Any]:
    """Turn the face in ``photo`` (a file or an ``(H, W, 3)`` array) into ``style``; write the folder ``out``.

    Args:
        style: a style name of the head, a D_T file, or a D_T network.
        stylizer: the pipeline (None: ``Stylizer.default(head=head, preset=preset)``).
        face: which face when the photo has several (0: the most confident; None: 0).
        amplitude: each rig target's blend weight (None: the whole shape, 1).
        settings: the landmark fit's weights.

    Returns:
        The report (also ``report.json``; the module docstring).

    Raises:
        ImportError: the ``photo`` extra is missing. FileNotFoundError: no such photo.
        ValueError: a bad or huge image, no face, no such face, a head without 68 landmarks, an unknown
            style, an ``out`` that is not new, empty or an earlier avatar's.
    """
    t0 = time.perf_counter()
    out = Path(out)
    check_output_dir(out, owner=AVATAR_OWNER)
    if amplitude is not None:
        check_coefficients(amplitude, "the amplitude (--amplitude)")
    what = str(photo) if isinstance(photo, (str, PathLike)) else "the photo"
    image = read_photo(photo) if isinstance(photo, (str, PathLike)) else photo
    stylizer = Stylizer.default(head=head, preset=preset) if stylizer is None else stylizer
    model = stylizer.model
    embedding = load_landmark_embedding(stylizer.head, model)
    dt = stylizer.style(style)  # an unknown style fails before the work
    found = fit_photo(image, model, face=face, embedding=embedding, settings=settings, what=what)
    t1 = time.perf_counter()
    z = latent_of_fit(stylizer, found.fit)
    with torch.no_grad():
        fitted = found.fit.vertices(model)
        stylized = dt.deform_template(model, z)[0].numpy()
    amplitude = default_amplitude(model) if amplitude is None else amplitude
    neutral, targets, names = rig_targets(stylizer, dt, z, amplitude=amplitude)
    t2 = time.perf_counter()
    label = str(style) if isinstance(style, (str, PathLike)) else "custom D_T"
    picture = fit_picture(found, model, fitted, stylized, label)
    seconds = {"setup": (t1 - t0) - sum(found.seconds.values()), **found.seconds,
               "stylize": t2 - t1, "picture": time.perf_counter() - t2}
    report = _report(found, model, label, embedding, seconds)
    faces = model.faces.numpy()
    with atomic_dir(out, owner=AVATAR_OWNER) as stage:
        save_mesh(stage / "fitted.obj", fitted, faces)
        save_mesh(stage / "stylized.obj", stylized, faces)
        (stage / "rig.glb").write_bytes(rig_glb(neutral, faces, targets, names))
        save_png(stage / "fit.png", picture)
        (stage / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
