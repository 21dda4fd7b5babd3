"""lego.assets: one registry of the shipped files, and loaders with clear errors."""

from __future__ import annotations

import shutil

import pytest
import torch

from lego.assets import (
    DEFAULT_STYLE_PRESET,
    HEADS,
    SHIPPED_PRESETS,
    STYLE_PRESETS,
    dt_path,
    head_files,
    load_ds,
    load_encoder,
    load_exemplar,
    load_mage,
    load_model,
    load_style,
)
from lego.checkpoints import weights_id
from lego.recipes import RECIPES
from lego.styles import STYLES


def test_the_tiny_head_and_every_file_it_ships():
    tiny = head_files("tiny")
    assert set(HEADS) == {"tiny", "ict"} and tiny.styles == tuple(STYLES)
    for path in (tiny.model_path, tiny.ds_path(), tiny.mage_path, tiny.encoder_path, tiny.exemplar_dir):
        assert path.exists(), path
    for style in STYLES:
        assert (tiny.exemplar_dir / f"{style}.npz").is_file()
        for preset in SHIPPED_PRESETS:
            assert dt_path(style, preset).is_file(), (style, preset)
    # Nothing else ships: every D_T file belongs to a shipped recipe of a shipped style.
    shipped = {dt_path(s, p).name for s in STYLES for p in SHIPPED_PRESETS}
    assert {p.name for p in (tiny.folder() / "styles").glob("dt_*.pt")} == shipped
    assert DEFAULT_STYLE_PRESET in SHIPPED_PRESETS and STYLE_PRESETS == tuple(RECIPES)


def test_the_ict_head_ships_its_model_and_exemplars(tmp_path, monkeypatch):
    ict = head_files("ict")
    assert ict.model_path.is_file() and ict.styles == tuple(STYLES)
    assert all((ict.exemplar_dir / f"{style}.npz").is_file() for style in STYLES)
    assert ict.encoder_path == head_files("tiny").encoder_path  # it renders like the tiny head, shares its encoder
    assert load_model("ict").n_verts == 5268
    # A data folder without the D_S says how to get it back.
    (tmp_path / "ict").mkdir()
    shutil.copy(ict.model_path, tmp_path / "ict" / ict.model_file)
    monkeypatch.setenv("LEGO_DATA_ROOT", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="the ict head's D_S is missing.*lego pretrain --model ict"):
        load_ds("ict")


def test_loaders_bind_what_they_load_to_the_shipped_ds():
    model, ds = load_model("tiny"), load_ds("tiny")
    assert (model.n_shape, model.n_expr) == (ds.cfg.n_shape, ds.cfg.n_expr)
    mage = load_mage(ds=ds)
    assert mage.z_shape + mage.z_expr == ds.cfg.z_shape + ds.cfg.z_expr
    dt = load_style("goblin", ds)
    assert dt.cfg == ds.cfg and not dt.training and weights_id(dt) != weights_id(ds)
    assert torch.equal(load_style(str(dt_path("goblin", DEFAULT_STYLE_PRESET)), ds).deform.hyper[0][-1].bias,
                       dt.deform.hyper[0][-1].bias)
    enc = load_encoder()
    assert enc.frozen and not enc.training
    ex = load_exemplar("elf")
    assert ex.style == "elf" and ex.source.shape == model.v_template.shape


def test_bad_names_and_missing_files_say_what_to_do(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="unknown head 'flame': the shipped heads are ict, tiny"):
        head_files("flame")
    ds = load_ds()
    with pytest.raises(ValueError, match="unknown style 'gargoyle'"):
        load_style("gargoyle", ds)
    with pytest.raises(FileNotFoundError, match="make it with `lego finetune`"):
        load_style(str(tmp_path / "dt_mine.pt"), ds)
    with pytest.raises(ValueError, match="unknown style 'gargoyle'; shipped styles"):
        load_exemplar("gargoyle")
    with pytest.raises(ValueError, match="plain name"):
        load_exemplar("../elf")
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_model(tmp_path / "nope.pkl")
    (tmp_path / "model.obj").write_text("v 0 0 0\n")
    with pytest.raises(ValueError, match="expected ict or tiny, a FLAME .pkl or a lego .npz"):
        load_model(tmp_path / "model.obj")
    monkeypatch.setenv("LEGO_DATA", str(tmp_path / "empty"))  # the folder moves at run time
    with pytest.raises(FileNotFoundError, match="run `lego build-data`"):
        load_model("tiny")
    with pytest.raises(FileNotFoundError, match="the tiny head.s D_S is missing"):
        load_ds()
    with pytest.raises(FileNotFoundError, match="lego train-encoder"):
        load_encoder()
