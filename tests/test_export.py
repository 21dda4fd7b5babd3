"""lego.export: the stylized rig (OBJ targets, a GLB with morph targets and normals read back); lego animate /
export-rig. The GLB in real clients (the Khronos validator, Blender): tests/test_rig_clients.py."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
import trimesh

from lego.assets import load_model
from lego.cli import main
from lego.export import JAW_TARGET, export_blendshapes, jaw_target_name, read_rig_glb, rig_glb, vertex_normals
from lego.mesh import Mesh, load_mesh, save_mesh
from lego.metrics import held_out_coefficients
from lego.utils import OUTPUT_MARKER


@pytest.fixture(scope="module")
def setup(stylizer):
    s = stylizer
    shape, _ = held_out_coefficients(s.model, 1, expression_std=0.0)
    return s, Mesh(s.model(shape)[0].detach(), s.model.faces)


def test_rig_targets_and_glb_agree(setup, tmp_path):
    s, face = setup
    summary = export_blendshapes(s, face, "goblin", tmp_path / "rig")
    rig = tmp_path / "rig"
    assert json.loads((rig / "rig.json").read_text()) == json.loads(json.dumps(summary))
    # One target per expression, named as the model names it, and the tiny head's skinned jaw once.
    assert summary["targets"] == [*s.model.expression_names, JAW_TARGET] and summary["jaw_target"] == JAW_TARGET
    neutral = load_mesh(rig / "neutral.obj")
    glb = read_rig_glb(rig / "rig.glb")
    np.testing.assert_allclose(glb["neutral"], neutral.verts, atol=1e-6)
    assert np.array_equal(glb["faces"], s.model.faces.numpy())
    assert list(glb["targets"]) == summary["targets"] == list(summary["target_files"])
    assert summary["target_files"]["smile"] == "expr_05_smile.obj" and summary["target_files"][JAW_TARGET] == "jaw.obj"
    assert sorted(p.name for p in rig.iterdir() if p.name != OUTPUT_MARKER) == sorted(summary["files"])
    for name, fname in summary["target_files"].items():  # every OBJ is its GLB target
        np.testing.assert_allclose(glb["targets"][name], load_mesh(rig / fname).verts, atol=1e-6, err_msg=name)
    # The neutral target is the stylized face with psi = 0, and every target moves it.
    rest = s.stylize(face, "goblin", expression=np.zeros(s.model.n_expr)).verts
    np.testing.assert_allclose(neutral.verts, rest, atol=1e-6)
    assert all(np.abs(t - glb["neutral"]).max() > 1e-4 for t in glb["targets"].values())
    # Smooth unit normals of the neutral and of each target (the stored NORMAL deltas added back).
    np.testing.assert_allclose(np.linalg.norm(glb["normals"], axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(glb["normals"], vertex_normals(glb["neutral"], glb["faces"]), atol=1e-6)
    smile = glb["target_normals"]["smile"]
    np.testing.assert_allclose(smile, vertex_normals(glb["targets"]["smile"], glb["faces"]), atol=1e-6)
    assert np.abs(smile - glb["normals"]).max() > 1e-3
    # Another standard loader opens the file too (trimesh reads the geometry and the normals).
    scene = trimesh.load(rig / "rig.glb", process=False)
    (mesh,) = scene.geometry.values()
    assert len(mesh.vertices) == s.model.n_verts
    np.testing.assert_allclose(mesh.vertex_normals, glb["normals"], atol=1e-5)


def test_jaw_target_only_where_the_expressions_do_not_cover_it(head):
    assert jaw_target_name(head) == JAW_TARGET  # a skinned jaw joint, no expression called jawOpen
    named = copy.deepcopy(head)
    named.component_names["expression"] = ["jawOpen", *head.expression_names[1:]]
    assert jaw_target_name(named) is None
    assert jaw_target_name(load_model("ict")) is None  # one root joint; jawOpen is a blend shape


def test_glb_on_the_ict_heads_geometry(tmp_path):
    """The writer the exporter uses, on ICT's neutral and a few ARKit shapes at weight 1 (no D_S to export yet)."""
    import pygltflib as G

    m = load_model("ict")
    picks = ["jawOpen", "mouthSmile_L", "eyeBlink_R"]
    psi = torch.zeros(len(picks) + 1, m.n_expr)
    for k, name in enumerate(picks, start=1):
        psi[k, m.expression_names.index(name)] = 1.0
    with torch.no_grad():
        shapes = m(torch.zeros(len(psi), m.n_shape), psi).numpy()
    faces = m.faces.numpy()
    glb = rig_glb(shapes[0], faces, list(shapes[1:]), picks)
    gltf = G.GLTF2.load_from_bytes(glb)
    (prim,) = gltf.meshes[0].primitives
    assert gltf.meshes[0].extras["targetNames"] == picks and gltf.meshes[0].weights == [0.0] * len(picks)
    assert [sorted(t) for t in prim.targets] == [["NORMAL", "POSITION"]] * len(picks)  # the same in every target
    position = [gltf.accessors[prim.attributes.POSITION]] + [gltf.accessors[t["POSITION"]] for t in prim.targets]
    assert all(a.min is not None and a.max is not None for a in position)
    assert all(v.byteOffset % 4 == 0 and v.byteLength % 4 == 0 for v in gltf.bufferViews)
    (tmp_path / "ict.glb").write_bytes(glb)
    rig = read_rig_glb(tmp_path / "ict.glb")
    np.testing.assert_allclose(rig["neutral"], shapes[0], atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(rig["normals"], axis=1), 1.0, atol=1e-6)
    for k, name in enumerate(picks, start=1):
        np.testing.assert_allclose(rig["targets"][name], shapes[k], atol=1e-6)
        np.testing.assert_allclose(rig["target_normals"][name], vertex_normals(shapes[k], faces), atol=1e-6)
        np.testing.assert_allclose(position[k].min, (shapes[k] - shapes[0]).min(0), atol=1e-7)


def test_rig_folder_is_protected(setup, tmp_path):
    s, face = setup
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(ValueError):
        export_blendshapes(s, face, "elf", mine)
    assert (mine / "notes.txt").read_text() == "keep"
    with pytest.raises(ValueError, match="finite"):
        export_blendshapes(s, face, "elf", tmp_path / "new", amplitude=float("inf"))
    assert not (tmp_path / "new").exists()


def test_animate_and_export_rig_commands(setup, tmp_path, capsys):
    s, face = setup
    src = save_mesh(tmp_path / "face.obj", face.verts, face.faces)
    gif = tmp_path / "talk.gif"
    assert main(["animate", "--model", "tiny", str(src), "--style", "goblin", "--clip", "talk", "--frames", "4", "--size", "64",
                 "--out", str(gif), "--meshes", str(tmp_path / "frames")]) == 0
    assert gif.read_bytes()[:3] == b"GIF" and len(list((tmp_path / "frames").glob("frame_*.obj"))) == 4
    own = np.zeros((3, s.model.n_expr), np.float32)
    own[1, 5] = 2.0
    np.save(tmp_path / "clip.npy", own)
    assert main(["animate", "--model", "tiny", str(src), "--style", "elf", "--clip", str(tmp_path / "clip.npy"), "--size", "64",
                 "--out", str(tmp_path / "own.gif")]) == 0
    assert main(["export-rig", "--model", "tiny", str(src), "--style", "ogre", "--out", str(tmp_path / "rig")]) == 0
    assert "morph targets" in capsys.readouterr().out
    assert main(["export-rig", "--model", "tiny", str(src), "--style", "ogre", "--preset", "copy", "--out", str(tmp_path / "rig_c")]) == 0
    default_neutral, copy_neutral = (load_mesh(tmp_path / d / "neutral.obj").verts for d in ("rig", "rig_c"))
    assert np.abs(default_neutral - copy_neutral).max() > 1e-3  # the copy preset's D_T, not the default's
    assert main(["animate", "--model", "tiny", str(src), "--style", "goblin", "--clip", "dance", "--out", str(tmp_path / "x.gif")]) == 2
    assert main(["animate", "--model", "tiny", str(src), "--style", "goblin", "--out", str(tmp_path / "x.avi")]) == 2
    assert main(["export-rig", "--model", "tiny", str(tmp_path / "missing.obj"), "--style", "ogre", "--out", str(tmp_path / "r2")]) == 2
    assert not any((tmp_path / n).exists() for n in ("x.gif", "x.avi", "r2"))


def test_mp4_needs_its_writer_or_says_so(setup, tmp_path, capsys):
    s, face = setup
    src = save_mesh(tmp_path / "face.obj", face.verts, face.faces)
    out = tmp_path / "talk.mp4"
    code = main(["animate", "--model", "tiny", str(src), "--style", "goblin", "--frames", "3", "--size", "64", "--out", str(out)])
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        assert code == 2 and "imageio-ffmpeg" in capsys.readouterr().err and not out.exists()
    else:
        assert code == 0 and out.stat().st_size > 0
