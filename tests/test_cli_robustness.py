"""What a bad-input and fault run found: no user work lost to a bad path, a kill or a bad pair.

Every refusal here happens before any training step, exits with code 2 and a
message saying what is wrong, and leaves the user's files as they were.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from lego.assets import head_files
from lego.cli import main
from lego.demo import DEMO_OWNER
from lego.exemplar import make_exemplar
from lego.mesh import save_mesh
from lego.utils import OUTPUT_MARKER, atomic_dir, atomic_path, check_output_dir


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# ------------------------------------------------------------------ 1. unwritable outputs


@pytest.mark.parametrize("command", [["pretrain", "--steps", "2"], ["finetune", "--style", "elf", "--steps", "2"],
                                     ["train-encoder", "--steps", "2"]])
def test_an_output_under_a_regular_file_is_refused_before_training(tmp_path, capsys, command):
    (tmp_path / "notes.txt").write_text("mine")
    start = time.perf_counter()
    assert main(command + ["--out", str(tmp_path / "notes.txt" / "out.pt")]) == 2
    err = capsys.readouterr().err
    assert "notes.txt is a file, not a folder" in err and "step" not in err
    assert time.perf_counter() - start < 30  # refused up front, not after training
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_an_output_that_is_a_folder_is_refused(tmp_path, capsys):
    assert main(["pretrain", "--steps", "2", "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err


# ------------------------------------------------------------------ 2. the demo's folder


def test_demo_leaves_a_users_file_and_folder_alone(tmp_path, capsys, monkeypatch):
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "thesis.txt").write_text("years")
    assert main(["demo", "--model", "tiny", "--out", str(tmp_path / "notes.txt")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["demo", "--model", "tiny", "--out", str(tmp_path / "work")]) == 2
    assert "did not write" in capsys.readouterr().err
    monkeypatch.chdir(tmp_path / "work")
    assert main(["demo", "--model", "tiny", "--out", "."]) == 2
    assert "working folder" in capsys.readouterr().err
    assert main(["demo", "--model", "tiny", "--out", ".."]) == 2
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert (tmp_path / "work" / "thesis.txt").read_text() == "years"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "work"]  # no staging left


def test_only_a_marked_output_folder_is_replaced(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out, owner=DEMO_OWNER) as stage:
        (stage / "a.txt").write_text("first")
    assert (out / OUTPUT_MARKER).read_text().strip() == DEMO_OWNER
    assert oct(out.stat().st_mode & 0o777) == oct(0o777 & ~_umask()), "folders are shared like files"
    with atomic_dir(out, owner=DEMO_OWNER) as stage:
        (stage / "b.txt").write_text("second")
    assert sorted(p.name for p in out.iterdir()) == sorted([OUTPUT_MARKER, "b.txt"])
    with pytest.raises(ValueError, match="did not write"):
        check_output_dir(out, owner="lego something-else")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert check_output_dir(empty, owner=DEMO_OWNER) == empty
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "out"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_concurrent_commits_into_one_folder_both_succeed_and_leave_nothing(tmp_path):
    out, errors = tmp_path / "same", []

    def work(i: int) -> None:
        try:
            with atomic_dir(out, owner=DEMO_OWNER) as stage:
                for k in range(50):
                    (stage / f"{i}_{k}.txt").write_text(str(k))
        except Exception as exc:  # collected: a thread's exception would be lost
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    names = {p.name for p in out.iterdir()} - {OUTPUT_MARKER}
    assert len(names) == 50 and len({n.split("_")[0] for n in names}) == 1  # one whole run, not a mix
    assert [p.name for p in tmp_path.iterdir()] == ["same"]


# ------------------------------------------------------------------ 3. shipped files and existing outputs


def test_pretrain_without_out_keeps_the_shipped_ds(capsys):
    shipped = head_files("tiny").ds_path()
    before = _digest(shipped)
    assert main(["pretrain", "--steps", "2"]) == 2
    err = capsys.readouterr().err
    assert "shipped" in err and "--force" in err and "bound to its weights" in err
    assert _digest(shipped) == before


def test_existing_outputs_need_force(tmp_path, capsys):
    out = tmp_path / "ds.pt"
    out.write_bytes(b"an older run")
    assert main(["pretrain", "--steps", "1", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err and out.read_bytes() == b"an older run"
    assert main(["build-data"]) == 2 and "--force" in capsys.readouterr().err
    assert main(["train-encoder", "--steps", "1"]) == 2 and "--force" in capsys.readouterr().err
    assert main(["pretrain", "--steps", "1", "--out", str(out), "--force"]) == 0
    assert out.read_bytes() != b"an older run"


# ------------------------------------------------------------------ 4. interrupted training keeps its work


def test_resume_says_when_there_is_nothing_to_resume(tmp_path, capsys):
    assert main(["pretrain", "--steps", "1", "--resume", "--out", str(tmp_path / "new.pt")]) == 0
    assert "no checkpoint" in capsys.readouterr().err and (tmp_path / "new.pt").exists()


def test_sigterm_saves_a_resumable_checkpoint(tmp_path):
    out = tmp_path / "ds.pt"
    env = {**os.environ, "LEGO_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "lego.cli", "pretrain", "--steps", "400", "--checkpoint-every",
                             "1", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                            text=True)
    deadline = time.time() + 240
    while not out.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted after step" in err and "--resume" in err
    from lego.checkpoints import read_checkpoint

    extra = read_checkpoint(out)["extra"]
    assert 1 <= extra["step"] < 400 and "optimizer" in extra
    assert not [p for p in tmp_path.iterdir() if p.name != "ds.pt"], "no temporary files left"


def test_interrupt_in_the_library_checkpoints_and_resumes_bit_identically(head, tmp_path, monkeypatch):
    # Within one process (one machine): resume is bit-identical there, not across CPUs.
    import lego.pretrain as P
    from lego.nets import SurfaceDeformationNetwork
    from lego.utils import TrainingInterrupted

    cfg = P.PretrainConfig(steps=8, batch_size=2, points_per_face=64, checkpoint_every=100)
    straight = SurfaceDeformationNetwork.for_model(head, seed=1)
    P.pretrain(head, straight, cfg, progress=False)
    real_step = P._pretrain_step

    def step_then_ctrl_c(step, *args):
        real_step(step, *args)
        if step == 2:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(P, "_pretrain_step", step_then_ctrl_c)
    # A background job (CI) may start with SIGINT ignored, which training respects: act like a terminal.
    handler_before = signal.signal(signal.SIGINT, signal.default_int_handler)
    net = SurfaceDeformationNetwork.for_model(head, seed=1)
    try:
        with pytest.raises(TrainingInterrupted) as stop:
            P.pretrain(head, net, cfg, checkpoint_path=tmp_path / "ds.pt", progress=False)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back after training
    finally:
        signal.signal(signal.SIGINT, handler_before)
    assert stop.value.step == 3 and stop.value.checkpoint == tmp_path / "ds.pt"
    monkeypatch.setattr(P, "_pretrain_step", real_step)
    resumed = SurfaceDeformationNetwork.for_model(head, seed=5)
    P.pretrain(head, resumed, cfg, checkpoint_path=tmp_path / "ds.pt", resume=True, progress=False)
    for key, value in straight.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[key]), key


# ------------------------------------------------------------------ 7. silent wrong results


def _user_pair(head, tmp_path: Path, style: str, scale: float = 1.0, names=("me.obj", "me_styled.obj")):
    ex = make_exemplar(head, style)
    faces = head.faces.numpy()
    save_mesh(tmp_path / names[0], ex.source.numpy() * scale, faces)
    save_mesh(tmp_path / names[1], ex.target.numpy() * scale, faces)
    return [str(tmp_path / n) for n in names]


def test_a_user_pair_named_like_a_shipped_style_gets_no_ground_truth(head, tmp_path, capsys):
    pair = _user_pair(head, tmp_path, "elf", names=("elf_source.obj", "elf.obj"))
    out = tmp_path / "dt.pt"
    assert main(["finetune", "--exemplar", *pair, "--preset", "tiny", "--steps", "1", "--image-size", "32", "--out", str(out)]) == 0
    assert "ground truth" not in capsys.readouterr().out and out.exists()


@pytest.mark.parametrize("scale, what", [(1e6, "bounding box"), (1e-3, "bounding box"), (0.0, "bounding box")])
def test_a_pair_in_other_units_or_collapsed_is_refused(head, tmp_path, capsys, scale, what):
    pair = _user_pair(head, tmp_path, "ogre", scale=scale)
    assert main(["finetune", "--exemplar", *pair, "--steps", "1", "--out", str(tmp_path / "dt.pt")]) == 2
    err = capsys.readouterr().err
    assert what in err and "meters" in err and not (tmp_path / "dt.pt").exists()


def test_a_pair_far_from_the_template_is_refused(head, tmp_path):
    from lego.exemplar import load_exemplar_pair

    ex = make_exemplar(head, "ogre")
    save_mesh(tmp_path / "a.obj", ex.source.numpy() + [5.0, 0, 0], head.faces.numpy())
    save_mesh(tmp_path / "b.obj", ex.target.numpy() + [5.0, 0, 0], head.faces.numpy())
    with pytest.raises(ValueError, match="template's frame"):
        load_exemplar_pair(head, tmp_path / "a.obj", tmp_path / "b.obj")


# ------------------------------------------------------------------ 8. messages, not tracebacks


@pytest.mark.parametrize("device, message", [("cuda", "CUDA is not available"), ("cuda:7", "CUDA"),
                                             ("tpu9", "unknown device"), ("meta", "not supported")])
def test_unusable_devices_get_a_message(tmp_path, capsys, device, message):
    if device.startswith("cuda") and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert main(["finetune", "--style", "elf", "--steps", "1", "--device", device,
                 "--out", str(tmp_path / "dt.pt")]) == 2
    assert message in capsys.readouterr().err


def test_a_path_is_not_a_style(tmp_path, capsys):
    assert main(["finetune", "--style", "../exemplars/goblin", "--steps", "1", "--out", str(tmp_path / "x.pt")]) == 2
    assert "plain name" in capsys.readouterr().err
    assert main(["finetune", "--style", "gargoyle", "--steps", "1", "--out", str(tmp_path / "x.pt")]) == 2
    assert "unknown style" in capsys.readouterr().err


def test_a_film_ds_is_pointed_at_an_option_the_cli_has(head, tmp_path, capsys):
    from lego.checkpoints import save_checkpoint
    from lego.nets import SurfaceDeformationNetwork

    film = SurfaceDeformationNetwork.for_model(head, conditioning="film")
    save_checkpoint(tmp_path / "film.pt", film)
    args = ["finetune", "--style", "elf", "--preset", "tiny", "--steps", "1", "--image-size", "32", "--ds", str(tmp_path / "film.pt")]
    assert main(args + ["--out", str(tmp_path / "a.pt")]) == 2
    assert "--train deform" in capsys.readouterr().err
    assert main(args + ["--out", str(tmp_path / "b.pt"), "--train", "deform"]) == 0


# ------------------------------------------------------------------ 9. leftovers of killed runs


def test_stale_temporaries_of_killed_writers_are_cleaned(tmp_path):
    dead, live = _dead_pid(), os.getpid()
    stale_file = tmp_path / f".ds.pt.lego-tmp-{dead}-abc.pt"
    stale_dir = tmp_path / f".demo.lego-tmp-{dead}-xyz"
    busy_file = tmp_path / f".ds.pt.lego-tmp-{live}-busy.pt"  # a writer still at work: kept
    stale_file.write_bytes(b"half")
    stale_dir.mkdir()
    (stale_dir / "a.png").write_bytes(b"half")
    busy_file.write_bytes(b"busy")
    with atomic_path(tmp_path / "ds.pt") as tmp:
        tmp.write_bytes(b"whole")
    with atomic_dir(tmp_path / "demo", owner=DEMO_OWNER) as stage:
        (stage / "x.txt").write_text("x")
    assert not stale_file.exists() and not stale_dir.exists() and busy_file.exists()
    assert (tmp_path / "ds.pt").read_bytes() == b"whole"
    assert oct((tmp_path / "ds.pt").stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def test_resume_refuses_a_file_without_pretraining_state(tmp_path, capsys):
    import shutil

    copy = tmp_path / "dt.pt"
    shutil.copy(head_files("tiny").dt_path("elf", "tiny"), copy)
    before = _digest(copy)
    assert main(["pretrain", "--steps", "2", "--resume", "--out", str(copy)]) == 2
    assert "no pretraining state" in capsys.readouterr().err and _digest(copy) == before


def test_an_ignored_sigint_stays_ignored(head):
    # nohup / a background job: Ctrl-C is not meant for this process, so training must not react to it.
    from lego.utils import deferred_interrupts

    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with deferred_interrupts() as stop_requested:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            assert not stop_requested()
            assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL  # SIGTERM still saves
    finally:
        signal.signal(signal.SIGINT, before)


# ------------------------------------------------------------------ 10. hostile or careless values (issue 28)


def _face(head, tmp_path: Path) -> Path:
    return save_mesh(tmp_path / "face.obj", head.v_template.numpy(), head.faces.numpy())


def _no_work(monkeypatch):
    """Fail the test if a command gets as far as loading the shipped models."""
    import lego.stylize

    def refuse(*args, **kwargs):
        raise AssertionError("the command loaded the models before checking its options")

    monkeypatch.setattr(lego.stylize.Stylizer, "default", classmethod(refuse))


@pytest.mark.parametrize("args, message", [
    (["stylize", "{face}", "--style", "goblin", "--expression", "1e30,1e30"], "--expression must lie within"),
    (["stylize", "{face}", "--style", "goblin", "--expression", "nan"], "finite"),
    (["export-rig", "{face}", "--style", "goblin", "--amplitude", "1e20"], "--amplitude must lie within"),
    (["export-rig", "{face}", "--style", "goblin", "--jaw", "3"], "--jaw must lie within"),
    (["blend", "{face}", "--styles", "goblin,elf", "--weights", "1e9,-999999999"], "each in [-1, 2]"),
    (["animate", "{face}", "--style", "goblin", "--size", "0"], "--size must be an integer from 16"),
    (["animate", "{face}", "--style", "goblin", "--fps", "nan"], "--fps must be a number"),
    (["animate", "{face}", "--style", "goblin", "--frames", "0"], "--frames must be an integer"),
])
def test_absurd_values_are_refused_before_any_work(head, tmp_path, capsys, monkeypatch, args, message):
    _no_work(monkeypatch)
    face = _face(head, tmp_path)
    out = tmp_path / ("out.gif" if args[0] == "animate" else "rig" if args[0] == "export-rig" else "out.obj")
    assert main([a.format(face=face) for a in args] + ["--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_coefficients_beyond_the_range_are_refused_by_the_library_too(head):
    from lego.animate import make_clip
    from lego.morphable import MAX_COEFFICIENT
    from lego.stylize import Stylizer, blend

    stylizer = Stylizer.default(refine_steps=0, head="tiny")
    with pytest.raises(ValueError, match="within"):
        stylizer.expression_latent([MAX_COEFFICIENT * 2])
    stylizer.expression_latent([MAX_COEFFICIENT])  # the edge of the range is allowed
    with pytest.raises(ValueError, match="jaw angles"):
        make_clip(torch.cat([torch.zeros(3, head.n_expr), torch.full((3, 1), 2.0)], 1), head)
    goblin, elf = stylizer.style("goblin"), stylizer.style("elf")
    with pytest.raises(ValueError, match=r"in \[-1, 2\]"):
        blend([goblin, elf], [3.0, -2.0])
    blend([goblin, elf], [1.5, -0.5])  # extrapolation by half a style is fine


def test_a_dt_with_non_finite_weights_is_refused_when_loaded(tmp_path):
    from lego.assets import dt_path, load_ds
    from lego.checkpoints import load_dt

    payload = torch.load(dt_path("elf", "tiny"), weights_only=True)
    name = next(iter(payload["state_dict"]))
    payload["state_dict"][name] = payload["state_dict"][name].clone()
    payload["state_dict"][name].view(-1)[0] = float("nan")
    torch.save(payload, tmp_path / "dt_nan.pt")
    with pytest.raises(ValueError, match=f"'{name}' holds NaN or infinite values"):
        load_dt(tmp_path / "dt_nan.pt", load_ds())


def test_disk_errors_and_a_bad_thread_count_are_messages_not_tracebacks(head, tmp_path, capsys, monkeypatch):
    import errno

    import lego.commands.stylize

    face = _face(head, tmp_path)

    def full_disk(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(lego.commands.stylize, "save_mesh", full_disk)
    out = tmp_path / "out.obj"
    assert main(["stylize", "--model", "tiny", str(face), "--style", "goblin", "--refine-steps", "0", "--out", str(out)]) == 2
    assert "lego stylize: error: [Errno 28] No space left on device" in capsys.readouterr().err
    assert not out.exists()
    monkeypatch.setenv("LEGO_THREADS", "abc")
    assert main(["stylize", "--model", "tiny", str(face), "--style", "goblin", "--out", str(out)]) == 2
    assert "LEGO_THREADS must be a positive integer, got 'abc'" in capsys.readouterr().err
    # import lego with it warns instead of failing (a notebook keeps working)
    proc = subprocess.run([sys.executable, "-c", "import lego"], env={**os.environ, "LEGO_THREADS": "abc"},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "LEGO_THREADS must be a positive integer" in proc.stderr


def test_a_dangling_symlink_at_out_is_not_replaced_without_force(head, tmp_path, capsys):
    out = tmp_path / "out.obj"
    out.symlink_to(tmp_path / "missing-target.obj")
    assert main(["stylize", "--model", "tiny", str(_face(head, tmp_path)), "--style", "goblin", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err and out.is_symlink()


def test_the_meshes_folder_error_names_its_own_option(head, tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    args = ["animate", str(_face(head, tmp_path)), "--style", "goblin", "--out", str(tmp_path / "a.gif"),
            "--meshes", str(tmp_path / "mine")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "--meshes" in err and "--out" not in err


def test_stale_temporaries_with_brackets_in_the_name_are_cleaned(tmp_path):
    dead = _dead_pid()
    stale = tmp_path / f".face[1].obj.lego-tmp-{dead}-abc.obj"
    stale.write_bytes(b"half")
    with atomic_path(tmp_path / "face[1].obj") as tmp:
        tmp.write_bytes(b"whole")
    assert not stale.exists() and (tmp_path / "face[1].obj").read_bytes() == b"whole"


def test_an_unfinished_pretraining_is_refused_downstream_unless_allowed(tmp_path, capsys):
    from lego.checkpoints import read_checkpoint
    from lego.pretrain import check_finished, unfinished_steps

    ds = tmp_path / "ds.pt"
    assert main(["pretrain", "--steps", "4", "--out", str(ds), "--eval-faces", "1"]) == 0
    assert unfinished_steps(read_checkpoint(ds)) is None
    check_finished(ds)  # a finished run passes
    payload = torch.load(ds, weights_only=True)
    payload["extra"]["step"] = 1  # what an interrupted run leaves: one step of four
    torch.save(payload, ds)
    capsys.readouterr()
    assert main(["train-mage", "--steps", "1", "--ds", str(ds), "--out", str(tmp_path / "m.pt")]) == 2
    err = capsys.readouterr().err
    assert "unfinished pretraining (step 1 of 4)" in err and "--allow-unfinished" in err
    assert not (tmp_path / "m.pt").exists()
    with pytest.warns(UserWarning, match="used as it is"):
        check_finished(ds, allow_unfinished=True)


def test_a_face_off_the_template_frame_is_pointed_at_align(head, tmp_path, capsys):
    face = save_mesh(tmp_path / "cm.obj", head.v_template.numpy() * 100, head.faces.numpy())
    assert main(["stylize", "--model", "tiny", str(face), "--style", "goblin", "--out", str(tmp_path / "o.obj")]) == 2
    assert "--align" in capsys.readouterr().err


@pytest.mark.parametrize("turn", [("x", 90), ("x", 180), ("z", 90), ("mirror", "z")])
def test_a_face_turned_or_facing_backwards_is_refused_without_align(head, tmp_path, capsys, turn):
    # A held-out face: the frame check (centroid, size) passes, only the fit's residual tells (measured on
    # the tiny head, the mesh form: 0.1 mm RMS in the right frame, 3.5-10 mm turned or backwards;
    # benchmarks/frame_check.py gives every form).
    from scipy.spatial.transform import Rotation

    from lego.metrics import held_out_coefficients

    beta, psi = held_out_coefficients(head, 1, seed=43_000)
    with torch.no_grad():
        v = head(beta, psi)[0].double().numpy()
    f, c = head.faces.numpy(), v.mean(0)
    if turn[0] == "mirror":  # facing backwards: mirrored front to back, the triangles turned to match
        v, f = v * [1.0, 1.0, -1.0] + [0.0, 0.0, 2 * c[2]], f[:, ::-1]
    else:
        v = (v - c) @ Rotation.from_euler(turn[0], turn[1], degrees=True).as_matrix().T + c
    face = save_mesh(tmp_path / "turned.obj", v, f)
    args = ["stylize", "--model", "tiny", str(face), "--style", "goblin", "--out", str(tmp_path / "o.obj")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "mm RMS from the head fitted to them" in err and "--align" in err and not (tmp_path / "o.obj").exists()
    assert main(args + ["--max-fit-mm", "0"]) == 0  # the check off: it runs, on the user's word


def test_a_face_in_the_right_frame_reports_how_well_it_was_fitted(head, tmp_path, capsys):
    from lego.commands.stylize import run_stylize

    face = save_mesh(tmp_path / "f.obj", head.v_template.numpy(), head.faces.numpy())
    report = run_stylize(face, tmp_path / "o.obj", styles=["goblin"], model="tiny")
    assert 0 <= report["fit_mm"] < 1.0  # measured 0.1 mm
    assert main(["stylize", "--model", "tiny", str(face), "--style", "goblin", "--out", str(tmp_path / "p.obj"),
                 "--max-fit-mm", "-1"]) == 2
    assert "--max-fit-mm) must be a positive number" in capsys.readouterr().err
    assert main(["stylize", "--model", "tiny", str(face), "--style", "goblin", "--out", str(tmp_path / "p.obj")]) == 0
    assert "mm RMS from the face" in capsys.readouterr().out


def test_vertices_used_by_no_face_are_ignored_with_a_warning(head, tmp_path):
    import numpy as np

    from lego.stylize import Stylizer

    verts = np.concatenate([head.v_template.numpy(), [[0.0, 0.0, 0.0]]])
    stylizer = Stylizer.default(refine_steps=0, head="tiny")
    with pytest.warns(UserWarning, match="1 of the face's 2290 vertices are used by no triangle"):
        z = stylizer.encode(verts, head.faces.numpy())
    torch.testing.assert_close(z, stylizer.encode(head.v_template.numpy(), head.faces.numpy()))


def test_lego_threads_caps_torch_and_blas():
    code = ("import lego, threadpoolctl, torch; "
            "print(torch.get_num_threads(), sorted({i['num_threads'] for i in threadpoolctl.threadpool_info()}))")
    proc = subprocess.run([sys.executable, "-c", code], env={**os.environ, "LEGO_THREADS": "1"},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["1", "[1]"], proc.stdout
