"""``lego finetune``: one-shot fine-tuning of a D_S into a style's D_T, from a shipped style or a user's pair."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

from lego.assets import HEADS, head_files, load_encoder, load_exemplar, load_model
from lego.checkpoints import load_network
from lego.encoders.clip import OpenCLIPEncoder
from lego.exemplar import check_style_name, load_exemplar_pair, validation_exemplars
from lego.finetune import trainable_parameters
from lego.metrics import stylization_errors
from lego.pretrain import check_finished
from lego.recipes import recipe, run_recipe
from lego.render import HierarchicalRig
from lego.styles import STYLES
from lego.transfers import FieldSettings, settings_label
from lego.utils import check_new_output, resolve_device, seed_everything


def _check_arguments(style: str | None, exemplar: list[Path] | None, preset: str, model_spec: str,
                     ds_path: Path | None, clip_model: str | None, clip_weights: Path | None,
                     clip_config: Path | None, second_exemplars: list[list[Path]] | None) -> None:
    """Every check that needs no file read: a wrong combination fails before anything loads."""
    if (style is None) == (exemplar is None):
        raise ValueError("give exactly one of --style NAME or --exemplar IDENTITY.obj STYLE.obj")
    if (clip_weights is not None or clip_config is not None) and clip_model is None:
        raise ValueError("--clip-weights/--clip-config need --clip-model NAME (e.g. ViT-B-32-quickgelu)")
    if clip_model is not None and clip_weights is None:
        raise ValueError("--clip-model needs --clip-weights FILE: a CLIP with random weights stylizes nothing")
    if clip_weights is not None and not Path(clip_weights).is_file():
        raise FileNotFoundError(f"--clip-weights {clip_weights} does not exist (a local CLIP checkpoint expected)")
    if style is not None:
        check_style_name(style)  # a path given as a style is told about --exemplar first
    if style is not None and (model_spec not in HEADS or style not in HEADS[model_spec].styles):
        shipped = HEADS[model_spec].styles if model_spec in HEADS else ()
        raise ValueError(f"unknown style {style!r}: the {model_spec} model ships "
                         + (f"the styles {', '.join(shipped)}" if shipped else "no styles")
                         + "; give your own pair with --exemplar IDENTITY.obj STYLE.obj")
    if second_exemplars is not None and not recipe(preset).validated:
        raise ValueError("--second-exemplar is read only by --preset auto, which it decides")
    if recipe(preset).validated and style is None and not second_exemplars:
        raise ValueError("--preset auto needs --second-exemplar IDENTITY2.obj STYLE2.obj (repeat it for more pairs), "
                         "the same style on another identity: one pair cannot tell the copy's prior from the hybrid's")
    if second_exemplars is not None and any(len(p) != 2 for p in second_exemplars):
        raise ValueError("each --second-exemplar is two OBJ files, IDENTITY.obj STYLE.obj")


def run_finetuning(style: str | None, exemplar: list[Path] | None, preset: str, steps: int | None, seed: int,
                   out: Path | None, image_size: int, *, ds_path: Path | None = None, clip_model: str | None = None,
                   clip_weights: Path | None = None, clip_config: Path | None = None, device: str = "cpu",
                   force: bool = False, train: str | None = None, model_spec: str = "tiny",
                   fit_steps: int | None = None, second_exemplars: list[list[Path]] | None = None,
                   allow_unfinished: bool = False, pool: int | None = None) -> dict[str, Any]:
    """Make a D_T with recipe ``preset`` (``lego.recipes.RECIPES``) from a D_S (the shipped one by default),
    for a procedural style or a user's OBJ pair.

    ``preset="auto"`` (beyond the paper) reads validation pairs of the same style: the user's
    ``second_exemplars``, each an ``[IDENTITY.obj, STYLE.obj]`` pair, or for a procedural style
    that style on ``lego.exemplar.validation_exemplars``'s three identities. The D_T is written
    as ``dt_STYLE_auto.pt``, and the report has ``prior_choice``.

    The image encoder is the shipped tiny one, or a CLIP from ``clip_model`` with local
    ``clip_weights`` (never downloaded). Reports the ground truth for the shipped styles
    only (a user's pair has none, whatever its file is called). An existing ``out`` is
    replaced only with ``force``; every check runs before the first step.
    """
    _check_arguments(style, exemplar, preset, model_spec, ds_path, clip_model, clip_weights, clip_config,
                     second_exemplars)
    torch_device = resolve_device(device)
    chosen = recipe(preset)
    overrides = {"seed": seed, **({} if steps is None else {"steps": steps}),
                 **({} if train is None else {"train": train}),
                 **({} if fit_steps is None else {"fit_steps": fit_steps}),
                 **({} if pool is None else {"pool": pool})}
    dataclasses.replace(chosen.config, **overrides)  # a bad --steps or --train fails here, before any loading
    seed_everything(seed)
    model = load_model(model_spec)
    head = model_spec if model_spec in HEADS else None  # a shipped head: its own D_S, exemplars and folder
    pair = (load_exemplar(style, head) if style is not None
            else load_exemplar_pair(model, exemplar[0], exemplar[1]))
    validation = []
    if chosen.validated:
        validation = (validation_exemplars(model, style) if not second_exemplars
                      else [load_exemplar_pair(model, a, b) for a, b in second_exemplars])
    ds_path = Path(ds_path) if ds_path else head_files(model_spec).ds_path()
    if not ds_path.is_file():
        raise FileNotFoundError(f"no D_S at {ds_path}: train it with `lego pretrain --model {model_spec}`, "
                                "or give one with --ds")
    check_finished(ds_path, allow_unfinished=allow_unfinished)
    ds, _ = load_network(ds_path)
    if (ds.cfg.n_shape, ds.cfg.n_expr) != (model.n_shape, model.n_expr):
        raise ValueError(f"{ds_path}: D_S takes {ds.cfg.n_shape}/{ds.cfg.n_expr} coefficients, the model "
                         f"{model.name} has {model.n_shape}/{model.n_expr}")
    # Shipped styles go next to the shipped D_S, and so does a style of a head of one's own (its name then
    # loads it: lego stylize --model FILE --style NAME); a user's pair on a shipped head into the working folder.
    out = out or (head_files(model_spec).dt_path(pair.style, preset) if style is not None or head is None
                  else Path(f"dt_{pair.style}_{preset}.pt"))
    check_new_output(out, force=force, what="D_T")
    trainable_parameters(ds, train or chosen.config.train)  # a FiLM D_S with a hypernetwork recipe fails here
    ds = ds.to(torch_device)
    rig, encoder = None, None
    if chosen.method == "finetune":
        rig = HierarchicalRig.default(model, image_size=image_size)
        if clip_model is not None:
            encoder = OpenCLIPEncoder(clip_model, pretrained=clip_weights, model_config=clip_config, device=device)
        else:
            encoder = load_encoder(head or "tiny").to(torch_device)
    start = time.perf_counter()
    dt, history, choice = run_recipe(preset, ds, pair, model=model, rig=rig, encoder=encoder,
                                     validation=validation, overrides=overrides, out=out)
    report: dict[str, Any] = {
        "checkpoint": str(out), "seconds": round(time.perf_counter() - start, 1),
        "final_losses": {k: history[k][-1] for k in history if k.startswith("raw_") or k == "loss"}}
    report["model"] = model.name
    if choice is not None:
        report["prior_choice"] = {"preset": choice.preset, "settings": choice.settings, "label": choice.label,
                                  "errors": choice.errors}
    if style is not None and pair.style in STYLES:  # a user's "elf.obj" is not the procedural elf
        dt, ds, model = dt.cpu(), ds.cpu(), model.cpu()
        report["ground_truth"] = stylization_errors(dt, model, pair.style)
        report["ground_truth_ds"] = stylization_errors(ds, model, pair.style)
    return report


def main(args: argparse.Namespace) -> None:
    report = run_finetuning(args.style, args.exemplar, args.preset, args.steps, args.seed, args.out,
                            args.image_size, ds_path=args.ds, clip_model=args.clip_model,
                            clip_weights=args.clip_weights, clip_config=args.clip_config, device=args.device,
                            force=args.force, train=args.train, model_spec=args.model, fit_steps=args.fit_steps,
                            second_exemplars=args.second_exemplar, allow_unfinished=args.allow_unfinished,
                            pool=args.pool)
    if "prior_choice" in report:
        choice = report["prior_choice"]
        errors = choice["errors"]
        defaults = FieldSettings()  # the hybrid preset's field settings
        default = errors.get(settings_label("hybrid", {"ridge": defaults.ridge, "width": defaults.width}))
        print(f"--preset auto chose {choice['label']}: carried onto the validation identities, it leaves "
              f"{errors[choice['label']]:.1%} of the style, the copy {errors['copy']:.1%}"
              + ("" if default is None else f", the hybrid at the field's defaults {default:.1%}"))
    print(f"wrote {report['checkpoint']} in {report['seconds']} s")
    if "ground_truth" in report:
        gt, floor = report["ground_truth"], report["ground_truth_ds"]
        print(f"ground truth on 10 unseen identities: D_T {gt['neutral_mm']:.2f} mm neutral "
              f"({gt['neutral_frac']:.0%} of the style's {gt['style_rms_mm']:.2f} mm), "
              f"{gt['expressive_mm']:.2f} mm with expressions; untouched D_S {floor['neutral_mm']:.2f} mm; "
              f"expression displacement error {gt['expression_mm']:.2f} mm of {gt['expression_rms_mm']:.2f} mm")
