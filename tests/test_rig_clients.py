"""The rig (``lego export-rig``) in the clients animators open it with: the Khronos glTF validator and Blender.

Two GLBs: the tiny head's full rig (``export_blendshapes``: its 12 expressions and the skinned
jaw's ``jawOpen``), and one written by the exporter's own writer (``lego.export.rig_glb``) on the
ICT head's geometry (its neutral and its 53 ARKit expressions at weight 1, no jaw target), since
ICT has no shipped D_S or styles to export a stylized rig with yet.

* The validator (npm's ``gltf-validator``, run by node) must report no error; its warnings and
  infos are printed. Found in ``$LEGO_GLTF_VALIDATOR`` (the package's folder) or
  ``.tools/node_modules/gltf-validator`` (``make rig-clients`` installs it there).
* Blender (``$LEGO_BLENDER`` or ``blender`` on the PATH; Debian's 3.4 with python3-numpy) must
  import the GLB headless as exactly one mesh object with the neutral's vertices and faces, in
  the GLB's order (its importer merges no vertex unless asked), a Basis shape key plus one per
  target named as the GLB names them, each key's coordinates the target's (glTF's +Y up
  becomes Blender's +Z), and smooth custom normals equal to the GLB's.

Without the tool, a test is skipped and says what to install (``make rig-clients`` does both).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from lego.assets import load_model
from lego.export import export_blendshapes, jaw_target_name, read_rig_glb, rig_glb
from lego.mesh import Mesh
from lego.metrics import held_out_coefficients
from lego.stylize import Stylizer

REPO = Path(__file__).resolve().parents[1]
VALIDATOR = Path(os.environ.get("LEGO_GLTF_VALIDATOR", REPO / ".tools" / "node_modules" / "gltf-validator"))
NODE = shutil.which("node")
BLENDER = os.environ.get("LEGO_BLENDER") or shutil.which("blender")
TIMEOUT_S = 300

# validateBytes resolves to the report; its issues hold the counts and the messages.
VALIDATE_JS = """
const fs = require('fs');
const validator = require(process.argv[1]);
validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])))
  .then(r => console.log(JSON.stringify(r.issues)))
  .catch(e => { console.error(String(e)); process.exit(1); });
"""

# Run by Blender's own Python: import the GLB into an empty scene and dump what it made.
BLENDER_PY = """
import json, sys
import numpy as np
np.bool = bool  # Blender 3.4's glTF importer still uses np.bool, which numpy >= 1.24 removed
import bpy
glb, out = sys.argv[sys.argv.index("--") + 1:][:2]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=glb)
objects = list(bpy.context.scene.objects)
report = {"objects": [[o.name, o.type] for o in objects]}
arrays = {}
mesh = [o for o in objects if o.type == "MESH"][0].data if any(o.type == "MESH" for o in objects) else None
if mesh is not None:
    keys = mesh.shape_keys.key_blocks if mesh.shape_keys else []
    report.update(verts=len(mesh.vertices), faces=len(mesh.polygons), keys=[k.name for k in keys],
                  custom_normals=mesh.has_custom_normals, smooth=all(p.use_smooth for p in mesh.polygons))
    for i, key in enumerate(keys):
        co = np.empty(3 * len(key.data))
        key.data.foreach_get("co", co)
        arrays[f"key{i}"] = co.reshape(-1, 3)
    mesh.calc_normals_split()
    normals, loop_verts = np.empty(3 * len(mesh.loops)), np.empty(len(mesh.loops), dtype=np.int64)
    mesh.loops.foreach_get("normal", normals)
    mesh.loops.foreach_get("vertex_index", loop_verts)
    arrays.update(loop_normals=normals.reshape(-1, 3), loop_verts=loop_verts)
np.savez(out, **arrays)
print("LEGO_REPORT " + json.dumps(report))
"""


def _validator_missing() -> str | None:
    if NODE is None:
        return "node is not installed (apt-get install nodejs npm), or make rig-clients"
    if not (VALIDATOR / "package.json").is_file():
        return (f"the Khronos glTF validator is not in {VALIDATOR} (npm install --prefix .tools gltf-validator, "
                "or make rig-clients; or set LEGO_GLTF_VALIDATOR to its folder)")
    return None


def _blender_missing() -> str | None:
    if BLENDER is None:
        return "Blender is not installed (apt-get install blender python3-numpy, or make rig-clients as root)"
    return None


@pytest.fixture(scope="module")
def rigs(tmp_path_factory) -> dict[str, Path]:
    """``{"tiny": the tiny head's exported rig.glb, "ict": rig_glb on the ICT head's own expressions}``."""
    root = tmp_path_factory.mktemp("rigs")
    s = Stylizer.default(head="tiny")
    shape, _ = held_out_coefficients(s.model, 1, expression_std=0.0)
    face = Mesh(s.model(shape)[0].detach(), s.model.faces)
    export_blendshapes(s, face, "goblin", root / "tiny")
    ict = load_model("ict")
    assert jaw_target_name(ict) is None  # jawOpen is one of its expressions: no second jaw
    e = ict.n_expr
    with torch.no_grad():
        shapes = ict(torch.zeros(e + 1, ict.n_shape), torch.cat([torch.zeros(1, e), torch.eye(e)]))
    (root / "ict.glb").write_bytes(rig_glb(shapes[0].numpy(), ict.faces.numpy(), [t.numpy() for t in shapes[1:]],
                                           list(ict.expression_names)))
    return {"tiny": root / "tiny" / "rig.glb", "ict": root / "ict.glb"}


@pytest.mark.skipif(_validator_missing() is not None, reason=_validator_missing() or "")
@pytest.mark.parametrize("head", ["tiny", "ict"])
def test_khronos_validator_finds_no_error(rigs, head):
    run = subprocess.run([NODE, "-e", VALIDATE_JS, str(VALIDATOR), str(rigs[head])], capture_output=True,
                         text=True, timeout=TIMEOUT_S)
    assert run.returncode == 0, run.stderr
    issues = json.loads(run.stdout)
    for message in issues["messages"]:
        print(f"{head}: {message['code']} ({message['severity']}) at {message.get('pointer')}: {message['message']}")
    print(f"{head}: {issues['numErrors']} errors, {issues['numWarnings']} warnings, {issues['numInfos']} infos, "
          f"{issues['numHints']} hints")
    assert issues["numErrors"] == 0, [m for m in issues["messages"] if m["severity"] == 0][:5]


@pytest.mark.skipif(_blender_missing() is not None, reason=_blender_missing() or "")
@pytest.mark.parametrize("head", ["tiny", "ict"])
def test_blender_imports_one_mesh_with_a_shape_key_per_target(rigs, head, tmp_path):
    script, dump = tmp_path / "import_rig.py", tmp_path / "blender.npz"
    script.write_text(BLENDER_PY)
    # Blender runs its own Python: none of this virtualenv's settings may leak into it.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    run = subprocess.run([BLENDER, "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(script),
                          "--", str(rigs[head]), str(dump)], capture_output=True, text=True, timeout=TIMEOUT_S,
                         env=env)
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("LEGO_REPORT ")]
    assert run.returncode == 0 and lines, run.stdout[-2000:] + run.stderr[-2000:]
    report = json.loads(lines[-1].split(" ", 1)[1])
    rig = read_rig_glb(rigs[head])
    names = list(rig["targets"])
    print(f"{head}: Blender made {report['objects']}, {report['verts']} vertices, {len(report['keys'])} shape keys")
    assert [t for _, t in report["objects"]] == ["MESH"]
    assert report["keys"] == ["Basis", *names]
    assert report["verts"] == len(rig["neutral"]) and report["faces"] == len(rig["faces"])
    assert report["custom_normals"] and report["smooth"]
    blender = np.load(dump)

    def z_up(v: np.ndarray) -> np.ndarray:  # glTF's (x, y, z), +Y up, in Blender's +Z-up frame
        return np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)

    np.testing.assert_allclose(blender["key0"], z_up(rig["neutral"]), atol=1e-6)
    for i, name in enumerate(names, start=1):
        np.testing.assert_allclose(blender[f"key{i}"], z_up(rig["targets"][name]), atol=1e-6, err_msg=name)
    # Blender stores the normals per corner, as 16-bit custom normals: equal to the GLB's to ~1e-4.
    np.testing.assert_allclose(blender["loop_normals"], z_up(rig["normals"])[blender["loop_verts"]], atol=2e-3)
