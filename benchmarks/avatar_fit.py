"""The photo path of ``lego avatar`` against a known answer: renders of ICT faces of known coefficients.

Each face (half neutral, half with expressions) is rendered with :func:`lego.photo.renders.render_known_face`
(painted brows, lips and eyes, so dlib reads it as a face) turned by a yaw and a pitch, through a lens of
20, 30 or 45 degrees; the fit guesses the focal length as for any photo. For every render it prints
whether dlib found the face, how far dlib's landmarks lie from the true landmark vertices (inner 51, as a
share of the face box's diagonal), and the face-region error (mm RMS after the best rigid motion,
``lego.metrics.rigid_error_mm``) of:

* the mean face (what knowing nothing gives);
* the fit to the **true** projected landmarks (the fit's own error: no detector; ``EXACT_LANDMARKS``);
* the fit to dlib's landmarks through the calibrated embedding (``lego avatar``), and through the model's
  own ``multipie_NN`` vertices (what the calibration buys).

The evaluation faces (seed 2024) are neither the calibration's (seed 7) nor the weight sweep's (seed 11).

    python benchmarks/avatar_fit.py [--faces 12]      # the table above, then the astronaut
    python benchmarks/avatar_fit.py --sweep           # the fit weights on the sweep's faces
    python benchmarks/avatar_fit.py --calibrate [FILE]   # rebuild data/ict/photo_landmarks.json
    python benchmarks/avatar_fit.py --sample-photo [FILE]   # rebuild data/photos/astronaut.jpg (scikit-image's)
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from lego.assets import HEADS, load_landmark_embedding, load_model
from lego.metrics import rigid_error_mm, rigid_residuals
from lego.photo import FitSettings, LandmarkEmbedding, detect_faces, fit_landmarks
from lego.photo.calibrate import calibrate_embedding
from lego.photo.fit import EXACT_LANDMARKS, project
from lego.photo.renders import render_known_face
from lego.utils import data_root

POSES = ((0, 0), (20, 5), (-20, -5), (35, 0), (-35, 5), (10, -10))
LENSES = (20.0, 30.0, 45.0)


def depth_share(model, verts: np.ndarray, truth: np.ndarray, rotation: np.ndarray) -> tuple[float, float]:
    """The face-region error after the best rigid motion, split (mm RMS) into the image plane's two axes together
    and the camera's line of sight: what 68 landmarks see and what they do not."""
    residual = rigid_residuals(model, verts, truth) @ rotation.T  # in the camera's axes
    return (float(1000 * np.sqrt(np.mean(np.sum(residual[:, :2] ** 2, 1)))),
            float(1000 * np.sqrt(np.mean(residual[:, 2] ** 2))))


def known_faces(model, n: int, seed: int, expression_std: float = 0.7):
    gen = torch.Generator().manual_seed(seed)
    shape, expression = model.sample_coefficients(n, generator=gen, expression_std=expression_std)
    expression[: n // 2] = 0
    for i in range(n):
        yaw, pitch = POSES[i % len(POSES)]
        fov = LENSES[i % len(LENSES)]
        yield i, (yaw, pitch, fov), render_known_face(model, shape[i].numpy(), expression[i].numpy(), yaw_deg=yaw,
                                                     pitch_deg=pitch, fov_deg=fov)


def evaluate(model, n: int, seed: int) -> None:
    calibrated = load_landmark_embedding("ict", model)
    vertices = LandmarkEmbedding.from_vertices(model)
    true_ids = vertices.corners[:, 0]
    print(f"{'face':>4} {'yaw':>4} {'pitch':>5} {'lens':>4} | {'dlib':>5} {'share':>6} | {'mean':>5} {'true lm':>7} "
          f"{'dlib':>5} {'dlib, vertices':>14} | {'reproj':>6}")
    rows = []
    for i, (yaw, pitch, fov), photo in known_faces(model, n, seed):
        true_px = project(photo.verts[true_ids], photo.rotation, photo.translation, photo.focal_px, photo.image_size)
        mean = rigid_error_mm(model, model.v_template.numpy(), photo.verts)
        own = fit_landmarks(model, true_px, photo.image_size, settings=EXACT_LANDMARKS)
        true_err = rigid_error_mm(model, own.vertices(model), photo.verts)
        found = detect_faces(photo.image)
        if not found:
            rows.append((i, mean, true_err) + (np.nan,) * 10)
            print(f"{i:4d} {yaw:4d} {pitch:5d} {fov:4.0f} | {'none':>5} {'':>6} | {mean:5.2f} {true_err:7.2f}")
            continue
        det = found[0]
        inner = np.sqrt(np.mean(np.sum((det.landmarks[17:] - true_px[17:]) ** 2, 1))) / det.diagonal_px
        errs = []
        for emb in (calibrated, vertices):
            fit = fit_landmarks(model, det.landmarks, photo.image_size, box_diagonal_px=det.diagonal_px, embedding=emb)
            errs.append((rigid_error_mm(model, fit.vertices(model), photo.verts), fit.reprojection_share))
            if emb is calibrated:
                split = depth_share(model, fit.vertices(model), photo.verts, photo.rotation)
        rows.append((i, mean, true_err, errs[0][0], errs[1][0], inner, errs[0][1], *split,
                     *depth_share(model, own.vertices(model), photo.verts, photo.rotation),
                     *depth_share(model, model.v_template.numpy(), photo.verts, photo.rotation)))
        print(f"{i:4d} {yaw:4d} {pitch:5d} {fov:4.0f} | {'found':>5} {inner:6.1%} | {mean:5.2f} {true_err:7.2f} "
              f"{errs[0][0]:5.2f} {errs[1][0]:14.2f} | {errs[0][1]:6.2%}")
    a = np.array(rows, dtype=float)
    found = ~np.isnan(a[:, 3])
    half = n // 2
    print(f"dlib found {found.sum()} of {n} faces")
    for label, sel in (("all", slice(None)), ("neutral", slice(0, half)), ("with expressions", slice(half, None))):
        b = a[sel]
        ok = ~np.isnan(b[:, 3])
        print(f"{label:>16}: mean face {b[:, 1].mean():.2f} mm; fit to the true landmarks {b[:, 2].mean():.2f} mm "
              f"(worst {b[:, 2].max():.2f}); to dlib's {np.mean(b[ok, 3]):.2f} mm (worst {np.max(b[ok, 3]):.2f}), "
              f"through the model's vertices {np.mean(b[ok, 4]):.2f} mm; dlib's inner landmarks "
              f"{np.mean(b[ok, 5]):.1%} of the box from the true ones; reprojection {np.mean(b[ok, 6]):.2%}")
        print(f"{'':>16}  in the image plane / along the line of sight (mm RMS): mean face "
              f"{np.mean(b[ok, 11]):.2f} / {np.mean(b[ok, 12]):.2f}, true landmarks {np.mean(b[ok, 9]):.2f} / "
              f"{np.mean(b[ok, 10]):.2f}, dlib's {np.mean(b[ok, 7]):.2f} / {np.mean(b[ok, 8]):.2f}")


def sweep(model, n: int = 12, seed: int = 11) -> None:
    emb = load_landmark_embedding("ict", model)
    cases = [(p, detect_faces(p.image)) for _, _, p in known_faces(model, n, seed)]
    cases = [(p, d[0]) for p, d in cases if d]
    print(f"{len(cases)} faces; mean face {np.mean([rigid_error_mm(model, model.v_template.numpy(), p.verts) for p, _ in cases]):.2f} mm")
    grid = [(wi, we, robust) for robust in (False, True)
            for wi, we in ((1e-4, 1e-4), (1e-3, 1e-3), (1e-3, 3e-3), (3e-3, 3e-3), (3e-3, 1e-2), (1e-2, 1e-2))]
    for wi, we, robust in grid:
        st = FitSettings(identity_weight=wi, expression_weight=we, robust=robust)
        errs = [rigid_error_mm(model, fit_landmarks(model, d.landmarks, p.image_size, box_diagonal_px=d.diagonal_px,
                                                    embedding=emb, settings=st).vertices(model), p.verts)
                for p, d in cases]
        print(f"identity_weight {wi:g}, expression_weight {we:g}, robust {robust}: {np.mean(errs):.2f} mm "
              f"(neutral {np.mean(errs[: len(errs) // 2]):.2f}, with expressions {np.mean(errs[len(errs) // 2:]):.2f})")


def astronaut() -> None:
    from skimage import data

    from lego.avatar import make_avatar

    with tempfile.TemporaryDirectory() as tmp:
        make_avatar(data.astronaut(), "goblin", Path(tmp) / "warm")  # loads the networks and dlib once
        t0 = time.perf_counter()
        report = make_avatar(data.astronaut(), "goblin", Path(tmp) / "astronaut")
        seconds = time.perf_counter() - t0
    print(f"astronaut: {len(report['faces_found'])} face(s) found (scores "
          f"{', '.join(str(f['score']) for f in report['faces_found'])}); reprojection {report['reprojection_px']:.2f} px "
          f"= {report['reprojection_share']:.2%} of the face box; turn {report['turn_deg']}; make_avatar {seconds:.1f} s "
          f"(after a first call), stages {report['seconds']}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--faces", type=int, default=12)
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument("--sweep", action="store_true")
    p.add_argument("--calibrate", nargs="?", const=str(HEADS["ict"].folder() / HEADS["ict"].photo_landmarks))
    p.add_argument("--sample-photo", nargs="?", const=str(data_root() / "photos" / "astronaut.jpg"))
    args = p.parse_args()
    if args.sample_photo:
        from PIL import Image
        from skimage import data

        Image.fromarray(data.astronaut()).save(args.sample_photo, quality=92)
        print(f"wrote {args.sample_photo}")
        return
    model = load_model("ict")
    if args.calibrate:
        emb, report = calibrate_embedding(model)
        emb.save(args.calibrate, extra={"calibration": report})
        print(f"wrote {args.calibrate}: dlib found {report['found']} of {report['renders']} faces; the landmarks moved "
              f"{np.mean(report['moved_mm'][17:]):.1f} mm on average from the model's vertices")
        return
    if args.sweep:
        sweep(model)
        return
    evaluate(model, args.faces, args.seed)
    astronaut()


if __name__ == "__main__":
    main()
