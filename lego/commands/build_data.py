"""``lego build-data``: regenerate a head's shipped data: the tiny head's model and exemplar pairs, or the
ICT head's model from the packed ICT Face Model Light (``--model ict --from PATH``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lego.assets import head_files
from lego.exemplar import write_exemplars
from lego.heads.ict import build_ict_head, build_report
from lego.heads.tiny import build_tiny_head
from lego.morphable import MorphableModel
from lego.styles import STYLES
from lego.utils import atomic_path, check_new_output


def build_data(out: Path | None = None, *, force: bool = False) -> list[Path]:
    """Write the shipped synthetic data into ``out`` (default: the tiny head's folder, ``data/synthetic``).

    Existing files are replaced only with ``force``: the regenerated data equals
    the shipped data to a micrometre, not bit for bit on every CPU.
    """
    tiny = head_files("tiny")
    target = tiny.model_path if out is None else Path(out) / tiny.model_file
    folder = tiny.exemplar_dir if out is None else Path(out) / "exemplars"
    names = ["identity.obj", *(f"{s}{ext}" for s in STYLES for ext in (".obj", ".npz"))]
    for path in (target, *(folder / n for n in names)):
        check_new_output(path, force=force, what="data file")
    build_tiny_head().save(target)
    # Exemplars from the saved model, exactly what users load: in-memory strides can round differently.
    model = MorphableModel.load(target)
    return [target, *write_exemplars(model, folder)]


#: The MIT notice of ICT-FaceKit, which must travel with every model derived from it.
ICT_LICENSE = "LICENSE-ICT-FaceKit"


def build_ict_data(source: Path, out: Path | None = None, *, force: bool = False) -> list[Path]:
    """Write the ICT head (``ict_head.npz``), what its decimation loses (``ict_head.json``), ICT-FaceKit's
    MIT notice and the five styles' exemplar pairs (``exemplars/STYLE.npz``) into ``out`` (default: the ict
    head's folder, ``data/ict``).

    ``source`` is the packed ``ict_face_model_light.npz``; its ``LICENSE-ICT-FaceKit`` must lie beside it.
    Existing files are replaced only with ``force``.
    """
    source = Path(source)
    licence = source.parent / ICT_LICENSE
    if not licence.is_file():
        raise FileNotFoundError(f"{licence}: ICT-FaceKit's MIT notice must lie beside {source.name}; a model "
                                "derived from it ships with it")
    ict = head_files("ict")
    folder = ict.folder() if out is None else Path(out)
    targets = [folder / ict.model_file, folder / "ict_head.json", folder / ICT_LICENSE]
    exemplars = folder / "exemplars"
    for path in (*targets, *(exemplars / f"{s}.npz" for s in STYLES)):
        check_new_output(path, force=force, what="data file")
    model = build_ict_head(source)
    folder.mkdir(parents=True, exist_ok=True)
    model.save(targets[0])
    # The report from the saved model, exactly what users load.
    report = build_report(source, MorphableModel.load(targets[0]))
    with atomic_path(targets[1]) as tmp:
        tmp.write_text(json.dumps(report, indent=1) + "\n")
    with atomic_path(targets[2]) as tmp:
        tmp.write_text(licence.read_text())
    # The pairs as npz only: their OBJ files would take 2.2 MB of the head's 20 (lego.exemplar.read_exemplar
    # gives the meshes; save them with lego.mesh.save_mesh to look at them).
    return [*targets, *write_exemplars(MorphableModel.load(targets[0]), exemplars, meshes=False)]


def main(args: argparse.Namespace) -> None:
    if args.model == "ict":
        if args.source is None:
            raise ValueError("--model ict needs --from PATH/TO/ict_face_model_light.npz (the packed ICT model)")
        paths = build_ict_data(args.source, args.out, force=args.force)
    elif args.source is not None:
        raise ValueError("--from is read only with --model ict: the tiny head is generated, not converted")
    else:
        paths = build_data(args.out, force=args.force)
    for path in paths:
        print(f"wrote {path}")
