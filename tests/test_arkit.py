"""lego.arkit: ARKit blendshape CSVs (Live Link Face's and MediaPipe's layouts) as the ICT head's expressions,
and ``lego animate --arkit`` up to the clip (the ICT head's D_S, MAGE and styles are not shipped yet)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import lego.arkit
import lego.commands.animate
from lego.animate import make_clip, open_jaw
from lego.arkit import ARKIT_NAMES, arkit_mapping, arkit_to_expression, load_arkit, normalise_name, read_arkit_csv
from lego.assets import load_model
from lego.cli import build_parser, main
from lego.mesh import save_mesh

#: A real Live Link Face header: 61 columns, the blendshapes in Epic's order, then head and eye rotations.
LIVE_LINK_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,EyeLookUpLeft,EyeSquintLeft,"
    "EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,EyeLookOutRight,EyeLookUpRight,EyeSquintRight,"
    "EyeWideRight,JawForward,JawRight,JawLeft,JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthRight,MouthLeft,"
    "MouthSmileLeft,MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,"
    "MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,MouthShrugUpper,"
    "MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,MouthUpperUpLeft,MouthUpperUpRight,"
    "BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,BrowOuterUpRight,CheekPuff,CheekSquintLeft,"
    "CheekSquintRight,NoseSneerLeft,NoseSneerRight,TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,"
    "LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll"
).split(",")


@pytest.fixture(scope="module")
def ict():
    return load_model("ict")


def _live_link(tmp_path: Path, frames: list[dict[str, float]], name: str = "take.csv") -> Path:
    """A Live Link Face CSV: one row per frame, ``frames[t]`` the non-zero cells by column name."""
    lines = [",".join(LIVE_LINK_HEADER)]
    for t, cells in enumerate(frames):
        row = {"Timecode": f"10:25:31:{t:02d}.345", "BlendShapeCount": "61", "HeadYaw": "0.21",
               "HeadPitch": "-0.08", "LeftEyeYaw": "-0.11", "RightEyeRoll": "0.02", **cells}
        lines.append(",".join(str(row.get(c, "0.000000")) for c in LIVE_LINK_HEADER))
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def _csv(tmp_path: Path, text: str, name: str = "take.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _index(model, name: str) -> int:
    return model.expression_names.index(name)


def test_every_arkit_face_name_but_tongue_out_maps_onto_the_ict_head(ict):
    mapping = arkit_mapping(ict)
    assert len(ARKIT_NAMES) == 52 and set(mapping) == set(ARKIT_NAMES)
    assert mapping["tongueOut"] == []  # ICT Face Model Light has no tongue
    assert all(mapping[n] for n in ARKIT_NAMES if n != "tongueOut")  # the other 51
    driven = sorted(i for indices in mapping.values() for i in indices)
    assert driven == list(range(ict.n_expr))  # each of ICT's 53 shapes by exactly one ARKit name
    names = ict.expression_names
    assert [names[i] for i in mapping["browInnerUp"]] == ["browInnerUp_L", "browInnerUp_R"]
    assert [names[i] for i in mapping["cheekPuff"]] == ["cheekPuff_L", "cheekPuff_R"]
    assert [names[i] for i in mapping["eyeBlinkLeft"]] == ["eyeBlink_L"]
    assert [names[i] for i in mapping["jawLeft"]] == ["jawLeft"]  # a direction, not a side


def test_the_docstring_table_is_the_mapping(ict):
    table = lego.arkit.__doc__.split("ARKit name          ICT expression(s)\n")[1].split("\n\n")[0]
    rows = [line.split(None, 1) for line in table.splitlines()]
    mapping = arkit_mapping(ict)
    assert [r[0] for r in rows] == list(ARKIT_NAMES)
    for arkit, shown in rows:
        assert shown == (", ".join(ict.expression_names[i] for i in mapping[arkit]) or "(none)"), arkit


def test_names_are_normalised_case_and_side():
    assert {normalise_name(n) for n in ("EyeBlinkLeft", "eyeBlinkLeft", "eyeBlink_L", " eyeblink_left ")} \
        == {"eyeblink_l"}
    assert normalise_name("MouthSmileRight") == normalise_name("mouthSmile_R") == "mouthsmile_r"
    assert normalise_name("JawLeft") == normalise_name("jaw_L") == "jawleft"
    assert normalise_name("BrowInnerUp") == "browinnerup"


def test_a_live_link_row_with_jaw_open_drives_jaw_open_alone(ict, tmp_path):
    path = _live_link(tmp_path, [{}, {"JawOpen": "1.000000"}, {}])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every Live Link column is known: no warning
        psi = load_arkit(path, ict)
    assert psi.shape == (3, ict.n_expr) and psi.dtype == np.float32
    expected = np.zeros((3, ict.n_expr), np.float32)
    expected[1, _index(ict, "jawOpen")] = 1.0
    np.testing.assert_array_equal(psi, expected)  # exact: weights are copied, head rotations ignored


def test_brow_inner_up_and_cheek_puff_drive_both_halves(ict, tmp_path):
    psi = load_arkit(_live_link(tmp_path, [{"BrowInnerUp": "0.7", "CheekPuff": "0.25"}]), ict)[0]
    assert psi[_index(ict, "browInnerUp_L")] == psi[_index(ict, "browInnerUp_R")] == np.float32(0.7)
    assert psi[_index(ict, "cheekPuff_L")] == psi[_index(ict, "cheekPuff_R")] == np.float32(0.25)
    assert np.count_nonzero(psi) == 4


def test_mediapipe_layout_gives_the_same_coefficients_as_live_link(ict, tmp_path):
    rng = np.random.default_rng(0)
    weights = rng.uniform(0, 1, (4, 51)).round(6)  # every ARKit name but tongueOut
    names = [n for n in ARKIT_NAMES if n != "tongueOut"]
    lines = ["_neutral," + ",".join(names)] + [f"{rng.uniform():.6f}," + ",".join(f"{w:.6f}" for w in row)
                                             for row in weights]
    mediapipe = load_arkit(_csv(tmp_path, "\n".join(lines) + "\n", "mediapipe.csv"), ict)
    live_link = load_arkit(_live_link(tmp_path, [{n[0].upper() + n[1:]: f"{w:.6f}" for n, w in zip(names, row)}
                                                 for row in weights]), ict)
    np.testing.assert_array_equal(mediapipe, live_link)
    smile = names.index("mouthSmileLeft")
    np.testing.assert_allclose(mediapipe[:, _index(ict, "mouthSmile_L")], weights[:, smile], atol=1e-7)


def test_eye_blink_left_closes_the_subjects_left_eye_at_plus_x(ict, tmp_path):
    beta = torch.zeros(1, ict.n_shape)
    rest = ict(beta, torch.zeros(1, ict.n_expr))[0]
    for column, sign in (("EyeBlinkLeft", 1.0), ("EyeBlinkRight", -1.0)):
        psi = torch.as_tensor(load_arkit(_live_link(tmp_path, [{column: "1"}], f"{column}.csv"), ict))
        moved = (ict(beta, psi)[0] - rest).norm(dim=1) > 1e-3  # metres: the lids move about 1 cm
        assert int(moved.sum()) > 50
        assert bool((sign * rest[moved, 0] > 0.01).all()), column  # lego's frame: the subject's left is +x


def test_unknown_columns_are_named_in_one_warning(ict, tmp_path):
    path = _csv(tmp_path, "Timecode,JawOpen,Confidence,mouthWhistle,HeadYaw\n00:00:00:00.000,0.5,0.9,0.1,0.3\n")
    with pytest.warns(UserWarning) as caught:
        psi = load_arkit(path, ict)
    assert len(caught) == 1
    message = str(caught[0].message)
    assert "Confidence" in message and "mouthWhistle" in message
    assert "Timecode" not in message and "HeadYaw" not in message
    assert psi[0, _index(ict, "jawOpen")] == 0.5


def test_tongue_out_is_unmapped_and_its_weight_reported(ict, tmp_path):
    with pytest.warns(UserWarning, match="no shape for tongueOut"):
        psi = load_arkit(_live_link(tmp_path, [{"TongueOut": "0.8"}]), ict)
    assert not psi.any()


@pytest.mark.parametrize("text, message", [
    ("Timecode,Foo,Bar\n00:00:00:00.000,1,2\n", "expected a header such as Live Link Face's"),
    ("", "is empty"),
    ("\n\n", "is empty"),
    ("Timecode,JawOpen,MouthClose\n", "has a header but no frames"),
    ("Timecode,JawOpen,MouthClose\n\n", "has a header but no frames"),
    ("JawOpen,jawOpen\n0,0\n", "names jawOpen twice"),
    ("JawOpen,MouthClose\n0.5\n", r"row 1 \(line 2\) has 1 cells"),
])
def test_files_without_frames_or_without_arkit_names_are_refused(ict, tmp_path, text, message):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the unknown Foo, Bar
        with pytest.raises(ValueError, match=message):
            load_arkit(_csv(tmp_path, text), ict)


@pytest.mark.parametrize("cell, message", [
    ("abc", "'abc' is not a number"),
    ("", "'' is not a number"),
    ("nan", "'nan' is not a finite number"),
    ("-inf", "'-inf' is not a finite number"),
    ("1.5", "1.5 is not an ARKit weight"),
    ("-0.2", "-0.2 is not an ARKit weight"),
])
def test_bad_cells_are_refused_naming_row_and_column(ict, tmp_path, cell, message):
    path = _csv(tmp_path, f"Timecode,MouthClose,JawOpen\n00:00:00:00.000,0,0.5\n00:00:00:01.000,0,{cell}\n")
    with pytest.raises(ValueError, match=rf"row 2 \(line 3\), column jawOpen: {message}"):
        load_arkit(path, ict)


def test_weights_a_rounding_outside_the_range_are_clipped(ict, tmp_path):
    names, weights = read_arkit_csv(_csv(tmp_path, "jawOpen,mouthClose\n1.0004,-0.0002\n"))
    assert names == ("jawOpen", "mouthClose")
    np.testing.assert_array_equal(weights, [[1.0, 0.0]])


def test_a_head_without_arkit_names_is_refused_before_the_file_is_read(ict, tmp_path):
    tiny = load_model("tiny")
    with pytest.raises(ValueError, match="none is an ARKit blendshape"):
        load_arkit(tmp_path / "missing.csv", tiny)
    with pytest.raises(ValueError, match="none is an ARKit blendshape"):
        arkit_to_expression(("jawOpen",), np.ones((1, 1)), tiny)
    with pytest.raises(ValueError, match=r"must be \(T, 1\)"):
        arkit_to_expression(("jawOpen",), np.ones((2, 3)), ict)


def test_the_take_becomes_a_clip_with_the_jaw_shut(ict, tmp_path):
    psi = load_arkit(_live_link(tmp_path, [{"JawOpen": "0.6"}, {"MouthSmileLeft": "1"}]), ict)
    clip = make_clip(psi, ict)
    assert len(clip) == 2 and torch.equal(clip.psi, torch.as_tensor(psi)) and not clip.jaw.any()
    verts = ict(torch.zeros(2, ict.n_shape), clip.psi)
    assert torch.equal(open_jaw(ict, verts, clip.jaw), verts)  # ICT has one joint: its jaw is jawOpen
    with pytest.raises(ValueError, match="no jaw joint"):
        open_jaw(ict, verts, 0.1)


def test_the_parser_takes_arkit_and_refuses_it_with_clip(capsys):
    args = build_parser().parse_args(["animate", "face.obj", "--style", "goblin", "--arkit", "take.csv",
                                      "--model", "ict", "--out", "talk.gif"])
    assert args.arkit == Path("take.csv") and args.clip is None and args.model == "ict"
    assert build_parser().parse_args(["animate", "face.obj", "--style", "goblin", "--out", "t.gif"]).arkit is None
    with pytest.raises(SystemExit) as stop:
        main(["animate", "face.obj", "--style", "goblin", "--clip", "talk", "--arkit", "take.csv", "--out", "t.gif"])
    assert stop.value.code == 2
    assert "--arkit: not allowed with argument --clip" in capsys.readouterr().err
    with pytest.raises(ValueError, match="give --clip or --arkit, not both"):
        lego.commands.animate.run_animation("face.obj", "t.gif", style="goblin", clip="talk", arkit="take.csv")


@pytest.fixture
def face(tmp_path):
    tiny = load_model("tiny")
    return save_mesh(tmp_path / "face.obj", tiny.v_template, tiny.faces)


@pytest.fixture
def no_networks(monkeypatch):
    """Loading D_S and MAGE fails the test: the checks come first."""
    def refuse(*args, **kwargs):
        raise AssertionError("the command loaded D_S and MAGE before checking --arkit")

    monkeypatch.setattr(lego.commands.animate.Stylizer, "default", classmethod(refuse))


@pytest.mark.parametrize("model, text, message", [
    ("tiny", "jawOpen\n0.5\n", "none is an ARKit blendshape"),
    ("ict", "Timecode,jawOpen\n00:00:00:00.000,oops\n", "row 1 (line 2), column jawOpen: 'oops' is not a number"),
    ("ict", "Timecode,Foo\n00:00:00:00.000,1\n", "expected a header such as"),
])
def test_the_command_refuses_a_bad_take_before_any_work(face, tmp_path, capsys, no_networks, model, text, message):
    take, out = _csv(tmp_path, text), tmp_path / "talk.gif"
    args = ["animate", str(face), "--style", "goblin", "--arkit", str(take), "--model", model, "--out", str(out)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the unknown column Foo
        assert main(args) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_the_command_drives_the_ict_head_with_the_take(face, tmp_path, monkeypatch, ict):
    """Up to the clip: the stylizer is a stand-in holding the ICT model, animate() records what it was given."""
    take = _live_link(tmp_path, [{"JawOpen": "0.4"}, {"BrowInnerUp": "0.9"}, {}])
    given = {}

    class Stop(Exception):
        pass

    def record(stylizer, face_mesh, style, clip):
        given.update(style=style, clip=clip)
        raise Stop

    monkeypatch.setattr(lego.commands.animate.Stylizer, "default",
                        classmethod(lambda cls, preset=None, head="tiny", max_fit_mm=None: type("S", (), {"model": ict})()))
    monkeypatch.setattr(lego.commands.animate, "animate", record)
    with pytest.raises(Stop):
        lego.commands.animate.run_animation(face, tmp_path / "talk.gif", style="elf", arkit=take, model="ict")
    clip = given["clip"]
    assert given["style"] == "elf" and len(clip) == 3 and not clip.jaw.any()
    np.testing.assert_array_equal(clip.psi.numpy(), load_arkit(take, ict))
    assert clip.psi[1, _index(ict, "browInnerUp_L")] == clip.psi[1, _index(ict, "browInnerUp_R")] == np.float32(0.9)
