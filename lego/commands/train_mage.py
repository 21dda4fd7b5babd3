"""``lego train-mage``: train the tiny MAGE for a D_S (the shipped one by default) and save it."""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict, replace
from os import PathLike
from pathlib import Path
from typing import Any

from lego.assets import head_files, load_model
from lego.checkpoints import load_network
from lego.mage.files import save_mage
from lego.mage.model import MAGE, MAGEConfig
from lego.mage.train import MAGETrainConfig, evaluate_mage, topology_pool, train_mage
from lego.pretrain import check_finished
from lego.utils import check_new_output, seed_everything


def run_mage_training(out: str | PathLike | None, steps: int | None, seed: int, *, force: bool = False,
                      ds_path: str | PathLike | None = None, warm_start: int | None = None,
                      progress: bool = True, allow_unfinished: bool = False, head: str = "tiny") -> dict[str, Any]:
    """Train MAGE for a shipped head's D_S (or ``ds_path``) and save it; ``out`` defaults to the head's
    shipped file, replaced only with ``force``.

    Returns a report: the path, seconds, the held-out ``L_enc`` after training and the
    ridge warm start's ``L_enc`` on its own faces.
    """
    seed_everything(seed)
    if (steps is not None and steps < 1) or (warm_start is not None and warm_start < 0):
        raise ValueError(f"train-mage: --steps must be >= 1 and --warm-start >= 0, got {steps} and {warm_start}")
    entry = head_files(head)
    out = check_new_output(Path(out) if out else entry.mage_path, force=force, what="MAGE file")
    ds_file = Path(ds_path) if ds_path else entry.ds_path()
    check_finished(ds_file, allow_unfinished=allow_unfinished)
    ds, _ = load_network(ds_file)
    model = load_model(head)
    if (ds.cfg.n_shape, ds.cfg.n_expr) != (model.n_shape, model.n_expr):
        raise ValueError(f"{ds_file}: D_S takes {ds.cfg.n_shape}/{ds.cfg.n_expr} coefficients, the {head} head "
                         f"{model.n_shape}/{model.n_expr}: give the D_S of that head")
    overrides: dict[str, Any] = {"seed": seed}
    if steps is not None:
        overrides["steps"] = steps
    if warm_start is not None:
        overrides["warm_start"] = warm_start
    config = MAGETrainConfig.tiny(**overrides)
    start = time.perf_counter()
    mage = MAGE.for_network(ds, model, MAGEConfig.tiny(), seed=seed)
    held_out = topology_pool(model, replace(config, seed=seed + 1000))
    history = train_mage(mage, ds, model, config, progress=progress)
    after = evaluate_mage(mage, ds, model, held_out, count=2 * len(held_out), config=config)
    seconds = round(time.perf_counter() - start, 1)
    save_mage(out, mage, ds, extra={"train_config": asdict(config), "history": history, "seconds": seconds,
                                    "held_out_l_enc": after})
    return {"path": str(out), "seconds": seconds, "held_out_l_enc": after,
            "warm_start_l_enc": history["warm_start_loss"][0], "final_loss": history["loss"][-1]}


def main(args: argparse.Namespace) -> None:
    report = run_mage_training(args.out, args.steps, args.seed, force=args.force, ds_path=args.ds,
                               warm_start=args.warm_start, allow_unfinished=args.allow_unfinished,
                               head=args.model)
    warm = report["warm_start_l_enc"]
    print(f"wrote {report['path']} in {report['seconds']} s; held-out L_enc {report['held_out_l_enc']:.4f} "
          + ("(no ridge warm start)" if math.isnan(warm) else f"(ridge warm start alone {warm:.4f} on its own faces)"))
