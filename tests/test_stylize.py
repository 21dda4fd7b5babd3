"""lego.stylize: any topology in, a style out in the topology asked for; blending; the stylize and blend commands."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lego.cli import main
from lego.mage.quality import evaluation_inputs
from lego.mesh import Mesh, load_mesh, save_mesh
from lego.metrics import held_out_coefficients
from lego.remesh import closest_point, remesh_template
from lego.styles import apply_style
from lego.stylize import blend


@pytest.fixture(scope="module")
def faces(stylizer):
    model = stylizer.model
    shape, expression = held_out_coefficients(model, 2, expression_std=0.0)
    truth = model(shape, expression).detach()
    return truth, apply_style("goblin", model, truth).detach()


def _rms_mm(a, b) -> float:
    return float(np.sqrt(((np.asarray(a) - np.asarray(b)) ** 2).sum(1).mean())) * 1000


def test_template_output_is_stylized(stylizer, faces):
    truth, goblin = faces
    tf = stylizer.model.faces.numpy()
    style_mm = _rms_mm(goblin[0], truth[0])
    out = stylizer.stylize(Mesh(truth[0], tf), "goblin")
    assert out.verts.shape == truth[0].shape and np.array_equal(out.faces, tf) and out.topology == "template"
    # Measured 1.04 mm on a 2.9 mm style (1.87 mm with MAGE alone, refine_steps=0); doing
    # nothing would leave the whole style.
    assert _rms_mm(out.verts, goblin[0]) < 0.5 * style_mm


def test_input_topology_keeps_the_input_and_moves_it_by_the_style(stylizer, faces):
    truth, goblin = faces
    model, tf = stylizer.model, stylizer.model.faces.numpy()
    inp = evaluation_inputs(model, kinds=("simplified",))["simplified"]
    face = Mesh(inp.verts_on(tf, truth[1].double().numpy()), inp.faces)
    out = stylizer.stylize(face, "goblin", topology="input")
    assert out.verts.shape == face.verts.shape and np.array_equal(out.faces, face.faces)
    target = inp.verts_on(tf, goblin[1].double().numpy())
    # Measured 0.93 mm of 2.6: the input's own geometry stays, only the style's displacement is added.
    assert _rms_mm(out.verts, target) < 0.5 * _rms_mm(face.verts, target)


def test_cloud_in_cloud_out_and_desired_topology(stylizer, faces):
    truth, _ = faces
    model, tf = stylizer.model, stylizer.model.faces.numpy()
    cloud = evaluation_inputs(model, kinds=("cloud",))["cloud"]
    pts = Mesh(cloud.verts_on(tf, truth[0].double().numpy()), None)
    out = stylizer.stylize(pts, "elf", topology="input")
    assert out.faces is None and out.verts.shape == pts.verts.shape
    v1, f1, _, _ = remesh_template(model.v_template.numpy(), tf, "loop1")
    desired = stylizer.stylize(pts, "elf", topology=Mesh(v1, f1), z=out.z)
    template = stylizer.stylize(pts, "elf", z=out.z)
    assert desired.verts.shape == v1.shape and np.array_equal(desired.faces, f1)
    # The desired topology lies on the stylized template surface (D_T is one smooth deformation).
    dist = closest_point(template.verts, tf, desired.verts)[3]
    assert np.sqrt(np.mean(dist ** 2)) < 2e-4


@pytest.fixture(scope="module")
def simplified_face(stylizer, faces):
    """The first unseen face as a 25 % simplification: its vertices, its faces, and the error (mm) of a latent."""
    truth = faces[0][0]
    model, tf = stylizer.model, stylizer.model.faces.numpy()
    inp = evaluation_inputs(model, kinds=("simplified",))["simplified"]

    def error_mm(z):
        return _rms_mm(stylizer.ds.deform_template(model, z)[0].detach(), truth)

    return inp.verts_on(tf, truth.double().numpy()), inp.faces, error_mm


def test_refinement_brings_a_foreign_topology_to_the_face(stylizer, simplified_face):
    verts, faces, error_mm = simplified_face
    model = stylizer.model
    z_mage = stylizer.mage.encode(verts, faces)
    z = stylizer.encode(verts, faces)

    # Measured on this face: MAGE alone 1.69 mm, refined 0.31 mm (D_S's own floor is about 0.17 mm).
    assert error_mm(z) < 0.5 * error_mm(z_mage) and error_mm(z) < 0.8
    with pytest.raises(ValueError, match="refine_steps"):
        type(stylizer)(model, stylizer.ds, stylizer.mage, refine_steps=-1)


def test_more_refinement_steps_do_not_drift_away(stylizer, simplified_face):
    # At a constant learning rate the refinement overshot once close: on the 12,000-step D_S,
    # 250 steps ended farther from the face than 150. The decayed rate settles instead. Measured on
    # this face: 0.31 mm after 150 steps and 0.32 after 300; at the old constant rate 0.57 and 0.94.
    from lego.mage import refine_latent

    verts, faces, error_mm = simplified_face
    z0 = stylizer.mage.encode(verts, faces)
    errors = {steps: error_mm(refine_latent(stylizer.ds, stylizer.model, z0, verts, steps=steps)) for steps in (150, 300)}
    assert errors[300] < errors[150] + 0.03, errors


def test_expression_override_changes_only_the_expression(stylizer, faces):
    truth, _ = faces
    tf = stylizer.model.faces.numpy()
    z = stylizer.encode(truth[0], tf)
    z_smile = stylizer.encode(truth[0], tf, expression=[2.0, 0.0, 1.0])
    k = stylizer.mage.z_shape
    assert torch.equal(z[:, :k], z_smile[:, :k]) and not torch.equal(z[:, k:], z_smile[:, k:])
    with pytest.raises(ValueError, match="coefficients"):
        stylizer.encode(truth[0], tf, expression=np.zeros(stylizer.model.n_expr + 1))


def test_blend_weight_one_reproduces_a_style_exactly(stylizer):
    goblin, elf, ogre = (stylizer.style(s) for s in ("goblin", "elf", "ogre"))
    b = blend([goblin, elf, ogre], [1.0, 0.0, 0.0])
    for key, value in goblin.state_dict().items():
        assert torch.equal(b.state_dict()[key], value), key
    half = blend([goblin, elf], [0.5, 0.5]).state_dict()
    for key, value in goblin.state_dict().items():
        if value.is_floating_point():
            torch.testing.assert_close(half[key], 0.5 * value + 0.5 * elf.state_dict()[key])
    for weights, message in (([0.5, 0.6], "sum to 1"), ([1.0], "one weight"), ([float("nan"), 1.0], "finite")):
        with pytest.raises(ValueError, match=message):
            blend([goblin, elf], weights)


def test_bad_style_and_topology_are_refused(stylizer, faces):
    truth, _ = faces
    face = Mesh(truth[0], stylizer.model.faces.numpy())
    with pytest.raises(ValueError, match="unknown style"):
        stylizer.stylize(face, "dragon")
    with pytest.raises(ValueError, match="unknown topology"):
        stylizer.stylize(face, "goblin", topology="uv")
    with pytest.raises(ValueError, match="align"):
        stylizer.stylize(Mesh(truth[0] * 1000, face.faces), "goblin")  # millimetres


def test_stylize_and_blend_commands(stylizer, faces, tmp_path, capsys):
    truth, _ = faces
    src = save_mesh(tmp_path / "face.ply", truth[0], stylizer.model.faces)
    out = tmp_path / "goblin.obj"
    assert main(["stylize", "--model", "tiny", str(src), "--style", "goblin", "--out", str(out)]) == 0
    assert "template topology" in capsys.readouterr().out
    assert load_mesh(out).verts.shape == truth[0].shape
    assert main(["stylize", "--model", "tiny", str(src), "--style", "goblin", "--out", str(out)]) == 2  # exists: --force
    assert main(["blend", "--model", "tiny", str(src), "--styles", "goblin,elf", "--weights", "0.3,0.7", "--topology", "input",
                 "--out", str(tmp_path / "blend.glb")]) == 0
    capsys.readouterr()
    mm = save_mesh(tmp_path / "mm.obj", truth[0] * 1000, stylizer.model.faces)
    assert main(["stylize", "--model", "tiny", str(mm), "--style", "goblin", "--out", str(tmp_path / "mm_out.obj")]) == 2
    assert "align" in capsys.readouterr().err and not (tmp_path / "mm_out.obj").exists()
    assert main(["stylize", "--model", "tiny", str(mm), "--style", "goblin", "--align", "--out", str(tmp_path / "mm_out.obj")]) == 0
    (tmp_path / "garbage.obj").write_text("v 1 2\nf 1 2 3\n")
    assert main(["stylize", "--model", "tiny", str(tmp_path / "garbage.obj"), "--style", "goblin", "--out", str(tmp_path / "g.obj")]) == 2
    assert main(["blend", "--model", "tiny", str(src), "--styles", "goblin", "--out", str(tmp_path / "b.obj")]) == 2
    assert main(["stylize", "--model", "tiny", str(src), "--style", "goblin", "--dt", "x.pt", "--out", str(tmp_path / "c.obj")]) == 2
    capsys.readouterr()
    refused = tmp_path / "r.obj"
    assert main(["stylize", "--model", "tiny", str(src), "--style", "goblin", "--refine-steps", "-1", "--out", str(refused)]) == 2
    assert "refine_steps" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in ("g.obj", "b.obj", "c.obj", "r.obj"))
    unrefined = tmp_path / "m.obj"
    assert main(["stylize", "--model", "tiny", str(src), "--style", "goblin", "--refine-steps", "0", "--out", str(unrefined)]) == 0
    assert load_mesh(unrefined).verts.shape == truth[0].shape


def test_the_preset_option_loads_that_presets_shipped_dt(stylizer, faces, tmp_path, capsys):
    from lego.assets import DEFAULT_STYLE_PRESET
    from lego.stylize import Stylizer

    truth, _ = faces
    src = save_mesh(tmp_path / "face.obj", truth[0], stylizer.model.faces)
    args = ["stylize", str(src), "--model", "tiny", "--style", "goblin", "--refine-steps", "0"]
    assert main(args + ["--out", str(tmp_path / "default.obj")]) == 0
    assert main(args + ["--preset", "copy", "--out", str(tmp_path / "copy.obj")]) == 0
    for preset, name in ((DEFAULT_STYLE_PRESET, "default.obj"), ("copy", "copy.obj")):
        expected = Stylizer(stylizer.model, stylizer.ds, stylizer.mage, preset=preset, refine_steps=0)
        np.testing.assert_allclose(load_mesh(tmp_path / name).verts,
                                   expected.stylize(load_mesh(src), "goblin").verts, atol=1e-5)
    assert DEFAULT_STYLE_PRESET == "auto"
    # Measured 0.16 mm apart: the copy preset's D_T is not the default's.
    assert _rms_mm(load_mesh(tmp_path / "copy.obj").verts, load_mesh(tmp_path / "default.obj").verts) > 0.05
    capsys.readouterr()
    # Any recipe's name is a preset (a head of one's own may have paper D_Ts), but none ships a paper D_T.
    assert main(args + ["--preset", "paper", "--out", str(tmp_path / "paper.obj")]) == 2
    err = capsys.readouterr().err
    assert "no D_T at" in err and "dt_goblin_paper.pt" in err and not (tmp_path / "paper.obj").exists()
    with pytest.raises(SystemExit):  # argparse: not a recipe at all
        main(args + ["--preset", "fields", "--out", str(tmp_path / "paper.obj")])
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown preset 'fields': choose from auto, copy, hybrid, oneshot, paper, tiny "
                                         "\\(the shipped styles come as tiny, copy, hybrid, auto\\)"):
        Stylizer(stylizer.model, stylizer.ds, stylizer.mage, preset="fields")


def test_a_large_face_is_read_by_mage_reduced_and_an_oversized_one_refused(stylizer, faces, monkeypatch, tmp_path):
    import lego.stylize as S
    from lego.remesh import loop_subdivide

    monkeypatch.setenv("LEGO_CACHE", str(tmp_path / "cache"))
    truth = faces[0][0].double().numpy()
    v, f = loop_subdivide(truth, stylizer.model.faces.numpy())  # about 9k vertices: "large" below
    monkeypatch.setattr(S, "MAGE_MAX_VERTICES", 3000)
    dv, df = S.reduced_for_mage(v, f)
    assert abs(len(dv) - 3000) <= 150 and df is not None  # decimated to about the bound
    cloud, none = S.reduced_for_mage(v, None)
    assert len(cloud) == 3000 and none is None and np.isin(cloud, v).all()  # a seeded subsample
    out = stylizer.stylize(Mesh(v, f), "goblin", topology="input")
    assert out.verts.shape == v.shape  # every vertex stylized, though MAGE read 3,000
    assert stylizer.last_fit_mm < 1.0  # and the fit on all of them is as close as a small face's
    assert not list((tmp_path / "cache").rglob("*.npz"))  # the reduced copy's operators are not cached
    monkeypatch.setattr(S, "MAX_INPUT_VERTICES", 5000)
    with pytest.raises(ValueError, match=r"has 9,\d{3} vertices; lego reads faces of at most 5,000 \(decimate"):
        stylizer.stylize(Mesh(v, f), "goblin")
