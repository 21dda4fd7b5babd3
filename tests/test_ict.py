"""The ICT Face Model Light as lego's real head: the shipped model, its conversion, and what it loses."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import assert_same_data

from lego.assets import head_files, load_model
from lego.cli import main
from lego.heads.ict import ICT_HEAD_VERTICES, build_ict_head, read_ict
from lego.morphable import STAGE_REGIONS
from lego.styles import ANCHOR_REGIONS

#: The packed source, where the course's workplace keeps it (ICT-FaceKit, MIT); the tests that rebuild
#: the head from it say so and skip when it is absent.
SOURCE = Path(os.environ.get("LEGO_ICT_SOURCE", Path(__file__).resolve().parents[2] / "shared" / "ict"
                             / "ict_face_model_light.npz"))
needs_source = pytest.mark.skipif(not SOURCE.is_file(), reason=f"the packed ICT model is not at {SOURCE} "
                                  "(set LEGO_ICT_SOURCE to ict_face_model_light.npz)")


@pytest.fixture(scope="module")
def ict():
    return load_model("ict")


def test_the_shipped_ict_head_is_a_real_head_in_metres(ict):
    assert (ict.n_verts, ict.n_shape, ict.n_expr) == (5268, 40, 53)  # the head's 5,026 and two eyeballs
    assert ict.expression_names[:2] == ("browDown_L", "browDown_R") and "jawOpen" in ict.expression_names
    assert len(set(ict.expression_names)) == 53
    v = ict.v_template
    width, height = float(v[:, 0].max() - v[:, 0].min()), float(v[:, 1].max() - v[:, 1].min())
    assert 0.2 < width < 0.3 and 0.25 < height < 0.4  # a human head and neck, metres
    assert int(torch.argmax(v[:, 2])) in ict.regions["nose"].tolist()  # the face looks toward +z
    needed = {r for names in STAGE_REGIONS.values() for r in names} | set(ANCHOR_REGIONS)
    assert needed <= set(ict.regions)
    assert sum(k.startswith("multipie_") for k in ict.landmarks) == 68
    assert ict.landmarks["nose_tip"] == ict.landmarks["multipie_30"]
    for side, sign in (("left_eye", 1), ("right_eye", -1)):  # each eyeball lies in its own eye's region
        eyeball = torch.arange(5026, ict.n_verts)[sign * ict.v_template[5026:, 0] > 0]
        assert len(eyeball) > 50 and set(eyeball.tolist()) <= set(ict.regions[side].tolist())
    assert {"scalp", "neck"} <= set(ict.regions)
    assert float(ict.v_template[ict.regions["scalp"], 1].min()) > float(ict.v_template[ict.regions["neck"], 1].max())
    folder = head_files("ict").folder()
    assert (folder / "LICENSE-ICT-FaceKit").read_text().startswith("MIT License")


def test_ict_expressions_move_what_their_names_say(ict):
    def moved(name: str, region: str) -> float:
        psi = torch.zeros(1, ict.n_expr)
        psi[0, ict.expression_names.index(name)] = 1.0
        d = (ict(torch.zeros(1, ict.n_shape), psi)[0] - ict.v_template).norm(dim=-1)
        return float(d[ict.regions[region]].mean()) / max(float(d.mean()), 1e-12)

    assert moved("jawOpen", "chin") > 2 and moved("jawOpen", "mouth") > 1
    assert moved("eyeBlink_L", "left_eye") > 5 and moved("eyeBlink_R", "right_eye") > 5


def test_the_decimation_loses_little_of_the_face(ict):
    report = json.loads((head_files("ict").folder() / "ict_head.json").read_text())
    assert report["vertices"] == ict.n_verts and report["source_vertices"] == ICT_HEAD_VERTICES
    assert report["neutral_face_rms_mm"] < 0.3 and report["random_faces_rms_mm"] < 0.3


def test_bad_sources_and_options_are_refused(tmp_path, capsys):
    np.savez(tmp_path / "other.npz", neutral=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="has no"):
        read_ict(tmp_path / "other.npz")
    with pytest.raises(FileNotFoundError, match="no such file"):
        read_ict(tmp_path / "missing.npz")
    assert main(["build-data", "--model", "ict", "--out", str(tmp_path)]) == 2
    assert "needs --from" in capsys.readouterr().err
    assert main(["build-data", "--from", str(tmp_path / "x.npz"), "--out", str(tmp_path)]) == 2
    assert "only with --model ict" in capsys.readouterr().err


@needs_source
def test_rebuilding_from_the_source_gives_the_shipped_head(tmp_path, capsys):
    with pytest.raises(ValueError, match="vertices must be"):
        build_ict_head(SOURCE, vertices=100)
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(SOURCE, alone / SOURCE.name)
    assert main(["build-data", "--model", "ict", "--from", str(alone / SOURCE.name), "--out", str(tmp_path)]) == 2
    assert "MIT notice" in capsys.readouterr().err  # the licence travels with the model, or nothing is written
    assert main(["build-data", "--model", "ict", "--from", str(SOURCE), "--out", str(tmp_path)]) == 0
    shipped, rebuilt = head_files("ict").folder(), tmp_path
    with np.load(shipped / "ict_head.npz") as a, np.load(rebuilt / "ict_head.npz") as b:
        same_topology = np.array_equal(a["faces"], b["faces"])
    if same_topology:  # the usual case: to a micrometre, like the tiny head, and so are the exemplar pairs
        assert_same_data(rebuilt / "ict_head.npz", shipped / "ict_head.npz")
        for style in ("goblin", "elf"):
            assert_same_data(rebuilt / "exemplars" / f"{style}.npz", shipped / "exemplars" / f"{style}.npz")
    assert sorted(p.name for p in (rebuilt / "exemplars").iterdir()) == sorted(
        p.name for p in (shipped / "exemplars").iterdir())  # the pairs as npz, no OBJ
    if not same_topology:
        # Quadric decimation may collapse another edge where another CPU rounds a cost differently; then
        # the head is as good, not the same: the same size and the same loss, to a tenth.
        r_shipped = json.loads((shipped / "ict_head.json").read_text())
        r_rebuilt = json.loads((rebuilt / "ict_head.json").read_text())
        assert abs(r_rebuilt["vertices"] - r_shipped["vertices"]) <= 0.01 * r_shipped["vertices"]
        assert abs(r_rebuilt["neutral_face_rms_mm"] - r_shipped["neutral_face_rms_mm"]) <= 0.1 * r_shipped[
            "neutral_face_rms_mm"]
    assert main(["build-data", "--model", "ict", "--from", str(SOURCE), "--out", str(tmp_path)]) == 2
    assert "--force" in capsys.readouterr().err


def test_ict_expressions_are_sampled_as_blend_weights(ict, tmp_path):
    from lego.morphable import BLENDSHAPE_ACTIVE, MorphableModel

    assert ict.expression_prior == "blendshape" and load_model("tiny").expression_prior == "normal"
    beta, psi = ict.sample_coefficients(400, generator=torch.Generator().manual_seed(1))
    assert float(psi.min()) >= 0.0 and float(psi.max()) <= 1.0
    assert abs(float((psi > 0).float().mean()) - BLENDSHAPE_ACTIVE) < 0.02
    assert float(beta.std()) == pytest.approx(1.0, abs=0.05)
    assert not ict.sample_coefficients(3, expression_std=0.0)[1].any()  # neutral faces, as for every model
    ict.save(tmp_path / "ict.npz")
    assert MorphableModel.load(tmp_path / "ict.npz").expression_prior == "blendshape"
    with pytest.raises(ValueError, match="expression_prior must be one of"):
        MorphableModel(ict.v_template, ict.faces, ict.shapedirs, ict.n_shape, ict.posedirs, ict.J_regressor,
                       ict.weights, ict.kintree_table, ict.regions, expression_prior="uniform")
