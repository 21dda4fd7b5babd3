"""Widget update functions are plain functions: test them without a browser."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lego.widgets import morphable_face, morphable_panel, render_morphable


def test_morphable_face_matches_the_model(head):
    verts = morphable_face(head, shape=[1.0, -0.5], expression=[0.0, 2.0], jaw=0.2, neck_yaw=0.1)
    beta = torch.tensor([[1.0, -0.5]])
    psi = torch.tensor([[0.0, 2.0]])
    pose = torch.zeros(1, 15)
    pose[0, 4], pose[0, 6] = 0.1, 0.2
    assert np.allclose(verts, head(beta, psi, pose)[0].detach().numpy(), atol=1e-6)
    assert np.allclose(morphable_face(head), head.v_template.numpy())


def test_render_changes_with_the_sliders(head):
    neutral = render_morphable(head, size=96)
    smiling = render_morphable(head, expression=[0, 0, 0, 0, 0, 3.0], size=96)
    assert neutral.shape == (96, 96, 3) and neutral.dtype == np.uint8
    assert np.abs(neutral.astype(int) - smiling.astype(int)).sum() > 0


def test_panel_builds_and_updates(head):
    panel = morphable_panel(head, n_shape=2, n_expr=2, size=64)
    controls, image = panel.children
    first = image.value
    slider = [c for c in controls.children if getattr(c, "description", "") == "jaw (rad)"][0]
    slider.value = 0.4
    assert image.value != first and image.value[:4] == b"\x89PNG"


def test_studio_session_updates_are_the_library_results():
    from lego.mesh import Mesh
    from lego.stylize import Stylizer, blend
    from lego.widgets import StudioSession

    s = Stylizer.default(head="tiny")
    session = StudioSession(s, ["goblin", "elf"])
    session.random_face(3)
    verts, faces = session.update([1.0, 0.0])
    same = s.stylize(session.face, "goblin", expression=np.zeros(s.model.n_expr))
    np.testing.assert_allclose(verts, same.verts, atol=1e-6)
    assert np.array_equal(faces, s.model.faces.numpy())
    mixed, _ = session.update([2.0, 2.0])  # normalized: an even blend
    even = s.stylize(session.face, blend([s.style("goblin"), s.style("elf")], [0.5, 0.5]),
                     expression=np.zeros(s.model.n_expr))
    np.testing.assert_allclose(mixed, even.verts, atol=1e-6)
    smile, _ = session.update([1.0, 0.0], expression=[0, 0, 0, 0, 0, 2.5], jaw=0.2)
    assert np.abs(smile - verts).max() > 1e-3
    cloud = Mesh(session.face.verts[::3], None)
    session.set_face(cloud)
    pts, none = session.update([0.0, 1.0], topology="input")
    assert none is None and pts.shape == cloud.verts.shape


def test_studio_rejects_bad_settings():
    import pytest

    from lego.stylize import Stylizer
    from lego.widgets import StudioSession

    s = Stylizer.default(head="tiny")
    with pytest.raises(ValueError, match="one to three"):
        StudioSession(s, ["goblin", "elf", "ogre", "alien"])
    session = StudioSession(s, ["goblin"])
    with pytest.raises(ValueError, match="no face"):
        session.update([1.0])
    session.random_face(0)
    with pytest.raises(ValueError, match="weights"):
        session.update([0.0])
    with pytest.raises(ValueError, match="topology"):
        session.update([1.0], topology="loop2")


def _tiny_stylizer():
    """The tiny head's stylizer: the studio's default is the main job's head, ICT."""
    from lego.stylize import Stylizer

    return Stylizer.default(head="tiny")


def test_style_studio_panel_builds_updates_and_exports(tmp_path):
    from lego.widgets import style_studio

    panel = style_studio(_tiny_stylizer(), styles=("goblin", "elf"), n_expr=2, size=64)
    controls, picture = panel.children
    image, mixture = picture.children
    assert (image.layout.width, image.layout.height) == ("64px", "64px")  # shown as rendered, never stretched
    assert mixture.value == "style mix: goblin 100%"
    first = image.value
    sliders = {getattr(c, "description", ""): c for c in controls.children}
    sliders["elf"].value = 0.7
    assert image.value != first and image.value[:4] == b"\x89PNG"
    assert mixture.value == "style mix: goblin 59%, elf 41%"
    second = image.value
    sliders["jaw (rad)"].value = 0.3
    assert image.value != second
    row = [c for c in controls.children if hasattr(c, "children") and any(
        getattr(x, "description", "") == "export" for x in c.children)][0]
    row.children[0].value = str(tmp_path / "mine.obj")
    row.children[1].click()
    from lego.mesh import load_mesh

    assert load_mesh(tmp_path / "mine.obj").verts.shape == (2289, 3)
    # By default every expression of the model has its slider (the tiny head's twelve).
    every = style_studio(_tiny_stylizer(), styles=("goblin",), size=64).children[0]
    expressions = panel.session.stylizer.model.component_names["expression"]
    assert sum(getattr(c, "description", "") in expressions for c in every.children) == len(expressions) == 12


def test_studio_blends_weights_that_do_not_round_to_one():
    from lego.stylize import Stylizer
    from lego.widgets import StudioSession

    session = StudioSession(Stylizer.default(head="tiny"), ["goblin", "elf", "cartoon"])
    session.random_face(0)
    verts, _ = session.update([0.5, 0.5, 0.1])  # normalized: 0.4545..., rounded keys sum to 0.9999
    assert np.isfinite(verts).all()


def test_the_ict_heads_sliders_are_blend_weights_and_it_has_no_jaw_slider():
    from lego.assets import load_model
    from lego.widgets import expression_slider_range

    ict = load_model("ict")
    assert expression_slider_range(ict) == (0.0, 1.0, 0.05)  # ARKit weights, not std units
    panel = morphable_panel(ict, n_shape=1, n_expr=3, size=64)
    controls, image = panel.children
    sliders = {c.description: c for c in controls.children if hasattr(c, "max")}
    assert "jaw (rad)" not in sliders and "neck yaw (rad)" not in sliders  # no joints to turn
    blink = sliders["browInnerUp_L"]
    assert (blink.min, blink.max) == (0.0, 1.0)
    first = image.value
    blink.value = 1.0
    assert image.value != first
    jaw = ict.expression_names.index("jawOpen")
    opened = morphable_face(ict, expression=[1.0 if i == jaw else 0.0 for i in range(jaw + 1)])
    assert np.abs(opened - ict.v_template.numpy()).max() > 0.005  # the jaw opens through its blend shape
    with pytest.raises(ValueError, match="no jaw or neck joint"):
        morphable_face(ict, jaw=0.2)
