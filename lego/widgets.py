"""ipywidgets front ends. Each panel is a factory around a plain update function.

The update functions take numbers and return pictures, so pytest checks them
without a browser; the factories only wire sliders to them.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from lego.morphable import MorphableModel


def morphable_face(
    model: MorphableModel,
    shape: Sequence[float] = (),
    expression: Sequence[float] = (),
    jaw: float = 0.0,
    neck_yaw: float = 0.0,
) -> np.ndarray:
    """Vertices ``(N, 3)`` of FLAME(beta, psi, theta) for slider values.

    Args:
        shape: the first identity coefficients (the rest are zero), in std units.
        expression: the first expression coefficients, in std units.
        jaw: jaw opening, radians (rotation about x).
        neck_yaw: head turn, radians (rotation about y).
    """
    beta = torch.tensor([list(shape)], dtype=torch.float32) if len(shape) else None
    psi = torch.tensor([list(expression)], dtype=torch.float32) if len(expression) else None
    pose = torch.zeros(1, 3 * model.n_joints)
    pose[0, 3 + 1] = float(neck_yaw)
    pose[0, 6 + 0] = float(jaw)
    with torch.no_grad():
        return model(beta, psi, pose)[0].numpy()


def render_morphable(model: MorphableModel, shape: Sequence[float] = (), expression: Sequence[float] = (),
                     jaw: float = 0.0, neck_yaw: float = 0.0, *, azimuth: float = 20.0, size: int = 256) -> np.ndarray:
    """The picture a morphable-model panel shows: ``(size, size, 3)`` uint8."""
    from lego.viz import render_mesh

    verts = morphable_face(model, shape, expression, jaw, neck_yaw)
    return render_mesh(verts, model.faces.numpy(), size=size, azimuth=azimuth)


def morphable_panel(model: MorphableModel, n_shape: int = 6, n_expr: int = 6, size: int = 256):
    """Sliders for the first identity / expression coefficients, the jaw and the neck.

    Returns an ``ipywidgets`` box; display it in a notebook.
    """
    import io

    import ipywidgets as w
    from PIL import Image

    names = model.component_names
    id_names = names.get("identity", [f"beta {i}" for i in range(model.n_shape)])
    ex_names = names.get("expression", [f"psi {i}" for i in range(model.n_expr)])
    style = {"description_width": "120px"}
    id_sliders = [w.FloatSlider(0.0, min=-3, max=3, step=0.1, description=id_names[i], style=style)
                  for i in range(min(n_shape, model.n_shape))]
    ex_sliders = [w.FloatSlider(0.0, min=-3, max=3, step=0.1, description=ex_names[i], style=style)
                  for i in range(min(n_expr, model.n_expr))]
    jaw = w.FloatSlider(0.0, min=0.0, max=0.5, step=0.02, description="jaw (rad)", style=style)
    yaw = w.FloatSlider(0.0, min=-0.8, max=0.8, step=0.05, description="neck yaw (rad)", style=style)
    azimuth = w.FloatSlider(20.0, min=-90, max=90, step=5, description="camera azimuth", style=style)
    image = w.Image(format="png", width=size, height=size)

    def update(*_):
        pic = render_morphable(model, [s.value for s in id_sliders], [s.value for s in ex_sliders],
                               jaw.value, yaw.value, azimuth=azimuth.value, size=size)
        buf = io.BytesIO()
        Image.fromarray(pic).save(buf, format="PNG")
        image.value = buf.getvalue()

    for s in (*id_sliders, *ex_sliders, jaw, yaw, azimuth):
        s.observe(update, names="value")
    update()
    controls = w.VBox([w.HTML("<b>identity</b>"), *id_sliders, w.HTML("<b>expression</b>"), *ex_sliders,
                       w.HTML("<b>pose and view</b>"), jaw, yaw, azimuth])
    return w.HBox([controls, image])
