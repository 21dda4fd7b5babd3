"""ipywidgets front ends. Each panel is a factory around a plain update function.

The update functions take numbers and return pictures, so pytest checks them
without a browser; the factories only wire sliders to them.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from lego.animate import open_jaw
from lego.mesh import Mesh, load_mesh, save_mesh
from lego.morphable import MorphableModel
from lego.stylize import Stylizer, blend, displace_points, locate_points
from lego.viz import render_mesh, render_points

__all__ = ["expression_slider_range", "morphable_face", "render_morphable", "morphable_panel", "StudioSession",
           "render_studio", "style_studio"]

#: FLAME's joints (global, neck, jaw, ...): the neck and jaw sliders need at least the jaw.
_NECK, _JAW = 1, 2


def expression_slider_range(model: MorphableModel) -> tuple[float, float, float]:
    """``(min, max, step)`` of an expression slider: a blend weight in [0, 1] on a head whose expressions
    are blend shapes (ICT's ARKit shapes), +-3 std on a head of zero-mean normal coefficients."""
    return (0.0, 1.0, 0.05) if model.expression_prior == "blendshape" else (-3.0, 3.0, 0.1)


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
    if model.n_joints > _JAW:  # a head without FLAME's joints (ICT) turns and opens by its blend shapes only
        pose[0, 3 * _NECK + 1] = float(neck_yaw)
        pose[0, 3 * _JAW] = float(jaw)
    elif jaw or neck_yaw:
        raise ValueError(f"the model {model.name!r} has no jaw or neck joint; its jaw opens through its expressions")
    with torch.no_grad():
        return model(beta, psi, pose)[0].numpy()


def render_morphable(model: MorphableModel, shape: Sequence[float] = (), expression: Sequence[float] = (),
                     jaw: float = 0.0, neck_yaw: float = 0.0, *, azimuth: float = 20.0, size: int = 256) -> np.ndarray:
    """The picture a morphable-model panel shows: ``(size, size, 3)`` uint8."""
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
    lo, hi, step = expression_slider_range(model)
    ex_sliders = [w.FloatSlider(0.0, min=lo, max=hi, step=step, description=ex_names[i], style=style)
                  for i in range(min(n_expr, model.n_expr))]
    jointed = model.n_joints > _JAW
    jaw = w.FloatSlider(0.0, min=0.0, max=0.5, step=0.02, description="jaw (rad)", style=style, disabled=not jointed)
    yaw = w.FloatSlider(0.0, min=-0.8, max=0.8, step=0.05, description="neck yaw (rad)", style=style,
                        disabled=not jointed)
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
    pose = [jaw, yaw] if jointed else []  # no joints to turn: the sliders would do nothing
    controls = w.VBox([w.HTML("<b>identity</b>"), *id_sliders, w.HTML("<b>expression</b>"), *ex_sliders,
                       w.HTML("<b>pose and view</b>"), *pose, azimuth])
    return w.HBox([controls, image])


# -- the style studio ------------------------------------------------------------------------------


class StudioSession:
    """What the style studio keeps between updates, so one update costs a D_T pass and a render.

    Caches the current face's MAGE latent and, for ``topology="input"``, where
    its vertices sit on MAGE's reconstruction; and blended D_T by weights.
    """

    def __init__(self, stylizer, styles: Sequence[str]) -> None:
        if not 1 <= len(styles) <= 3:
            raise ValueError(f"the studio blends one to three styles, got {list(styles)}")
        self.stylizer, self.styles = stylizer, list(styles)
        for s in self.styles:
            stylizer.style(s)  # load and check each D_T up front
        self.face = None
        self._z = None
        self._input_map = None
        self._blends: dict[tuple[float, ...], object] = {}

    def set_face(self, face) -> None:
        """Use ``face`` (a :class:`~lego.mesh.Mesh`, any topology or a cloud) from now on."""
        self.face = face
        self._z = self.stylizer.encode(face.verts, face.faces)
        self._input_map = None

    def random_face(self, seed: int) -> None:
        """A random identity with a neutral expression (seeded), in the template topology."""
        model = self.stylizer.model
        beta, _ = model.sample_coefficients(1, generator=torch.Generator().manual_seed(int(seed)))
        with torch.no_grad():
            self.set_face(Mesh(model(beta)[0], model.faces))

    def style_for(self, weights: Sequence[float]):
        """The D_T of these weights over ``styles`` (normalized to sum 1; a single style as is)."""
        w = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
        if len(w) != len(self.styles) or not w.sum() > 0:
            raise ValueError(f"give {len(self.styles)} non-negative weights, not all zero; got {list(weights)}")
        key = tuple(np.round(w / w.sum(), 4))
        if key not in self._blends:
            nets = [self.stylizer.style(s) for s in self.styles]
            exact = [k / sum(key) for k in key]  # the rounded key, renormalized: sums to 1 to rounding
            self._blends[key] = blend(nets, exact) if sum(k > 0 for k in key) > 1 else nets[int(np.argmax(key))]
        return self._blends[key]

    def update(self, weights: Sequence[float], expression: Sequence[float] = (), jaw: float = 0.0,
               topology: str = "template") -> tuple[np.ndarray, np.ndarray | None]:
        """The stylized face for slider values: ``(verts (M, 3), faces or None)``.

        ``expression``: the first psi coefficients (the rest zero; none given: neutral);
        ``jaw``: radians; ``topology``: ``"template"`` or ``"input"`` (the face's own vertices).
        """
        if self.face is None:
            raise ValueError("no face yet: call random_face(seed) or set_face(mesh) first")
        if topology not in ("template", "input"):
            raise ValueError(f"topology must be 'template' or 'input', got {topology!r}")
        st, model = self.stylizer, self.stylizer.model
        dt = self.style_for(weights)
        tf = model.faces.numpy()
        with torch.no_grad():
            z = st.with_expression(self._z, list(expression)[: model.n_expr] if len(expression) else [0.0])
            styled = open_jaw(model, dt.deform_template(model, z), float(jaw))[0].numpy()
            if topology == "template":
                return styled, tf
            if self._input_map is None:  # once per face: the input's vertices on MAGE's reconstruction
                recon = st.ds.deform_template(model, self._z)[0].double().numpy()
                self._input_map = (recon, locate_points(recon, tf, self.face.verts))
            recon, located = self._input_map
            return displace_points(self.face.verts, located, styled - recon, tf), self.face.faces


def render_studio(session: StudioSession, weights: Sequence[float], expression: Sequence[float] = (),
                  jaw: float = 0.0, topology: str = "template", *, azimuth: float = 25.0,
                  size: int = 256) -> np.ndarray:
    """The picture the studio shows: ``(size, size, 3)`` uint8 (a cloud is drawn as points)."""
    verts, faces = session.update(weights, expression, jaw, topology)
    if faces is None:
        return render_points(verts, size=size, azimuth=azimuth, point_size=2)
    return render_mesh(verts, faces, size=size, azimuth=azimuth)


def _studio_picture(size: int):
    """The studio's picture and the style-mix line under it. The picture is a fixed ``size`` px box:
    as a flex item of the controls' row it would stretch to the controls' height."""
    import ipywidgets as w

    image = w.Image(format="png", width=size, height=size,
                    layout=w.Layout(width=f"{size}px", height=f"{size}px", object_fit="contain"))
    return image, w.HTML("")


def _style_mix(styles: Sequence[str], weights: Sequence[float]) -> str:
    """``"style mix: goblin 59%, elf 41%"``: the weights as the blend uses them, normalized to sum 1."""
    return "style mix: " + ", ".join(f"{name} {x / sum(weights):.0%}" for name, x in zip(styles, weights) if x)


def _png(picture: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(picture).save(buffer, format="PNG")
    return buffer.getvalue()


def style_studio(stylizer: Stylizer | None = None, styles: Sequence[str] = ("goblin", "elf", "cartoon"), *,
                 n_expr: int | None = None, size: int = 256, seed: int = 0):
    """The style studio: pick a face, blend up to three styles, drive expressions and the jaw, export.

    Controls: a seed (random identity) or a file path (OBJ/PLY/GLB, any
    topology); one weight slider per style, with the normalized weights shown under the
    picture; the first ``n_expr`` expression sliders (None: every expression of the model)
    and the jaw; the output topology; an export button writing the current face to
    ``studio_face.obj`` (or the path typed beside it). A new face or file says it is working
    while it renders. The picture is shown at ``size`` x ``size`` pixels, as rendered.
    Returns an ``ipywidgets`` box; the update logic is :meth:`StudioSession.update`.
    """
    import ipywidgets as w

    stylizer = stylizer or Stylizer.default()
    session = StudioSession(stylizer, styles)
    session.random_face(seed)
    model = stylizer.model
    names = model.component_names.get("expression", [f"psi {i}" for i in range(model.n_expr)])
    lay = {"description_width": "110px"}
    seed_box = w.IntText(seed, description="face seed", style=lay)
    path_box = w.Text("", placeholder="or a face file (OBJ/PLY/GLB)", description="face file", style=lay)
    load_button = w.Button(description="load file")
    weights = [w.FloatSlider(1.0 if i == 0 else 0.0, min=0, max=1, step=0.05, description=s, style=lay)
               for i, s in enumerate(styles)]
    count = model.n_expr if n_expr is None else min(n_expr, model.n_expr)
    lo, hi, step = expression_slider_range(model)
    expr = [w.FloatSlider(0.0, min=lo, max=hi, step=step, description=names[i], style=lay) for i in range(count)]
    jointed = model.n_joints > _JAW
    jaw = w.FloatSlider(0.0, min=0.0, max=0.4, step=0.02, description="jaw (rad)", style=lay, disabled=not jointed)
    topology = w.ToggleButtons(options=["template", "input"], description="output", style=lay)
    azimuth = w.FloatSlider(25.0, min=-90, max=90, step=5, description="camera azimuth", style=lay)
    out_box = w.Text("studio_face.obj", description="export to", style=lay)
    export_button = w.Button(description="export")
    status = w.HTML("")
    image, mixture = _studio_picture(size)

    def values():
        ws = [s.value for s in weights]
        return (ws if sum(ws) > 0 else [1.0] + [0.0] * (len(ws) - 1)), [s.value for s in expr], jaw.value, topology.value

    def update(*_):
        mixture.value = _style_mix(styles, values()[0])
        image.value = _png(render_studio(session, *values(), azimuth=azimuth.value, size=size))

    def on_seed(change):
        status.value = f"<i>making face {change['new']}...</i>"  # shown while it renders
        session.random_face(change["new"])
        update()
        status.value = ""

    def on_load(_):
        status.value = f"<i>reading {path_box.value}...</i>"
        try:
            session.set_face(load_mesh(path_box.value))
        except (ValueError, FileNotFoundError) as exc:
            status.value = f"<span style='color:#b00'>{exc}</span>"
            return
        update()
        status.value = f"loaded {path_box.value}"

    def on_export(_):
        verts, faces = session.update(*values())
        status.value = f"wrote {save_mesh(out_box.value, verts, faces)}"

    seed_box.observe(on_seed, names="value")
    load_button.on_click(on_load)
    export_button.on_click(on_export)
    for s in (*weights, *expr, jaw, topology, azimuth):
        s.observe(update, names="value")
    update()
    controls = w.VBox([w.HTML("<b>face</b>"), seed_box, w.HBox([path_box, load_button]),
                       w.HTML("<b>style weights</b> (normalized to sum 1)"), *weights,
                       w.HTML("<b>expression</b>"), *expr, *([jaw] if jointed else []), topology, azimuth,
                       w.HBox([out_box, export_button]), status])
    panel = w.HBox([controls, w.VBox([image, mixture], layout=w.Layout(align_items="flex-start"))],
                   layout=w.Layout(align_items="flex-start"))
    panel.session = session  # for tests and for users who want the numbers behind the picture
    return panel
