"""lego.export: the stylized rig (OBJ targets, a GLB with morph targets read back); lego animate / export-rig."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from lego.cli import main
from lego.export import export_blendshapes, read_rig_glb
from lego.mesh import Mesh, load_mesh, save_mesh
from lego.metrics import held_out_coefficients


@pytest.fixture(scope="module")
def setup(stylizer):
    s = stylizer
    shape, _ = held_out_coefficients(s.model, 1, expression_std=0.0)
    return s, Mesh(s.model(shape)[0].detach(), s.model.faces)


def test_rig_targets_and_glb_agree(setup, tmp_path):
    s, face = setup
    summary = export_blendshapes(s, face, "goblin", tmp_path / "rig")
    rig = tmp_path / "rig"
    assert json.loads((rig / "rig.json").read_text())["targets"] == summary["targets"]
    assert len(summary["targets"]) == s.model.n_expr + 1
    neutral = load_mesh(rig / "neutral.obj")
    glb = read_rig_glb(rig / "rig.glb")
    np.testing.assert_allclose(glb["neutral"], neutral.verts, atol=1e-6)
    assert np.array_equal(glb["faces"], s.model.faces.numpy())
    assert list(glb["targets"]) == summary["targets"]
    smile = load_mesh(rig / "expr_05_smile.obj").verts
    np.testing.assert_allclose(glb["targets"]["smile"], smile, atol=1e-6)
    # The neutral target is the stylized face with psi = 0, and every target moves it.
    rest = s.stylize(face, "goblin", expression=np.zeros(s.model.n_expr)).verts
    np.testing.assert_allclose(neutral.verts, rest, atol=1e-6)
    assert all(np.abs(t - glb["neutral"]).max() > 1e-4 for t in glb["targets"].values())
    # Another standard loader opens the file too (trimesh reads the geometry).
    scene = trimesh.load(rig / "rig.glb")
    assert sum(len(g.vertices) for g in scene.geometry.values()) == s.model.n_verts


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
    assert main(["animate", str(src), "--style", "goblin", "--clip", "talk", "--frames", "4", "--size", "64",
                 "--out", str(gif), "--meshes", str(tmp_path / "frames")]) == 0
    assert gif.read_bytes()[:3] == b"GIF" and len(list((tmp_path / "frames").glob("frame_*.obj"))) == 4
    own = np.zeros((3, s.model.n_expr), np.float32)
    own[1, 5] = 2.0
    np.save(tmp_path / "clip.npy", own)
    assert main(["animate", str(src), "--style", "elf", "--clip", str(tmp_path / "clip.npy"), "--size", "64",
                 "--out", str(tmp_path / "own.gif")]) == 0
    assert main(["export-rig", str(src), "--style", "ogre", "--out", str(tmp_path / "rig")]) == 0
    assert "morph targets" in capsys.readouterr().out
    assert main(["export-rig", str(src), "--style", "ogre", "--preset", "copy", "--out", str(tmp_path / "rig_c")]) == 0
    default_neutral, copy_neutral = (load_mesh(tmp_path / d / "neutral.obj").verts for d in ("rig", "rig_c"))
    assert np.abs(default_neutral - copy_neutral).max() > 1e-3  # the copy preset's D_T, not the default's
    assert main(["animate", str(src), "--style", "goblin", "--clip", "dance", "--out", str(tmp_path / "x.gif")]) == 2
    assert main(["animate", str(src), "--style", "goblin", "--out", str(tmp_path / "x.avi")]) == 2
    assert main(["export-rig", str(tmp_path / "missing.obj"), "--style", "ogre", "--out", str(tmp_path / "r2")]) == 2
    assert not any((tmp_path / n).exists() for n in ("x.gif", "x.avi", "r2"))


def test_mp4_needs_its_writer_or_says_so(setup, tmp_path, capsys):
    s, face = setup
    src = save_mesh(tmp_path / "face.obj", face.verts, face.faces)
    out = tmp_path / "talk.mp4"
    code = main(["animate", str(src), "--style", "goblin", "--frames", "3", "--size", "64", "--out", str(out)])
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        assert code == 2 and "imageio-ffmpeg" in capsys.readouterr().err and not out.exists()
    else:
        assert code == 0 and out.stat().st_size > 0
