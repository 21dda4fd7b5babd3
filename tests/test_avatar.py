"""The photo path: the landmark fit of the ICT head (against known faces), its landmark embedding, dlib's
faces on the shipped astronaut and on renders, and ``lego avatar`` end to end with its refusals."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from PIL import Image

from lego.assets import load_landmark_embedding, load_model
from lego.metrics import rigid_error_mm
from lego.photo import FitSettings, LandmarkEmbedding, fit_landmarks, landmark_vertices
from lego.photo.detect import check_photo, photo_models_available, read_photo
from lego.photo.fit import EXACT_LANDMARKS, _Problem, project
from lego.render import look_at
from lego.utils import data_root

ASTRONAUT = data_root() / "photos" / "astronaut.jpg"


@pytest.fixture(scope="module")
def ict():
    return load_model("ict")


@pytest.fixture(scope="module")
def dlib_models():
    """dlib and its 68-point model, or a failure saying how to install them (skip only with LEGO_SKIP_PHOTO=1)."""
    if os.environ.get("LEGO_SKIP_PHOTO") == "1":
        pytest.skip("LEGO_SKIP_PHOTO=1")
    if not photo_models_available():
        pytest.fail("the photo extra is not installed: `pip install -e '.[photo]'`, or set LEGO_SKIP_PHOTO=1")


def known_face(model, seed: int, yaw_deg: float = 15.0, expression: bool = True):
    gen = torch.Generator().manual_seed(seed)
    shape, psi = model.sample_coefficients(1, generator=gen, expression_std=0.6 if expression else 0.0)
    with torch.no_grad():
        verts = model(shape, psi)[0].numpy()
    yaw = np.radians(yaw_deg)
    cams = look_at(torch.tensor([0.6 * np.sin(yaw), 0.05, 0.6 * np.cos(yaw)]), torch.tensor([0.0, 0.0, 0.05]),
                   fov_deg=30.0, image_size=512)
    return verts, cams.R.numpy(), cams.T.numpy(), float(cams.focal_px)


def test_the_fit_recovers_a_known_face_from_its_true_landmarks(ict):
    ids = landmark_vertices(ict)
    for seed, yaw in ((1, 15.0), (2, -25.0)):
        verts, rot, trans, focal = known_face(ict, seed, yaw)
        px = project(verts[ids], rot, trans, focal, (512, 512))
        fit = fit_landmarks(ict, px, (512, 512), settings=EXACT_LANDMARKS)
        mean = rigid_error_mm(ict, ict.v_template.numpy(), verts)
        err = rigid_error_mm(ict, fit.vertices(ict), verts)
        assert err < 3.0 and err < 0.5 * mean, (seed, err, mean)
        assert fit.reprojection_px < 0.5
        # The camera swung toward the face's left (+x): the face turns toward the viewer's left.
        assert abs(fit.yaw_pitch_roll_deg[0] + yaw) < 6
        assert np.all((fit.expression >= 0) & (fit.expression <= 1))


def test_the_prior_keeps_a_fit_to_noisy_landmarks_near_the_face(ict):
    verts, rot, trans, focal = known_face(ict, 3, 10.0)
    px = project(verts[landmark_vertices(ict)], rot, trans, focal, (512, 512))
    noisy = px + np.random.default_rng(0).normal(scale=4.0, size=px.shape)  # about 2 % of the face box
    weak = fit_landmarks(ict, noisy, (512, 512), settings=FitSettings(identity_weight=1e-6, expression_weight=1e-6))
    default = fit_landmarks(ict, noisy, (512, 512))
    err_weak = rigid_error_mm(ict, weak.vertices(ict), verts)
    err_default = rigid_error_mm(ict, default.vertices(ict), verts)
    assert err_default < err_weak  # the weak prior bends the face to the noise
    assert np.abs(default.shape).max() < np.abs(weak.shape).max()


def test_the_jacobian_matches_finite_differences(ict):
    verts, rot, trans, focal = known_face(ict, 4)
    emb = load_landmark_embedding("ict", ict)
    obs = project(emb.points(verts), rot, trans, focal, (512, 512)) + 3.0
    problem = _Problem(ict, emb, obs, np.full(68, 1 / 200.0 ** 2), rot, focal, (512, 512), FitSettings(), True)
    rng = np.random.default_rng(1)
    x = np.r_[np.zeros(3), trans, rng.normal(scale=0.5, size=ict.n_shape), rng.uniform(0, 0.5, ict.n_expr)]
    jac = problem.jacobian(x)
    h = 1e-6
    for j in (0, 1, 2, 3, 5, 6, 20, 6 + ict.n_shape, 6 + ict.n_shape + 30):
        step = np.zeros_like(x)
        step[j] = h
        numeric = (problem.residuals(x + step) - problem.residuals(x - step)) / (2 * h)
        assert np.allclose(jac[:, j], numeric, rtol=1e-4, atol=1e-6 * np.abs(numeric).max()), j


def test_fit_inputs_are_checked(ict):
    good = np.random.default_rng(0).uniform(100, 300, size=(68, 2))
    with pytest.raises(ValueError, match=r"\(68, 2\)"):
        fit_landmarks(ict, good[:60], (512, 512))
    bad = good.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        fit_landmarks(ict, bad, (512, 512))
    with pytest.raises(ValueError, match="too small"):
        fit_landmarks(ict, np.full((68, 2), 50.0) + np.random.default_rng(0).uniform(0, 3, (68, 2)), (512, 512))
    with pytest.raises(ValueError, match="68-point landmarks.*ICT"):
        fit_landmarks(load_model("tiny"), good, (512, 512))
    with pytest.raises(ValueError, match="iterations"):
        FitSettings(iterations=0)


def test_the_shipped_embedding_and_its_file_format(ict, tmp_path):
    emb = load_landmark_embedding("ict", ict)
    assert "calibrated" in emb.source
    own = LandmarkEmbedding.from_vertices(ict)
    v = ict.v_template.numpy()
    moved = np.linalg.norm(emb.points(v) - own.points(v), axis=1) * 1000
    # The contour keeps its vertices (it slides): integer ids, one weight each. Exact by construction: the
    # calibration copies the contour's rows of LandmarkEmbedding.from_vertices, whose other weights are literal 0.
    assert np.array_equal(emb.corners[:17, 0], own.corners[:17, 0]) and np.all(emb.weights[:17, 1:] == 0)
    assert 1 < moved[17:].mean() < 10  # the detector's points are millimetres from ICT's vertices
    path = emb.save(tmp_path / "e.json")
    back = LandmarkEmbedding.load(path)
    assert np.array_equal(back.corners, emb.corners) and np.allclose(back.weights, emb.weights, atol=1e-6)
    with pytest.raises(ValueError, match="another head"):
        back.check(load_model("tiny"))
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a landmark embedding"):
        LandmarkEmbedding.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="68-point"):
        load_landmark_embedding("tiny")


def test_photos_are_checked(tmp_path):
    (tmp_path / "notes.jpg").write_text("not an image")
    with pytest.raises(ValueError, match="not an image"):
        read_photo(tmp_path / "notes.jpg")
    with pytest.raises(FileNotFoundError):
        read_photo(tmp_path / "missing.png")
    Image.new("1", (8000, 7000)).save(tmp_path / "huge.png")  # small on disk, 56 megapixels
    with pytest.raises(ValueError, match="larger than"):
        read_photo(tmp_path / "huge.png")
    with pytest.raises(ValueError, match="at least 32x32"):
        check_photo(np.zeros((10, 10, 3), np.uint8))
    assert check_photo(np.zeros((40, 50))).shape == (40, 50, 3)
    assert read_photo(ASTRONAUT).shape == (512, 512, 3)


def test_dlib_finds_the_astronaut_and_a_render_of_a_known_face(ict, dlib_models):
    from lego.photo import detect_faces
    from lego.photo.renders import render_known_face

    faces = detect_faces(read_photo(ASTRONAUT))
    assert faces and faces[0].score > 0.5
    x0, y0, x1, y1 = faces[0].box
    assert 150 < x0 < x1 < 300 and 50 < y0 < y1 < 200  # her face, not the patch on her suit
    assert all(a.score >= b.score for a, b in zip(faces, faces[1:]))
    gen = torch.Generator().manual_seed(5)
    shape, psi = ict.sample_coefficients(1, generator=gen, expression_std=0.0)
    photo = render_known_face(ict, shape[0].numpy(), psi[0].numpy(), yaw_deg=10.0)
    found = detect_faces(photo.image)
    assert len(found) == 1
    fit = fit_landmarks(ict, found[0].landmarks, photo.image_size, box_diagonal_px=found[0].diagonal_px,
                        embedding=load_landmark_embedding("ict", ict))
    assert fit.reprojection_share < 0.03
    assert rigid_error_mm(ict, fit.vertices(ict), photo.verts) < 8.0  # detector-limited (benchmarks/avatar_fit.py)


def test_calibration_finds_where_the_detector_points_lie(ict, dlib_models):
    from lego.photo.calibrate import calibrate_embedding

    emb, report = calibrate_embedding(ict, faces=4, seed=3)
    assert report["found"] >= 3
    shipped = load_landmark_embedding("ict", ict)
    v = ict.v_template.numpy()
    # Four faces land within a few millimetres of the shipped calibration's 24.
    assert np.median(np.linalg.norm(emb.points(v) - shipped.points(v), axis=1)[17:]) * 1000 < 4.0


def test_lego_avatar_writes_a_stylized_rigged_face(tmp_path, dlib_models, capsys):
    from lego.cli import main
    from lego.export import read_rig_glb
    from lego.mesh import load_mesh

    out = tmp_path / "astronaut"
    assert main(["avatar", str(ASTRONAUT), "--style", "goblin", "--out", str(out)]) == 0
    assert "face(s) found" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["reprojection_share"] <= 0.03 and report["reprojection_px"] > 0
    assert report["face"] == 0 and len(report["faces_found"]) >= 1
    model = load_model("ict")
    fitted, stylized = load_mesh(out / "fitted.obj"), load_mesh(out / "stylized.obj")
    assert fitted.verts.shape == stylized.verts.shape == (model.n_verts, 3)
    style_mm = 1000 * np.sqrt(np.mean(np.sum((stylized.verts - fitted.verts) ** 2, 1)))
    assert style_mm > 1.0  # the goblin changed the face
    rig = read_rig_glb(out / "rig.glb")
    assert list(rig["targets"]) == list(model.expression_names)
    assert rig["neutral"].shape == (model.n_verts, 3)
    jaw = np.linalg.norm(rig["targets"]["jawOpen"] - rig["neutral"], axis=1)
    assert jaw.max() > 0.005  # the stylized jaw opens by millimetres
    picture = np.asarray(Image.open(out / "fit.png"))
    assert picture.shape[1] > 2.5 * picture.shape[0] > 0  # three panels side by side
    # An earlier avatar's folder is replaced; the user's own folder and a missing face are refused.
    assert main(["avatar", str(ASTRONAUT), "--style", "elf", "--out", str(out)]) == 0
    assert json.loads((out / "report.json").read_text())["style"] == "elf"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("mine")
    assert main(["avatar", str(ASTRONAUT), "--style", "elf", "--out", str(mine)]) == 2
    assert (mine / "keep.txt").read_text() == "mine"
    capsys.readouterr()
    assert main(["avatar", str(ASTRONAUT), "--style", "elf", "--face", "9", "--out", str(tmp_path / "x")]) == 2
    assert f"has {len(report['faces_found'])} face(s)" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_lego_avatar_refuses_what_it_cannot_fit(tmp_path, dlib_models, capsys):
    from lego.cli import main

    Image.new("RGB", (256, 256), (128, 128, 128)).save(tmp_path / "grey.png")
    assert main(["avatar", str(tmp_path / "grey.png"), "--style", "goblin", "--out", str(tmp_path / "a")]) == 2
    assert "no face found" in capsys.readouterr().err
    (tmp_path / "text.png").write_text("hello")
    assert main(["avatar", str(tmp_path / "text.png"), "--style", "goblin", "--out", str(tmp_path / "b")]) == 2
    assert "not an image" in capsys.readouterr().err
    assert main(["avatar", str(ASTRONAUT), "--style", "goblin", "--model", "tiny", "--out", str(tmp_path / "c")]) == 2
    assert "68-point landmarks" in capsys.readouterr().err
    assert main(["avatar", str(ASTRONAUT), "--style", "nosuch", "--out", str(tmp_path / "d")]) == 2
    assert "unknown style" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in "abcd")
