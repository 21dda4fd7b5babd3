"""``lego train-encoder``: train the tiny image encoder on rig renders of the shipped head."""

from __future__ import annotations

import argparse
import time
from os import PathLike
from pathlib import Path
from typing import Any

from lego.assets import head_files, load_model
from lego.encoders.train import TinyEncoderConfig, train_tiny_encoder
from lego.render import HierarchicalRig
from lego.utils import check_new_output, seed_everything


def run_encoder_training(out: str | PathLike | None, steps: int | None, seed: int, *,
                         force: bool = False) -> dict[str, Any]:
    """Train the tiny image encoder; ``out`` defaults to the shipped file, replaced only with ``force``."""
    seed_everything(seed)
    model = load_model("tiny")
    overrides: dict[str, Any] = {"seed": seed} if steps is None else {"seed": seed, "steps": steps}
    config = TinyEncoderConfig.preset("tiny", **overrides)
    out = check_new_output(Path(out) if out else head_files("tiny").encoder_path, force=force, what="encoder file")
    start = time.perf_counter()
    history = train_tiny_encoder(model, HierarchicalRig.default(model, image_size=config.arch.image_size), config, out)
    return {"path": str(out), "seconds": round(time.perf_counter() - start, 1), "history": history}


def main(args: argparse.Namespace) -> None:
    report = run_encoder_training(args.out, args.steps, args.seed, force=args.force)
    print(f"wrote {report['path']} in {report['seconds']} s")
