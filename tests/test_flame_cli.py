"""A FLAME user's path through the command line, on a FLAME-layout pickle of real size.

FLAME is licensed and never shipped, so the test writes a pickle in FLAME's
chumpy layout with FLAME's sizes (5,023 vertices, 300 identity and 100
expression components, 5 joints) whose template is a face: the shipped tiny
head, Loop-subdivided and cut to the 5,023 vertices nearest the nose, with
smooth random blend shapes. It goes through `lego pretrain --model` and
`lego finetune --model` at the paper's network sizes (2 steps each).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from test_flame_pickle import N_DIRS, N_JOINTS, N_VERTS, ROOT_U32, _with_chumpy, chumpy_dumps

from lego.assets import load_model
from lego.cli import main
from lego.mesh import load_mesh, save_mesh
from lego.morphable import REQUIRED_REGIONS, MorphableModel, flame_regions
from lego.remesh import crop, loop_subdivide


def _smooth_dirs(v: np.ndarray, n: int, rng: np.random.Generator, amplitude: float) -> np.ndarray:
    """``(N, 3, n)`` smooth displacement fields: random quadratic polynomials of the position."""
    c = (v - v.mean(0)) / np.abs(v - v.mean(0)).max()
    x, y, z = c.T
    phi = np.stack([x, y, z, x * x, y * y, z * z, x * y, y * z, z * x, np.ones_like(x)], 1)  # (N, 10)
    coef = rng.standard_normal((10, 3, n)) * amplitude / 3
    return np.einsum("nk,kdj->ndj", phi, coef)


@pytest.fixture(scope="module")
def flame_pkl(head, tmp_path_factory) -> Path:
    v, f = loop_subdivide(head.v_template.numpy().astype(np.float64), head.faces.numpy())
    tip = v[head.landmarks["nose_tip"]] if head.landmarks["nose_tip"] < len(v) else v[np.argmax(v[:, 2])]
    keep = np.zeros(len(v), bool)
    keep[np.argsort(np.linalg.norm(v - tip, axis=1))[:N_VERTS]] = True
    v, f = crop(v, f, keep)[:2]
    assert len(v) == N_VERTS
    rng = np.random.default_rng(0)
    weights = np.zeros((N_VERTS, N_JOINTS))
    weights[:, 1] = 1.0  # everything on the neck: enough for a layout test
    regressor = sp.csc_matrix(np.full((N_JOINTS, N_VERTS), 1.0 / N_VERTS))
    model = {
        "v_template": v, "f": f.astype(np.uint32),
        "shapedirs": _smooth_dirs(v, N_DIRS, rng, 0.004),
        "posedirs": _smooth_dirs(v, 9 * (N_JOINTS - 1), rng, 0.001),
        "J_regressor": regressor, "weights": weights,
        "kintree_table": np.array([[ROOT_U32, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.int64),
        "J": np.zeros((N_JOINTS, 3)), "bs_style": "lbs", "bs_type": "lrotmin",
    }
    path = tmp_path_factory.mktemp("flame") / "generic_model.pkl"
    path.write_bytes(chumpy_dumps(lambda ch: _with_chumpy(model, ch)))
    return path


def test_flame_regions_give_every_stage_what_it_needs(flame_pkl):
    flame = load_model(flame_pkl)
    assert flame.n_verts == N_VERTS and (flame.n_shape, flame.n_expr) == (300, 100)
    assert set(REQUIRED_REGIONS) <= set(flame.regions) and "face" in flame.regions
    from lego.render import HierarchicalRig

    rig = HierarchicalRig.default(flame, image_size=32)  # failed before: no 'face' region
    assert rig.render(flame.v_template[None], flame.faces).shape == (1, rig.n_views, 32, 32, 3)
    regions = flame_regions(flame.v_template.numpy())
    del regions["face"]
    with pytest.raises(ValueError, match=r"miss \['face'\].*rig"):
        MorphableModel(flame.v_template, flame.faces, flame.shapedirs, 300, flame.posedirs, flame.J_regressor,
                       flame.weights, flame.kintree_table, regions)


def test_a_flame_user_trains_every_network_and_runs_the_main_job_on_them(flame_pkl, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    pkl = tmp_path / "my_flame" / "generic_model.pkl"  # the user's folder: the networks go beside the model
    pkl.parent.mkdir()
    shutil.copy(flame_pkl, pkl)
    flame = load_model(pkl)
    v = flame.v_template.numpy()
    tip = v[np.argmax(v[:, 2])]
    bump = 0.01 * np.exp(-np.square(v - tip).sum(1) / (2 * 0.015**2))[:, None] * np.array([0.0, 0.0, 1.0])
    save_mesh(tmp_path / "me.obj", v, flame.faces.numpy())
    save_mesh(tmp_path / "me_nose.obj", v + bump, flame.faces.numpy())
    stylize = ["stylize", "me.obj", "--model", str(pkl), "--style", "me_nose", "--preset", "hybrid",
               "--out", "styled.obj", "--refine-steps", "2"]
    assert main(stylize) == 2 and f"lego pretrain --model {pkl}" in capsys.readouterr().err  # says what to train

    assert main(["pretrain", "--model", str(pkl), "--preset", "paper", "--steps", "2", "--eval-faces", "1"]) == 0
    printed = capsys.readouterr().out
    ds_path = pkl.parent / "ds.pt"  # beside the model, where the main job looks; not into the shipped data folder
    assert ds_path.exists() and "FLAME:generic_model.pkl" in printed and "loop2" in printed
    from lego.checkpoints import load_network

    ds, payload = load_network(ds_path)
    assert (ds.cfg.n_shape, ds.cfg.n_expr) == (300, 100) and payload["extra"]["step"] == 2
    args = ["finetune", "--model", str(pkl), "--exemplar", "me.obj", "me_nose.obj", "--preset", "paper",
            "--steps", "2", "--fit-steps", "2", "--image-size", "32"]
    assert main(args + ["--ds", "elsewhere.pt"]) == 2 and "elsewhere.pt" in capsys.readouterr().err
    assert main(args) == 0  # the D_S beside the model, found without --ds
    out = capsys.readouterr().out
    dt_file = pkl.parent / "styles" / "dt_me_nose_paper.pt"
    assert str(dt_file) in out and "ground truth" not in out
    from lego.checkpoints import load_dt

    dt, payload = load_dt(dt_file, ds)
    assert payload["extra"]["finetune_config"]["train"] == "hyper"
    with torch.no_grad():
        assert dt.deform_template(flame, payload["extra"]["z_ref"]).shape == (1, N_VERTS, 3)
    assert main(["finetune", "--model", str(pkl), "--style", "elf"]) == 2
    assert "--exemplar" in capsys.readouterr().err
    # The hybrid's field measures the landmarks of lego.styles.Anchors (it raised KeyError 'nose_tip' on FLAME).
    assert main(["finetune", "--model", str(pkl), "--exemplar", "me.obj", "me_nose.obj", "--preset", "hybrid",
                 "--steps", "2"]) == 0
    assert (pkl.parent / "styles" / "dt_me_nose_hybrid.pt").is_file()
    capsys.readouterr()

    assert main(stylize) == 2 and f"lego train-mage --model {pkl}" in capsys.readouterr().err
    assert main(["train-mage", "--model", str(pkl), "--steps", "1", "--warm-start", "0"]) == 0
    assert (pkl.parent / "mage.pt").is_file() and "(no ridge warm start)" in capsys.readouterr().out
    assert main(stylize) == 0  # the style by its name, as a shipped head's
    styled = load_mesh(tmp_path / "styled.obj")
    assert styled.verts.shape == (N_VERTS, 3) and np.isfinite(styled.verts).all()
    with torch.no_grad():  # the hybrid D_T is the D_S plus the transferred displacement: the nose moved forward
        assert float(np.abs(styled.verts - v).max()) > 1e-3
    assert main(["stylize", "me.obj", "--model", str(pkl), "--style", "goblin", "--out", "g.obj"]) == 2
    assert "me_nose" in capsys.readouterr().err  # names the styles this head has
    assert main(["reconstruct", "me.obj", "--model", str(pkl), "--out", "fit.obj", "--refine-steps", "2"]) == 0
    assert load_mesh(tmp_path / "fit.obj").verts.shape == (N_VERTS, 3)
    assert main(["stylize", "me.obj", "--model", "flame.txt", "--style", "x", "--out", "y.obj"]) == 2
    assert "a FLAME generic_model.pkl or a lego .npz" in capsys.readouterr().err


def test_a_flame_model_has_the_landmarks_of_the_named_styles_and_the_field(flame_pkl):
    from lego.styles import Anchors
    from lego.transfers import HybridTransfer, LandmarkField

    flame = load_model(flame_pkl)
    v = flame.v_template.numpy()
    nose = flame.regions["nose"].numpy()
    assert flame.landmarks["nose_tip"] == nose[np.argmax(v[nose, 2])]  # the most forward point of the nose
    for side, sign in (("left_ear", 1.0), ("right_ear", -1.0)):
        ear = v[flame.regions[side].numpy()]
        assert np.all(sign * ear[:, 0] > 0.5 * np.abs(v[:, 0]).max()), side  # out at the side of the head
    a = Anchors.of(flame, flame.v_template)
    assert 0.04 < float(a.unit) < 0.09  # the eye distance of an adult, meters
    bump = 0.005 * np.exp(-np.square(v - v[flame.landmarks["nose_tip"]]).sum(1) / (2 * 0.015**2))[:, None]
    field = LandmarkField(flame, v, v + bump * np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(v + field.displacement(v), v + bump * np.array([0.0, 0.0, 1.0]), atol=1e-9)
    # The hybrid runs Deformation Transfer on FLAME's own triangles too.
    hybrid = HybridTransfer(flame, v, v + bump * np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(hybrid.transfer(v), v + bump * np.array([0.0, 0.0, 1.0]), atol=1e-9)
    regions = {k: r for k, r in flame_regions(v).items() if not k.endswith("_ear")}  # e.g. hand-made regions
    earless = MorphableModel(flame.v_template, flame.faces, flame.shapedirs, 300, flame.posedirs, flame.J_regressor,
                             flame.weights, flame.kintree_table, regions)
    with pytest.raises(ValueError, match=r"lacks \['left_ear', 'right_ear'\].*regions="):
        LandmarkField(earless, v, v + bump)
