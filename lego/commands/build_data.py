"""``lego build-data``: regenerate the tiny head's shipped data (the model and the exemplar pairs)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lego.assets import head_files
from lego.exemplar import write_exemplars
from lego.heads.tiny import build_tiny_head
from lego.morphable import MorphableModel
from lego.styles import STYLES
from lego.utils import check_new_output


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


def main(args: argparse.Namespace) -> None:
    for path in build_data(args.out, force=args.force):
        print(f"wrote {path}")
