"""lego.animate: clips on the model's expression basis, frames through D_T and the jaw's skinning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lego.animate import CLIPS, Clip, animate, make_clip
from lego.mesh import Mesh
from lego.metrics import held_out_coefficients


@pytest.fixture(scope="module")
def setup(stylizer):
    s = stylizer
    shape, _ = held_out_coefficients(s.model, 1, expression_std=0.0)
    face = Mesh(s.model(shape)[0].detach(), s.model.faces)
    return s, face, s.encode(face.verts, face.faces)


@pytest.mark.parametrize("name", CLIPS)
def test_named_clips_start_at_rest_and_move(setup, name):
    s, _, _ = setup
    clip = make_clip(name, s.model, frames=12)
    assert clip.psi.shape == (12, s.model.n_expr) and clip.jaw.shape == (12,)
    # Exact by construction: every named curve is a multiple of sin(pi t) or sin(6 pi t) at t = 0.
    assert torch.all(clip.psi[0] == 0) and clip.jaw[0] == 0  # loops from the rest pose
    assert clip.psi.abs().sum() + clip.jaw.abs().sum() > 0


def test_rest_frame_is_the_stylized_neutral_face(setup):
    s, face, z = setup
    frames = animate(s, face, "goblin", "smile", z=z)
    neutral = s.stylize(face, "goblin", expression=np.zeros(s.model.n_expr), z=None).verts
    np.testing.assert_allclose(frames[0].numpy(), neutral, atol=1e-6)
    assert frames.shape == (24, s.model.n_verts, 3)


def test_jaw_moves_the_chin_not_the_crown(setup):
    s, face, z = setup
    frames = animate(s, face, "elf", "jaw", z=z)
    peak = int(make_clip("jaw", s.model).jaw.argmax())
    moved = (frames[peak] - frames[0]).norm(dim=-1)
    chin, forehead = s.model.regions["chin"], s.model.regions["forehead"]
    assert float(moved[chin].mean()) > 0.004  # metres: millimetres of jaw drop at 0.3 rad
    top = s.model.v_template[:, 1] > s.model.v_template[:, 1].max() - 0.02
    assert float(moved[top].max()) < 1e-4
    assert float(moved[forehead].mean()) < 0.1 * float(moved[chin].mean())


def test_user_array_clip_and_bad_clips(setup):
    s, face, z = setup
    e = s.model.n_expr
    own = np.zeros((3, e + 1), np.float32)
    own[1, 0], own[2, e] = 2.0, 0.2
    clip = make_clip(own, s.model)
    assert len(clip) == 3 and float(clip.jaw[2]) == pytest.approx(0.2)
    assert animate(s, face, "ogre", clip, z=z).shape == (3, s.model.n_verts, 3)
    with pytest.raises(ValueError, match="unknown clip"):
        make_clip("dance", s.model)
    with pytest.raises(ValueError, match="clip array"):
        make_clip(np.zeros((3, e + 2)), s.model)
    with pytest.raises(ValueError, match="finite"):
        Clip(torch.full((2, e), float("nan")), torch.zeros(2))


@pytest.mark.parametrize("name", CLIPS)
def test_named_clips_drive_the_ict_heads_arkit_shapes_not_a_jaw_angle(name):
    from lego.assets import load_model

    ict = load_model("ict")  # ARKit blend shapes, weights in [0, 1]; no jaw joint
    clip = make_clip(name, ict, frames=12)
    driven = [ict.expression_names[i] for i in torch.nonzero(clip.psi.abs().sum(0)).flatten().tolist()]
    assert driven and float(clip.psi.min()) >= 0 and float(clip.psi.max()) <= 1  # within the shapes' range
    assert torch.count_nonzero(clip.jaw) == 0  # the jaw opens through jawOpen, not by an angle
    assert torch.allclose(clip.psi[0], torch.zeros(ict.n_expr), atol=1e-6)  # starts at rest
    expected = {"talk": "jawOpen", "smile": "mouthSmile_L", "surprise": "browInnerUp_R", "jaw": "jawOpen"}[name]
    assert expected in driven
