"""A stylized rig for animators: the stylized neutral face plus one stylized target per expression and the jaw.

``export_blendshapes(stylizer, face, style, out)`` writes ``out/``:

* ``neutral.obj``: the face stylized with a neutral expression (template topology);
* ``expr_NN_NAME.obj``: the stylized face with expression component NN at
  ``amplitude`` (its displacement from ``neutral`` is the blend shape), and
  ``jaw.obj``: the jaw opened by ``jaw_angle`` radians through the model's skinning;
* ``rig.glb``: one glTF 2.0 binary with the neutral mesh and every target as a
  morph target (``POSITION`` deltas, named in ``mesh.extras.targetNames``), written
  with pygltflib, so Blender, three.js or any glTF viewer opens it and drives
  the weights;
* ``rig.json``: the target names, amplitudes and the style.

Because LeGO keeps D_S's latent space, a stylized target is D_T at
``z = [z_s; M_exp(psi_k)]``: the style's own version of that expression, not
the neutral style plus the human expression's displacement.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lego.animate import open_jaw
from lego.mesh import save_mesh
from lego.morphable import MAX_JAW_RADIANS, check_coefficients
from lego.stylize import Stylizer
from lego.utils import atomic_dir, check_output_dir

__all__ = ["RIG_OWNER", "export_blendshapes", "read_rig_glb"]

RIG_OWNER = "lego export-rig"


def _glb(neutral: np.ndarray, faces: np.ndarray, targets: list[np.ndarray], names: list[str]) -> bytes:
    """A GLB with one mesh, its faces, and ``targets`` as morph targets (position deltas)."""
    import pygltflib as G

    verts = neutral.astype(np.float32)
    idx = faces.astype(np.uint32).reshape(-1)
    deltas = [(t - neutral).astype(np.float32) for t in targets]
    blobs = [idx.tobytes(), verts.tobytes(), *(d.tobytes() for d in deltas)]
    offsets = np.cumsum([0] + [len(b) for b in blobs])
    views = [G.BufferView(buffer=0, byteOffset=int(offsets[0]), byteLength=len(blobs[0]),
                          target=G.ELEMENT_ARRAY_BUFFER)]
    views += [G.BufferView(buffer=0, byteOffset=int(offsets[i]), byteLength=len(blobs[i]), target=G.ARRAY_BUFFER)
              for i in range(1, len(blobs))]
    accessors = [G.Accessor(bufferView=0, componentType=G.UNSIGNED_INT, count=int(idx.size), type=G.SCALAR)]
    for i, arr in enumerate([verts, *deltas], start=1):
        accessors.append(G.Accessor(bufferView=i, componentType=G.FLOAT, count=len(arr), type=G.VEC3,
                                    min=arr.min(0).tolist(), max=arr.max(0).tolist()))
    primitive = G.Primitive(attributes=G.Attributes(POSITION=1), indices=0,
                            targets=[{"POSITION": 2 + k} for k in range(len(deltas))])
    mesh = G.Mesh(primitives=[primitive], weights=[0.0] * len(deltas), extras={"targetNames": names},
                  name="stylized_face")
    gltf = G.GLTF2(scene=0, scenes=[G.Scene(nodes=[0])], nodes=[G.Node(mesh=0, name="stylized_face")],
                   meshes=[mesh], accessors=accessors, bufferViews=views,
                   buffers=[G.Buffer(byteLength=int(offsets[-1]))],
                   asset=G.Asset(generator="lego export-rig", version="2.0"))
    gltf.set_binary_blob(b"".join(blobs))
    return b"".join(gltf.save_to_bytes())


def read_rig_glb(path: str | Path) -> dict[str, Any]:
    """Read a rig GLB back with pygltflib: ``{"neutral" (N, 3), "faces" (F, 3), "targets" {name: (N, 3)}}``.

    The targets are absolute positions (neutral + the stored delta), to compare with the OBJ files.
    """
    import pygltflib as G

    gltf = G.GLTF2().load(str(path))
    blob = gltf.binary_blob()

    def read(index: int, dtype: Any, width: int) -> np.ndarray:
        acc = gltf.accessors[index]
        view = gltf.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start).reshape(acc.count, width)

    prim = gltf.meshes[0].primitives[0]
    neutral = read(prim.attributes.POSITION, np.float32, 3)
    faces = read(prim.indices, np.uint32, 1).reshape(-1, 3).astype(np.int64)
    names = gltf.meshes[0].extras.get("targetNames", [])
    targets = {name: neutral + read(t["POSITION"] if isinstance(t, dict) else t.POSITION, np.float32, 3)
               for name, t in zip(names, prim.targets)}
    return {"neutral": neutral, "faces": faces, "targets": targets}


def export_blendshapes(stylizer: Stylizer, face: Any, style: Any, out: str | Path, *, amplitude: float = 2.0,
                       jaw_angle: float = 0.3, z: torch.Tensor | None = None) -> dict[str, Any]:
    """Write a stylized blend-shape rig of ``face`` in ``style`` to the folder ``out`` (see the module docstring).

    Args:
        stylizer: a :class:`lego.stylize.Stylizer`.
        face: a :class:`~lego.mesh.Mesh` in any topology (ignored when ``z`` is given).
        style: a style name, D_T file or network.
        amplitude: each expression target's coefficient, in the model's std units.
        jaw_angle: the jaw target's opening, radians.

    Returns:
        The rig summary (also ``rig.json``): target names, files, amplitudes.

    The folder is new, empty or an earlier rig's; it appears only when complete.
    """
    out = Path(out)
    check_output_dir(out, owner=RIG_OWNER)
    check_coefficients(amplitude, "the amplitude (--amplitude)")
    check_coefficients(jaw_angle, "the jaw angle (--jaw)", MAX_JAW_RADIANS)
    model = stylizer.model
    dt = stylizer.style(style)
    e = model.n_expr
    names = model.component_names.get("expression", [f"psi{i}" for i in range(e)])
    with torch.no_grad():
        z = stylizer.encode(face.verts, face.faces) if z is None else z
        psi = torch.cat([torch.zeros(1, e), amplitude * torch.eye(e)])
        shapes = dt.deform_template(model, stylizer.with_expression(z, psi))
        jaw = open_jaw(model, shapes[:1], jaw_angle)[0]
    neutral = shapes[0].numpy()
    faces = model.faces.numpy()
    target_names = [n.replace(" ", "_") for n in names] + ["jaw_open_pose"]
    targets = [s.numpy() for s in shapes[1:]] + [jaw.numpy()]
    summary = {"style": str(style) if isinstance(style, (str, Path)) else "custom D_T", "amplitude": amplitude,
               "jaw_angle": jaw_angle, "targets": target_names, "vertices": int(len(neutral)), "files": []}
    with atomic_dir(out, owner=RIG_OWNER) as stage:
        save_mesh(stage / "neutral.obj", neutral, faces)
        summary["files"].append("neutral.obj")
        for i, (name, target) in enumerate(zip(target_names, targets)):
            fname = "jaw.obj" if i == e else f"expr_{i:02d}_{name}.obj"
            save_mesh(stage / fname, target, faces)
            summary["files"].append(fname)
        (stage / "rig.glb").write_bytes(_glb(neutral, faces, targets, target_names))
        summary["files"] += ["rig.glb", "rig.json"]
        (stage / "rig.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
