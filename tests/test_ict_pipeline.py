"""The main job on the ICT head: its shipped D_S, MAGE and styles, end to end on real faces."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from lego.assets import DEFAULT_HEAD, head_files, load_ds, load_model
from lego.cli import main
from lego.mesh import load_mesh, save_mesh
from lego.metrics import held_out_coefficients
from lego.remesh import decimate
from lego.styles import STYLES, apply_style
from lego.stylize import Stylizer


@pytest.fixture(scope="module")
def ict_stylizer():
    return Stylizer.default(head="ict")


@pytest.fixture(scope="module")
def real_face(ict_stylizer):
    """An unseen ICT face with an expression: ``(verts (N, 3) m float64, faces)``."""
    model = ict_stylizer.model
    beta, psi = held_out_coefficients(model, 1, seed=4242, expression_std=1.0)
    with torch.no_grad():
        return model(beta, psi)[0].double().numpy(), model.faces.numpy()


def _surface_rms_mm(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> float:
    _, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(verts, faces, process=False), points)
    return float(np.sqrt(np.mean(dist ** 2)) * 1000)


def test_the_main_job_runs_on_the_ict_head_by_default():
    assert DEFAULT_HEAD == "ict"
    entry = head_files("ict")
    for path in (entry.model_path, entry.ds_path(), entry.mage_path, *(entry.dt_path(s, "auto") for s in STYLES)):
        assert path.is_file(), path
    for style in STYLES:  # LeGO's own losses at CPU size ship too (lego finetune --model ict --preset tiny)
        assert entry.dt_path(style, "tiny").is_file(), style
    assert Stylizer.default(head="ict", preset="tiny").style("goblin").cfg == load_ds("ict").cfg
    total = sum(p.stat().st_size for p in entry.folder().rglob("*") if p.is_file())
    assert total < 20e6, f"data/ict/ holds {total / 1e6:.1f} MB"  # the repository stays small


def test_ds_reconstructs_real_faces_on_the_face_region():
    model, ds = load_model("ict"), load_ds("ict")
    beta, psi = held_out_coefficients(model, 32, expression_std=1.0)  # the benchmark's faces
    with torch.no_grad():
        err = (ds.deform_template(model, ds.encode(beta, psi)) - model(beta, psi))[:, model.regions["face"]]
    # Metres. benchmarks/ict_head.py measured 1.15 mm on 32 such faces (0.61 mm neutral): the mouth and the
    # eyes hold most of it, and the goal of 0.5 mm is not met yet (README, "Real faces").
    assert float(err.norm(dim=-1).square().mean().sqrt()) < 1.3e-3


def test_reconstruct_of_a_decimated_real_face_lands_on_it(real_face, tmp_path):
    verts, faces = real_face
    dv, df = decimate(verts, faces, vertex_count=2000)  # foreign triangles, vertices off the true surface
    src = save_mesh(tmp_path / "face2k.obj", dv, df)
    assert main(["reconstruct", str(src), "--out", str(tmp_path / "fit.obj")]) == 0
    fit = load_mesh(tmp_path / "fit.obj").verts
    face = load_model("ict").regions["face"].numpy()
    assert len(fit) == 5268 and _surface_rms_mm(fit[face], verts, faces) < 1.5
    # The same face in centimetres, turned 20 degrees: --align, and the fit comes back in those units.
    r = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    given = 100 * verts @ r.T + np.array([3.0, -5.0, 10.0])
    src = save_mesh(tmp_path / "face_cm.ply", given, faces)
    assert main(["reconstruct", str(src), "--align", "--out", str(tmp_path / "fit_cm.obj")]) == 0
    fit_cm = load_mesh(tmp_path / "fit_cm.obj").verts
    assert _surface_rms_mm(fit_cm[face], given, faces) / 100 < 2.0  # centimetres, so /100 for mm


def test_every_style_reads_on_a_real_face(ict_stylizer, real_face):
    verts, _ = real_face
    model = ict_stylizer.model
    z = ict_stylizer.encode(verts, model.faces.numpy())
    base = ict_stylizer.reconstruct(None, z=z).verts
    truth = apply_style("goblin", model, torch.as_tensor(verts, dtype=torch.float32)).numpy()
    for name in STYLES:
        styled = ict_stylizer.stylize(None, name, z=z).verts
        moved = np.sqrt(((styled - base) ** 2).sum(1).mean()) * 1000
        assert moved > 3.0, (name, moved)  # millimetres RMS over the head: a style one sees
    goblin = ict_stylizer.stylize(None, "goblin", z=z).verts
    tip = model.landmarks["nose_tip"]
    # A long nose: measured 49 mm forward at the tip where the truth goes 60 (the style's hardest point).
    assert goblin[tip, 2] - base[tip, 2] > 0.03 and abs(goblin[tip, 2] - truth[tip, 2]) < 0.02


def test_the_ict_rig_carries_arkit_targets_and_no_extra_jaw(ict_stylizer, real_face, tmp_path):
    verts, faces = real_face
    src = save_mesh(tmp_path / "face.obj", verts, faces)
    assert main(["export-rig", str(src), "--style", "elf", "--out", str(tmp_path / "rig")]) == 0
    rig = json.loads((tmp_path / "rig" / "rig.json").read_text())
    assert rig["targets"] == list(ict_stylizer.model.expression_names) and rig["amplitude"] == 1.0
    assert rig["jaw_target"] is None


def test_arkit_take_animates_the_real_head(real_face, tmp_path):
    verts, faces = real_face
    src = save_mesh(tmp_path / "face.obj", verts, faces)
    take = tmp_path / "take.csv"
    take.write_text("Timecode,BlendShapeCount,JawOpen,MouthSmileLeft,BrowInnerUp\n"
                    "00:00:00:00.000,3,0.0,0.0,0.0\n00:00:00:01.000,3,0.8,0.5,1.0\n")
    out = tmp_path / "talk.gif"
    assert main(["animate", str(src), "--style", "cartoon", "--arkit", str(take), "--size", "48",
                 "--meshes", str(tmp_path / "frames"), "--out", str(out)]) == 0
    first, second = (load_mesh(tmp_path / "frames" / f"frame_{t:04d}.obj").verts for t in (0, 1))
    chin = load_model("ict").regions["chin"].numpy()
    assert out.stat().st_size > 0 and np.linalg.norm(second[chin] - first[chin], axis=1).mean() > 0.003


def test_the_demo_runs_on_the_ict_head(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--size", "96"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"] == "ict" and summary["vertices"] == 5268
    assert "rig/rig.glb" in summary["files"] and all((out / name).is_file() for name in summary["files"])
    fractions = [[s["fraction"] for s in f["styles"].values()] for f in summary["faces"]]
    assert [len(f) for f in fractions] == [5, 5, 5]
    # Measured: 0.13-0.22 of each style left from the template mesh, 0.16-0.26 from the simplification,
    # 0.23-0.38 from the cloud; the mean 0.23 (0.54 at the tiny head's refinement rate).
    assert max(fractions[0]) < 0.35 and max(max(f) for f in fractions) < 0.6 and np.mean(fractions) < 0.35


def test_the_refined_latent_holds_the_vertices_of_a_simplified_real_face(ict_stylizer, real_face):
    from lego.mage.quality import evaluation_inputs
    from lego.mesh import Mesh

    verts, faces = real_face
    model = ict_stylizer.model
    simplified = evaluation_inputs(model, kinds=("simplified",))["simplified"]
    face = Mesh(simplified.verts_on(faces, verts), simplified.faces)
    fit = ict_stylizer.reconstruct(face).verts
    # Vertex to vertex, not only onto the surface: at the tiny head's learning rate (0.02) the fit slid to
    # 5.8 mm on such a face; at the ICT head's own (0.01), about 1 mm.
    assert ict_stylizer.refine_lr == 0.01
    assert (ict_stylizer.refine_steps, ict_stylizer.refine_points) == (75, 4000)  # the head's, lego.assets.Head
    assert np.sqrt(((fit - verts) ** 2).sum(1).mean()) < 2.5e-3
