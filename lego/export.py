"""A stylized rig for animators: the stylized neutral face plus one stylized target per expression.

``export_blendshapes(stylizer, face, style, out)`` writes ``out/``:

* ``neutral.obj``: the face stylized with a neutral expression (template topology);
* ``expr_NN_NAME.obj``: the stylized face with expression NN at ``amplitude`` (its
  displacement from ``neutral`` is the blend shape), NAME the model's expression name
  (:attr:`~lego.morphable.MorphableModel.expression_names`, spaces as ``_``);
* ``jaw.obj``, only for a head whose jaw is a skinned joint its expressions do not name
  (:func:`jaw_target_name`: the tiny head and FLAME, not ICT, whose ``jawOpen`` is an
  expression): the jaw opened by ``jaw_angle`` radians through the model's skinning;
* ``rig.glb``: one glTF 2.0 binary (:func:`rig_glb`, pygltflib) with the neutral mesh, its
  smooth vertex normals and every target as a morph target (``POSITION`` and ``NORMAL``
  deltas), named in ``mesh.extras.targetNames`` by the expression names (the jaw's
  ``jawOpen``), so Blender imports them as shape keys and three.js as its
  ``morphTargetDictionary``; the Khronos glTF validator reports no error on it
  (tests/test_rig_clients.py, ``make rig-clients``);
* ``rig.json``: the target names in the GLB's order, their OBJ files, the amplitude,
  the jaw and the style.

Because LeGO keeps D_S's latent space, a stylized target is D_T at
``z = [z_s; M_exp(psi_k)]``: the style's own version of that expression, not
the neutral style plus the human expression's displacement.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import trimesh

from lego.animate import JAW_JOINT, open_jaw
from lego.mesh import save_mesh
from lego.morphable import MAX_JAW_RADIANS, MorphableModel, check_coefficients
from lego.stylize import Stylizer
from lego.utils import atomic_dir, check_output_dir

__all__ = ["RIG_OWNER", "JAW_TARGET", "jaw_target_name", "target_file_names", "vertex_normals", "rig_glb",
           "read_rig_glb", "default_amplitude", "rig_targets", "export_blendshapes"]

RIG_OWNER = "lego export-rig"
#: The skinned jaw's target name: ARKit's, so a client retargeting ARKit weights drives it.
JAW_TARGET = "jawOpen"


def jaw_target_name(model: MorphableModel) -> str | None:
    """The name of the rig's skinned-jaw target, or ``None`` where the rig has none.

    A jaw target exists only where the model has a jaw joint (FLAME's layout, joint
    :data:`~lego.animate.JAW_JOINT`) that skins some vertices, and no expression already
    named :data:`JAW_TARGET`: the tiny head and FLAME get one; ICT (one root joint, its
    ``jawOpen`` a blend shape) gets none, so no client sees two jaws.
    """
    if model.n_joints <= JAW_JOINT or float(model.weights[:, JAW_JOINT].max()) <= 0.0:
        return None
    return None if JAW_TARGET in model.expression_names else JAW_TARGET


def target_file_names(names: Sequence[str], jaw: str | None) -> list[str]:
    """The OBJ file of each target: ``expr_NN_NAME.obj`` for the expressions ``names``, ``jaw.obj`` last if ``jaw``."""
    # Spaces and path characters out of the file name only; the GLB keeps the names as they are.
    files = [f"expr_{i:02d}_{re.sub(r'[^A-Za-z0-9_.-]', '_', n)}.obj" for i, n in enumerate(names)]
    return files + (["jaw.obj"] if jaw else [])


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smooth unit vertex normals ``(N, 3)`` float32 of the mesh ``verts (N, 3)``, ``faces (F, 3)`` (trimesh's,
    area-weighted over each vertex's faces)."""
    normals = np.asarray(trimesh.Trimesh(verts, faces, process=False).vertex_normals, dtype=np.float64)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    # glTF requires unit normals: a vertex on no face or only degenerate ones gets +z rather than zero.
    normals = np.where(length > 1e-12, normals / np.maximum(length, 1e-12), [0.0, 0.0, 1.0])
    return normals.astype(np.float32)


def _pad4(blob: bytes) -> bytes:
    # Every buffer view must start 4-byte aligned (glTF); float32 and uint32 blocks already are.
    return blob + b"\0" * (-len(blob) % 4)


def rig_glb(neutral: np.ndarray, faces: np.ndarray, targets: Sequence[np.ndarray], names: Sequence[str]) -> bytes:
    """A GLB with one mesh and ``targets`` as its morph targets.

    Args:
        neutral: ``(N, 3)`` vertices, meters.
        faces: ``(F, 3)`` triangle vertex indices.
        targets: ``(N, 3)`` vertices of each target, meters (stored as deltas from ``neutral``).
        names: one name per target (``mesh.extras.targetNames``).

    The primitive has ``POSITION`` (with min/max) and unit ``NORMAL``; each target has a
    ``POSITION`` delta (with min/max) and a ``NORMAL`` delta (its normals minus the neutral's),
    every target the same two, and ``mesh.weights`` one zero per target.
    """
    import pygltflib as G

    if len(targets) != len(names):
        raise ValueError(f"{len(targets)} targets but {len(names)} names")
    verts = np.asarray(neutral, dtype=np.float32)
    faces = np.asarray(faces)
    normals = vertex_normals(verts, faces)
    arrays: list[np.ndarray] = [verts, normals]
    for target in targets:
        target = np.asarray(target, dtype=np.float32)
        arrays += [target - verts, vertex_normals(target, faces) - normals]
    idx = faces.astype(np.uint32).reshape(-1)
    blobs = [_pad4(idx.tobytes()), *(_pad4(a.tobytes()) for a in arrays)]
    offsets = np.cumsum([0] + [len(b) for b in blobs])
    views = [G.BufferView(buffer=0, byteOffset=int(offsets[i]), byteLength=len(blobs[i]),
                          target=G.ELEMENT_ARRAY_BUFFER if i == 0 else G.ARRAY_BUFFER) for i in range(len(blobs))]
    accessors = [G.Accessor(bufferView=0, componentType=G.UNSIGNED_INT, count=int(idx.size), type=G.SCALAR)]
    for i, arr in enumerate(arrays):
        # Positions (base and deltas) must carry min/max; normals and their deltas need not.
        bounds = dict(min=arr.min(0).tolist(), max=arr.max(0).tolist()) if i % 2 == 0 else {}
        accessors.append(G.Accessor(bufferView=i + 1, componentType=G.FLOAT, count=len(arr), type=G.VEC3, **bounds))
    primitive = G.Primitive(attributes=G.Attributes(POSITION=1, NORMAL=2), indices=0,
                            targets=[{"POSITION": 3 + 2 * k, "NORMAL": 4 + 2 * k} for k in range(len(targets))])
    mesh = G.Mesh(primitives=[primitive], weights=[0.0] * len(targets), extras={"targetNames": list(names)},
                  name="stylized_face")
    gltf = G.GLTF2(scene=0, scenes=[G.Scene(nodes=[0])], nodes=[G.Node(mesh=0, name="stylized_face")],
                   meshes=[mesh], accessors=accessors, bufferViews=views,
                   buffers=[G.Buffer(byteLength=int(offsets[-1]))],
                   asset=G.Asset(generator=RIG_OWNER, version="2.0"))
    gltf.set_binary_blob(b"".join(blobs))
    return b"".join(gltf.save_to_bytes())


def read_rig_glb(path: str | Path) -> dict[str, Any]:
    """Read a rig GLB back with pygltflib.

    Returns:
        ``{"neutral" (N, 3), "normals" (N, 3), "faces" (F, 3), "targets" {name: (N, 3)},
        "target_normals" {name: (N, 3)}}``: positions in meters and unit normals, the targets'
        absolute (neutral + the stored delta, to compare with the OBJ files), in the GLB's order.
        A target without ``NORMAL`` (a GLB not written here) gets the neutral's normals.
    """
    import pygltflib as G

    gltf = G.GLTF2().load(str(path))
    blob = gltf.binary_blob()

    def read(index: int, dtype: Any, width: int) -> np.ndarray:
        acc = gltf.accessors[index]
        view = gltf.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start).reshape(acc.count, width)

    def attribute(target: Any, key: str) -> int | None:
        return target.get(key) if isinstance(target, dict) else getattr(target, key, None)

    prim = gltf.meshes[0].primitives[0]
    neutral = read(prim.attributes.POSITION, np.float32, 3)
    normals = read(prim.attributes.NORMAL, np.float32, 3) if prim.attributes.NORMAL is not None else None
    faces = read(prim.indices, np.uint32, 1).reshape(-1, 3).astype(np.int64)
    names = (gltf.meshes[0].extras or {}).get("targetNames", [])
    targets, target_normals = {}, {}
    for name, t in zip(names, prim.targets or []):
        targets[name] = neutral + read(attribute(t, "POSITION"), np.float32, 3)
        if normals is not None:
            key = attribute(t, "NORMAL")
            target_normals[name] = normals + read(key, np.float32, 3) if key is not None else normals.copy()
    return {"neutral": neutral, "normals": normals, "faces": faces, "targets": targets,
            "target_normals": target_normals}


def default_amplitude(model: MorphableModel) -> float:
    """An expression target's default coefficient: 1 (the whole blend shape) on a head whose expressions
    are blend weights in [0, 1] (ICT's ARKit shapes), 2 std on a head of zero-mean normal coefficients."""
    return 1.0 if model.expression_prior == "blendshape" else 2.0


def rig_targets(stylizer: Stylizer, dt: Any, z: torch.Tensor, *, amplitude: float, jaw_angle: float = 0.3
                ) -> tuple[np.ndarray, list[np.ndarray], list[str]]:
    """A stylized rig's shapes: the neutral ``(N, 3)`` (D_T at ``z`` with a neutral expression), one target per
    expression at ``amplitude`` (and the opened jaw on a head with a skinned one), and the targets' names."""
    model = stylizer.model
    e = model.n_expr
    jaw = jaw_target_name(model)
    with torch.no_grad():
        psi = torch.cat([torch.zeros(1, e), amplitude * torch.eye(e)])
        shapes = dt.deform_template(model, stylizer.with_expression(z, psi))
        targets = [s.numpy() for s in shapes[1:]]
        if jaw:
            targets.append(open_jaw(model, shapes[:1], jaw_angle)[0].numpy())
    return shapes[0].numpy(), targets, list(model.expression_names) + ([jaw] if jaw else [])


def export_blendshapes(stylizer: Stylizer, face: Any, style: Any, out: str | Path, *, amplitude: float | None = None,
                       jaw_angle: float = 0.3, z: torch.Tensor | None = None) -> dict[str, Any]:
    """Write a stylized blend-shape rig of ``face`` in ``style`` to the folder ``out`` (see the module docstring).

    Args:
        stylizer: a :class:`lego.stylize.Stylizer`.
        face: a :class:`~lego.mesh.Mesh` in any topology (ignored when ``z`` is given).
        style: a style name, D_T file or network.
        amplitude: each expression target's coefficient, in the model's units (std for PCA
            expressions, the blend weight for ICT's).
        jaw_angle: the skinned jaw target's opening, radians (unused on a head without one:
            :func:`jaw_target_name`).
        z: the face's latent ``(1, Z)``, if already encoded (its expression part is replaced).

    Returns:
        The rig summary (also ``rig.json``): ``targets`` (the GLB's names, in its order),
        ``target_files`` (name -> OBJ), ``jaw_target`` (its name or ``None``), ``files``, the
        amplitude, the jaw angle (``None`` without a jaw target), the style and the vertex count.

    The folder is new, empty or an earlier rig's; it appears only when complete.
    """
    out = Path(out)
    check_output_dir(out, owner=RIG_OWNER)
    amplitude = default_amplitude(stylizer.model) if amplitude is None else amplitude
    check_coefficients(amplitude, "the amplitude (--amplitude)")
    check_coefficients(jaw_angle, "the jaw angle (--jaw)", MAX_JAW_RADIANS)
    model = stylizer.model
    jaw = jaw_target_name(model)
    with torch.no_grad():
        z = stylizer.encode(face.verts, face.faces) if z is None else z
    neutral, targets, target_names = rig_targets(stylizer, stylizer.style(style), z, amplitude=amplitude,
                                                 jaw_angle=jaw_angle)
    faces = model.faces.numpy()
    files = target_file_names(model.expression_names, jaw)
    summary = {"style": str(style) if isinstance(style, (str, Path)) else "custom D_T", "amplitude": amplitude,
               "jaw_angle": jaw_angle if jaw else None, "jaw_target": jaw, "targets": target_names,
               "target_files": dict(zip(target_names, files)), "vertices": int(len(neutral)),
               "files": ["neutral.obj", *files, "rig.glb", "rig.json"]}
    with atomic_dir(out, owner=RIG_OWNER) as stage:
        save_mesh(stage / "neutral.obj", neutral, faces)
        for fname, target in zip(files, targets):
            save_mesh(stage / fname, target, faces)
        (stage / "rig.glb").write_bytes(rig_glb(neutral, faces, targets, target_names))
        (stage / "rig.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
