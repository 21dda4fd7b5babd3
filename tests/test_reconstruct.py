"""``lego reconstruct`` and ``--align``: a face fitted by the model, written back in the input's frame and units."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from lego.assets import load_model
from lego.cli import main
from lego.commands.reconstruct import run_reconstruct
from lego.mage import align_to_template
from lego.mage.align import MIN_SPAN
from lego.mesh import load_mesh, save_mesh
from lego.metrics import held_out_coefficients


@pytest.fixture(scope="module")
def face(head):
    """An unseen face of the tiny head with an expression: ``(verts (N, 3) m, faces)``."""
    beta, psi = head.sample_coefficients(1, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        return head(beta, psi)[0].numpy().astype(np.float64), head.faces.numpy()


def _surface_rms(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> float:
    _, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(verts, faces, process=False), points)
    return float(np.sqrt(np.mean(dist ** 2)))


def test_a_face_turned_20_degrees_is_aligned_not_just_reported_aligned(head, face):
    verts, _ = face
    r = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    fit = align_to_template(100 * verts @ r.T + np.array([3.0, -5.0, 10.0]), head)  # centimetres, turned
    # Matched to the template alone this came back turned 4.6 degrees with 7 mm left, "converged".
    assert abs(fit.rotation_degrees - 20.0) < 0.5 and abs(fit.scale - 0.01) < 1e-4
    assert fit.rms < 5e-4 and np.sqrt(((fit.verts - verts) ** 2).sum(1).mean()) < 5e-4
    back = fit.to_input(fit.verts)
    assert np.abs(back - (100 * verts @ r.T + np.array([3.0, -5.0, 10.0]))).max() < 1e-9  # the exact inverse
    assert "rotation 20.0 deg" in fit.summary()


def test_reconstruct_fits_the_face_in_the_template_topology(head, face, tmp_path):
    verts, faces = face
    src = save_mesh(tmp_path / "face.obj", verts, faces)
    report = run_reconstruct(src, tmp_path / "fit.obj", model="tiny")
    out = load_mesh(tmp_path / "fit.obj")
    assert out.verts.shape == (head.n_verts, 3) and report["topology"] == "template"
    assert _surface_rms(out.verts, verts, faces) < 1e-3  # D_S of MAGE's refined latent: within a millimetre
    assert "alignment" not in report


def test_reconstruct_with_align_writes_back_in_the_input_frame_and_units(head, face, tmp_path, capsys):
    verts, faces = face
    r = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    given = 100 * verts @ r.T + np.array([3.0, -5.0, 10.0])  # centimetres, turned, shifted
    src = save_mesh(tmp_path / "face_cm.obj", given, faces)
    out = tmp_path / "fit_cm.obj"
    assert main(["reconstruct", str(src), "--align", "--model", "tiny", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "rotation 20.0 deg" in printed and "input's frame and units" in printed
    inliers = re.search(r"(\d+) % of the points within 2 mm", printed)
    assert inliers and int(inliers.group(1)) >= 95  # a whole face, aligned: nearly every point fits
    assert _surface_rms(load_mesh(out).verts, given, faces) < 0.1  # centimetres: within a millimetre
    # stylize --align lands in the input's frame too, in both topologies
    for topology in ("template", "input"):
        styled = tmp_path / f"goblin_{topology}.obj"
        assert main(["stylize", str(src), "--style", "goblin", "--align", "--model", "tiny", "--topology",
                     topology, "--out", str(styled)]) == 0
        moved = load_mesh(styled).verts
        assert np.abs(moved.mean(0) - given.mean(0)).max() < 3.0 and 10 < np.ptp(moved[:, 1]) < 60  # cm, on it
    assert main(["reconstruct", str(src), "--model", "tiny", "--out", str(tmp_path / "x.obj")]) == 2
    assert "align" in capsys.readouterr().err and not (tmp_path / "x.obj").exists()
    # A fit that fails its check after --align puts the doubt on the alignment (forced here by a tiny bound).
    assert main(["reconstruct", str(src), "--align", "--model", "tiny", "--out", str(tmp_path / "y.obj"),
                 "--max-fit-mm", "0.001"]) == 2
    err = capsys.readouterr().err
    assert "--align aligned to the template: scale" in err and "the alignment is likely wrong" in err


def _mask(head, verts, faces):
    """The face region of ``verts`` alone, as a scan's mask would be, with the old-to-new vertex map."""
    from lego.remesh import crop

    keep = np.zeros(len(verts), bool)
    keep[head.regions["face"].numpy()] = True
    mv, mf = crop(verts, faces, keep)[:2]
    new = -np.ones(len(verts), int)
    new[np.flatnonzero(keep)] = np.arange(keep.sum())
    return mv, mf, new


def test_landmarks_place_a_face_mask_that_the_search_puts_on_another_part_of_the_head(head, face):
    verts, faces = face
    mv, mf, new = _mask(head, verts, faces)
    r = Rotation.from_euler("xyz", [150, 40, 10], degrees=True).as_matrix()
    given = 1000 * mv @ r.T + np.array([40.0, 1500.0, -20.0])  # millimetres, turned, far off
    names = ("nose_tip", "left_eye", "right_eye", "mouth", "chin")
    landmarks = {n: int(new[head.landmarks[n]]) for n in names}
    fit = align_to_template(given, head, faces=mf, landmarks=landmarks)
    err = float(np.sqrt(((fit.verts - mv) ** 2).sum(1).mean()))
    assert fit.converged and err < 1e-3 and fit.landmark_rms < 3e-3  # within a millimetre of where it belongs
    assert "landmarks" in fit.summary()
    # Points work as well as vertex indices; the face's own left and right swapped are refused.
    points = {n: given[i].tolist() for n, i in landmarks.items()}
    assert np.allclose(align_to_template(given, head, landmarks=points).verts, fit.verts, atol=1e-6)
    swapped = {**landmarks, "left_eye": landmarks["right_eye"], "right_eye": landmarks["left_eye"]}
    assert not align_to_template(given, head, landmarks=swapped).converged


def test_bad_landmarks_are_refused_before_any_work(head, face, tmp_path, capsys):
    import json

    verts, faces = face
    src = save_mesh(tmp_path / "face.obj", 1000 * verts, faces)
    cases = {"two.json": ({"nose_tip": 1, "chin": 2}, "at least 3"),
             "name.json": ({"nose_tip": 1, "chin": 2, "eyebrow": 3}, "not a landmark"),
             "index.json": ({"nose_tip": 1, "chin": 2, "mouth": 10 ** 6}, "outside the input"),
             "point.json": ({"nose_tip": 1, "chin": 2, "mouth": [1, 2]}, "3 finite coordinates"),
             "list.json": ([1, 2, 3], "an object of landmark names")}
    for name, (data, message) in cases.items():
        (tmp_path / name).write_text(json.dumps(data))
        out = tmp_path / f"{name}.obj"
        assert main(["reconstruct", str(src), "--landmarks", str(tmp_path / name), "--model", "tiny",
                     "--out", str(out)]) == 2
        assert message in capsys.readouterr().err and not out.exists()
    (tmp_path / "bad.json").write_text("{nose")
    assert main(["reconstruct", str(src), "--landmarks", str(tmp_path / "bad.json"), "--model", "tiny",
                 "--out", str(tmp_path / "b.obj")]) == 2
    assert "not JSON" in capsys.readouterr().err


def test_reconstruct_from_landmarks_writes_the_mask_back_in_its_frame(head, face, tmp_path, capsys):
    import json

    verts, faces = face
    mv, mf, new = _mask(head, verts, faces)
    r = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    given = 100 * mv @ r.T + np.array([3.0, -5.0, 10.0])  # centimetres, lying on its back
    src = save_mesh(tmp_path / "mask.obj", given, mf)
    lm = tmp_path / "landmarks.json"
    lm.write_text(json.dumps({n: int(new[head.landmarks[n]]) for n in ("nose_tip", "left_eye", "right_eye", "mouth")}))
    out = tmp_path / "fit.obj"
    assert main(["reconstruct", str(src), "--landmarks", str(lm), "--model", "tiny", "--topology", "input",
                 "--out", str(out)]) == 0
    assert "landmarks" in capsys.readouterr().out
    assert np.sqrt(((load_mesh(out).verts - given) ** 2).sum(1).mean()) < 0.1  # cm: within a millimetre


def test_align_refuses_a_mask_it_cannot_place_and_points_to_landmarks(head, face, tmp_path, capsys):
    verts, faces = face
    whole = align_to_template(100 * verts, head)
    assert whole.doubt is None and whole.inliers > 0.95 and whole.runner_up_ratio > 2.0
    mv, mf, _ = _mask(head, verts, faces)
    r = Rotation.from_euler("xyz", [90, 40, 10], degrees=True).as_matrix()
    given = 100 * mv @ r.T
    fit = align_to_template(given, head)
    # The search puts the mask on another part of the head and converges; what it reports shows the doubt.
    assert fit.doubt is not None and (fit.inliers < 0.8 or fit.runner_up_ratio < 2.0)
    src = save_mesh(tmp_path / "mask.obj", given, mf)
    out = tmp_path / "fit.obj"
    assert main(["reconstruct", str(src), "--align", "--model", "tiny", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--landmarks" in err and "may be wrong" in err and not out.exists()


def test_align_doubts_a_mask_it_shrank_onto_another_part_of_the_head():
    # Measured by benchmarks/align_confusion.py: an ICT face mask turned 180 degrees about y, in
    # centimetres, was accepted shrunk to 0.3 of its size on the scalp, 62 mm from where it belongs.
    model = load_model("ict")
    face = model(*held_out_coefficients(model, 1, expression_std=0.0)).detach().double().numpy()[0]
    mask = face[model.regions["face"].numpy()]
    turn = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    fit = align_to_template(100 * (mask - mask.mean(0)) @ turn.T + np.array([10.0, -20.0, 5.0]), model)
    assert fit.span < MIN_SPAN and "span" in fit.doubt
    whole = align_to_template(100 * face, model)
    assert whole.doubt is None and whole.span > 1.0


@pytest.mark.parametrize("axis, angle", [("x", 180), ("y", 90), ("z", 135)])
def test_align_finds_a_turned_head_and_never_accepts_a_mask_wrong(head, axis, angle):
    # benchmarks/align_confusion.py's invariant on a few of its cases: whole heads found, masks found or refused.
    face = head(*held_out_coefficients(head, 1, expression_std=0.0)).detach().double().numpy()[0]
    turn = Rotation.from_euler(axis, angle, degrees=True).as_matrix()
    for points, required in ((face, True), (face[head.regions["face"].numpy()], False)):
        fit = align_to_template(1000 * (points - points.mean(0)) @ turn.T + np.array([50.0, -80.0, 20.0]), head)
        accepted = fit.converged and fit.doubt is None
        error_mm = float(np.sqrt(((fit.verts - points) ** 2).sum(1).mean())) * 1000
        assert accepted or not required, f"the whole head turned {angle} degrees about {axis}: {fit.doubt}"
        assert not accepted or error_mm < 3.0, f"accepted {error_mm:.1f} mm from where it belongs"
