"""The lego command: build-data reproduces the shipped data, demo writes a complete folder or nothing."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import assert_same_data

from lego.assets import head_files, load_ds
from lego.cli import main
from lego.mage import load_mage


def test_build_data_reproduces_the_shipped_file(tmp_path, capsys):
    # To DATA_ATOL, not bit for bit: another CPU rounds the last bits differently.
    assert main(["build-data", "--out", str(tmp_path)]) == 0
    assert_same_data(tmp_path / "tiny_head.npz", head_files("tiny").model_path)
    assert "tiny_head.npz" in capsys.readouterr().out
    shipped = head_files("tiny").model_path.parent / "exemplars"
    names = sorted(p.name for p in (tmp_path / "exemplars").iterdir())
    assert names == sorted(p.name for p in shipped.iterdir()) and "identity.obj" in names and len(names) == 11
    for name in names:
        assert_same_data(tmp_path / "exemplars" / name, shipped / name)


def test_demo_runs_the_main_job(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--model", "tiny", "--out", str(out), "--size", "96"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["vertices"] == 2289 and len(summary["styles"]) == 5
    for name in summary["files"]:
        assert (out / name).stat().st_size > 0, name
    names = set(summary["files"])
    assert {"styles.png", "blend.png", "talk.gif", "topologies.png", "face2_input_cloud.ply", "face1_goblin.obj",
            "rig/rig.glb", "rig/rig.json", "rig/neutral.obj"} <= names
    assert summary["model"] == "tiny" and summary["model_name"] == "tiny-synthetic-head"
    assert [f["input"] for f in summary["faces"]] == ["template", "simplified", "cloud"]
    from lego.mesh import load_mesh

    assert load_mesh(out / "face2_elf.obj").verts.shape == (2289, 3)
    assert load_mesh(out / "face2_input_cloud.ply").faces is None
    # Every stylized face is scored against the ground truth, and is closer to it than the unstyled input.
    fractions = [s["fraction"] for f in summary["faces"] for s in f["styles"].values()]
    assert len(fractions) == 15 and max(fractions) < 1.0
    # Measured 0.21 on average with the refined latent and the copy preset D_Ts.
    assert sum(fractions) / len(fractions) < 0.5
    page = (out / "index.html").read_text()
    assert all(f'src="{name}"' in page for name in ("styles.png", "blend.png", "talk.gif", "topologies.png"))
    assert all(f'href="{name}"' in page for name in [*summary["files"], "summary.json"])  # every file, linked


def test_failed_demo_leaves_nothing_behind(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LEGO_DATA", str(tmp_path / "no-data-here"))
    out = tmp_path / "demo"
    assert main(["demo", "--model", "tiny", "--out", str(out)]) == 2
    assert "build-data" in capsys.readouterr().err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # no staging folder left either


def test_failed_demo_keeps_an_earlier_result(tmp_path, monkeypatch):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    monkeypatch.setenv("LEGO_DATA", str(tmp_path / "no-data-here"))
    assert main(["demo", "--model", "tiny", "--out", str(out)]) == 2
    assert (out / "summary.json").read_text() == "{}"


def test_unknown_command_is_an_argparse_error():
    with pytest.raises(SystemExit):
        main(["frobnicate"])


def test_pretrain_command_writes_a_loadable_checkpoint(tmp_path, capsys):
    from lego.checkpoints import load_network

    out = tmp_path / "ds.pt"
    assert main(["pretrain", "--preset", "tiny", "--steps", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "loop2" in printed and "RMSE" in printed
    _, payload = load_network(out)
    assert payload["extra"]["step"] == 3
    assert main(["pretrain", "--steps", "0", "--out", str(tmp_path / "bad.pt")]) == 2
    assert "steps" in capsys.readouterr().err and not (tmp_path / "bad.pt").exists()


@pytest.mark.parametrize("preset", ["copy", "hybrid"])
def test_finetune_command_fits_to_a_transfer_for_steps(tmp_path, capsys, preset):
    from lego.checkpoints import read_checkpoint

    out = tmp_path / f"dt_{preset}.pt"
    assert main(["finetune", "--style", "elf", "--preset", preset, "--steps", "3", "--out", str(out)]) == 0
    assert "ground truth" in capsys.readouterr().out
    extra = read_checkpoint(out)["extra"]
    assert (extra["method"], extra["recipe"]) == ("distill", preset)
    assert extra["distill_config"]["transfer"] == preset and extra["distill_config"]["steps"] == 3
    assert len(extra["history"]["loss"]) == 3
    with pytest.raises(SystemExit):  # argparse: the field preset was dropped (the hybrid and auto beat it)
        main(["finetune", "--style", "elf", "--preset", "field", "--out", str(tmp_path / "f.pt")])
    assert "invalid choice: 'field'" in capsys.readouterr().err


def test_finetune_command_auto_preset_lets_a_second_pair_choose(tmp_path, capsys):
    from lego.assets import load_model
    from lego.checkpoints import read_checkpoint
    from lego.exemplar import make_exemplar, second_exemplar
    from lego.mesh import save_mesh

    out = tmp_path / "dt_auto.pt"
    assert main(["finetune", "--style", "ogre", "--preset", "auto", "--steps", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "--preset auto chose hybrid grid=" in printed and "ground truth" in printed
    config = read_checkpoint(out)["extra"]["distill_config"]
    head = load_model("tiny")
    # The field settings written are the ones the style's three validation pairs choose.
    from lego.exemplar import validation_exemplars
    from lego.transfers import FieldSettings, choose_prior

    validation = validation_exemplars(head, "ogre")
    first = make_exemplar(head, "ogre")
    choice = choose_prior(head, first.source, first.target, torch.stack([v.source for v in validation]),
                          torch.stack([v.target for v in validation]))
    assert config["transfer"] == "hybrid" and f"chose {choice.label}:" in printed
    # the settings a choice leaves out keep their defaults
    assert config["field"] == {**FieldSettings().kwargs(), **choice.settings}
    # auto's own fit: a pool of the model's faces; --steps still sets its length.
    assert (config["faces"], config["pool"], config["steps"]) == ("model", 3000, 2)
    faces = head.faces.numpy()
    for name, ex in (("me", make_exemplar(head, "ogre")), ("other", second_exemplar(head, "ogre"))):
        save_mesh(tmp_path / f"{name}.obj", ex.source.numpy(), faces)
        save_mesh(tmp_path / f"{name}_ogre.obj", ex.target.numpy(), faces)
    pair = ["--exemplar", str(tmp_path / "me.obj"), str(tmp_path / "me_ogre.obj")]
    second = ["--second-exemplar", str(tmp_path / "other.obj"), str(tmp_path / "other_ogre.obj")]
    assert main(["finetune", *pair, "--preset", "auto", "--out", str(tmp_path / "x.pt")]) == 2
    assert "--second-exemplar" in capsys.readouterr().err
    assert main(["finetune", *pair, *second, "--preset", "copy", "--out", str(tmp_path / "y.pt")]) == 2
    assert "only by --preset auto" in capsys.readouterr().err
    same = ["--second-exemplar", str(tmp_path / "me.obj"), str(tmp_path / "me_ogre.obj")]
    assert main(["finetune", *pair, *same, "--preset", "auto", "--out", str(tmp_path / "z.pt")]) == 2
    assert "other identities" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in ("x.pt", "y.pt", "z.pt"))
    mine = tmp_path / "mine.pt"
    # Two validation pairs: the flag repeated.
    assert main(["finetune", *pair, *second, *second, "--preset", "auto", "--steps", "2", "--fit-steps", "2",
                 "--out", str(mine)]) == 0
    assert "--preset auto chose hybrid" in capsys.readouterr().out and mine.is_file()


def test_finetune_command(tmp_path, capsys):
    from lego.assets import load_model
    from lego.exemplar import make_exemplar
    from lego.mesh import save_mesh

    out = tmp_path / "dt.pt"
    assert main(["finetune", "--style", "ogre", "--preset", "tiny", "--steps", "2", "--image-size", "48", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert out.exists() and "ground truth" in printed and "untouched D_S" in printed
    head = load_model("tiny")
    ex = make_exemplar(head, "elf")
    save_mesh(tmp_path / "a.obj", ex.source.numpy(), head.faces.numpy())
    save_mesh(tmp_path / "b.obj", ex.target.numpy()[:100], None)
    assert main(["finetune", "--exemplar", str(tmp_path / "a.obj"), str(tmp_path / "b.obj"), "--steps", "1"]) == 2
    assert "point cloud" in capsys.readouterr().err
    assert main(["finetune", "--steps", "1"]) == 2
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    assert main(["finetune", "--style", "elf", "--steps", "1", "--ds", str(tmp_path / "garbage.pt")]) == 2
    assert "not a lego checkpoint" in capsys.readouterr().err


def _user_pair_in_the_working_folder(tmp_path, monkeypatch, style: str) -> None:
    """The tiny head's ``style`` pair saved as ``me.obj`` and ``me_STYLE.obj``, and ``tmp_path`` the working folder."""
    from lego.assets import load_model
    from lego.exemplar import make_exemplar
    from lego.mesh import save_mesh

    head = load_model("tiny")
    ex = make_exemplar(head, style)
    save_mesh(tmp_path / "me.obj", ex.source.numpy(), head.faces.numpy())
    save_mesh(tmp_path / f"me_{style}.obj", ex.target.numpy(), head.faces.numpy())
    monkeypatch.chdir(tmp_path)


def test_finetune_command_on_a_user_pair_writes_into_the_working_folder(tmp_path, capsys, monkeypatch):
    from lego.assets import head_files
    from lego.checkpoints import load_dt, load_network

    _user_pair_in_the_working_folder(tmp_path, monkeypatch, "ogre")
    assert main(["finetune", "--exemplar", "me.obj", "me_ogre.obj", "--preset", "tiny", "--steps", "2", "--image-size", "48"]) == 0
    printed = capsys.readouterr().out
    # No procedural ground truth for a user's pair: only where the checkpoint went.
    assert "dt_me_ogre_tiny.pt" in printed and "ground truth" not in printed
    _, payload = load_dt(tmp_path / "dt_me_ogre_tiny.pt", load_network(head_files("tiny").ds_path())[0])
    assert payload["extra"]["style"] == "me_ogre" and payload["extra"]["z_ref"].shape[0] == 1


def test_finetune_without_a_preset_runs_the_one_shot_default(tmp_path, capsys, monkeypatch):
    """No flag but the pair: the oneshot recipe (the split, chosen on the style zoo), from that pair alone."""
    from lego.assets import head_files
    from lego.checkpoints import load_dt, load_network
    from lego.distill import DistillConfig

    _user_pair_in_the_working_folder(tmp_path, monkeypatch, "elf")
    assert main(["finetune", "--exemplar", "me.obj", "me_elf.obj", "--steps", "2", "--fit-steps", "2",
                 "--pool", "4"]) == 0
    assert "dt_me_elf_oneshot.pt" in capsys.readouterr().out
    _, payload = load_dt(tmp_path / "dt_me_elf_oneshot.pt", load_network(head_files("tiny").ds_path())[0])
    assert (payload["extra"]["method"], payload["extra"]["recipe"]) == ("distill", "oneshot")
    config = DistillConfig.from_dict(payload["extra"]["distill_config"])
    assert (config.transfer, config.pool, config.steps) == ("split", 4, 2)


def test_finetune_command_with_a_local_clip(tiny_clip, tmp_path, capsys):
    name, ckpt, folder = tiny_clip
    out = tmp_path / "dt_clip.pt"
    args = ["finetune", "--style", "elf", "--preset", "tiny", "--steps", "1", "--image-size", "48", "--out", str(out)]
    assert main(args + ["--clip-model", name, "--clip-weights", str(ckpt),
                        "--clip-config", str(folder / f"{name}.json")]) == 0
    assert out.exists() and "ground truth" in capsys.readouterr().out
    assert main(args + ["--clip-model", name]) == 2
    assert "random weights" in capsys.readouterr().err
    assert main(args + ["--clip-weights", str(ckpt)]) == 2
    assert "need --clip-model" in capsys.readouterr().err
    assert main(args + ["--clip-model", name, "--clip-weights", str(tmp_path / "missing.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_train_mage_command_writes_a_loadable_mage(tmp_path, capsys):
    out = tmp_path / "mage.pt"
    assert main(["train-mage", "--steps", "2", "--warm-start", "40", "--out", str(out)]) == 0
    assert "held-out L_enc" in capsys.readouterr().out
    mage = load_mage(out, ds=load_ds())
    assert mage.extra["train_config"]["steps"] == 2 and len(mage.extra["history"]["loss"]) == 2
    # An existing output is kept unless --force; a bad count is refused before any work.
    assert main(["train-mage", "--steps", "2", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["train-mage", "--steps", "0", "--out", str(tmp_path / "other.pt")]) == 2
    assert not (tmp_path / "other.pt").exists()
