"""``lego reconstruct`` and ``--align``: a face fitted by the model, written back in the input's frame and units."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from lego.cli import main
from lego.commands.reconstruct import run_reconstruct
from lego.mage import align_to_template
from lego.mesh import load_mesh, save_mesh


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
