"""Widget update functions are plain functions: test them without a browser."""

from __future__ import annotations

import numpy as np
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
