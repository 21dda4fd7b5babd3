"""``lego pretrain``: train D_S on a morphable model and report its held-out reconstruction errors."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from lego.assets import HEADS, head_files, load_model
from lego.metrics import displacement_rms_mm, held_out_coefficients, reconstruction_errors, template_topologies
from lego.nets import SurfaceDeformationNetwork
from lego.pretrain import PretrainConfig, pretrain
from lego.utils import check_new_output, seed_everything


def run_pretraining(out: Path | None, preset: str, sampler: str, steps: int | None, seed: int,
                    resume: bool, conditioning: str, *, force: bool = False, checkpoint_every: int | None = None,
                    model_spec: str = "tiny", eval_faces: int = 32) -> dict[str, Any]:
    """Train D_S on a model (a shipped head by default); return its held-out reconstruction errors.

    An existing ``out`` is continued with ``resume`` or replaced with ``force``, never
    silently. Checkpoints every ``checkpoint_every`` steps (default: the preset's) and
    on Ctrl-C / SIGTERM.
    """
    seed_everything(seed)
    model = load_model(model_spec)
    overrides: dict[str, Any] = {"sampler": sampler, "seed": seed}
    if steps is not None:
        overrides["steps"] = steps
    if checkpoint_every is not None:
        if checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every must be >= 1, got {checkpoint_every}")
        overrides["checkpoint_every"] = checkpoint_every
    config = PretrainConfig.preset(preset, **overrides)
    if eval_faces < 1:
        raise ValueError(f"--eval-faces must be >= 1, got {eval_faces}")
    # A shipped head's D_S goes beside its other files, named by preset; the D_S of a model of one's own
    # beside the model as ds.pt, where the main job's commands look for it (lego.assets.user_head).
    default = (head_files(model_spec).ds_path(preset) if model_spec in HEADS
               else head_files(model_spec).ds_path())
    out = check_new_output(out or default, force=force or resume, what="checkpoint",
                           resume_hint=True, shipped_note="every shipped D_T is bound to its weights by id "
                           "and would refuse to load after a retraining")
    if resume and not out.exists():
        print(f"lego pretrain: no checkpoint at {out} to resume: starting from step 0", file=sys.stderr)
    net = SurfaceDeformationNetwork.for_model(model, preset=preset, seed=seed, conditioning=conditioning)
    start = time.perf_counter()
    history = pretrain(model, net, config, checkpoint_path=out, resume=resume)
    beta, psi = held_out_coefficients(model, n=eval_faces)
    errors = reconstruction_errors(net, model, template_topologies(model), beta, psi)
    return {"checkpoint": str(out), "model": model.name, "seconds": round(time.perf_counter() - start, 1),
            "final_train_rmse_mm": history["rmse_mm"][-1], "held_out": errors,
            "held_out_displacement_rms_mm": displacement_rms_mm(model, beta, psi)}


def main(args: argparse.Namespace) -> None:
    report = run_pretraining(args.out, args.preset, args.sampler, args.steps, args.seed, args.resume,
                             args.conditioning, force=args.force, checkpoint_every=args.checkpoint_every,
                             model_spec=args.model, eval_faces=args.eval_faces)
    print(f"wrote {report['checkpoint']} ({report['model']}) in {report['seconds']} s")
    print(f"held-out faces move {report['held_out_displacement_rms_mm']:.2f} mm RMS from the template")
    for name, e in report["held_out"].items():
        print(f"  {name:10s} {e['vertices']:6d} v  MSE {e['mse'] * 1e5:.3f}e-5 m^2  RMSE {e['rmse_mm']:.3f} mm")
