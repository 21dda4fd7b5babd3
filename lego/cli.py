"""The ``lego`` command.

    lego build-data [--out DIR]     regenerate data/synthetic/ (head and exemplar pairs, to 1e-6 m)
    lego demo --out DIR             pictures, meshes and a summary of the model
    lego pretrain --preset tiny     train D_S (default: data/synthetic/ds_tiny.pt)
    lego train-encoder              train the tiny image encoder (data/synthetic/tiny_encoder.pt)
    lego finetune --style NAME | --exemplar IDENTITY.obj STYLE.obj
                                    one-shot fine-tuning of D_S into D_T

Every command checks its inputs and that its output can be written before any
work, never replaces an existing output without ``--force`` (``--resume`` for
pretraining), and writes into a temporary file or folder that moves into place
only when it succeeds, so a failure or a kill leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


_SHIPPED_NOTE = "the notebooks' stored outputs were made with it, and a rerun on another CPU differs in the last bits"


def _check_new_output(path: Path, *, force: bool, what: str, resume_hint: bool = False,
                      shipped_note: str = _SHIPPED_NOTE) -> Path:
    """Refuse, before any work, an output that cannot be written or that exists without ``--force``."""
    from lego.utils import check_writable, data_dir

    check_writable(path, what=what)
    if path.exists() and not force:
        shipped = data_dir().resolve() in path.resolve().parents
        why = f" It is a shipped file: {shipped_note}." if shipped else ""
        resume = " --resume to continue it," if resume_hint else ""
        raise ValueError(f"{what} {path} already exists and is left alone.{why} Pass --force to replace it,"
                         f"{resume} or --out PATH to write elsewhere")
    return path


DEMO_OWNER = "lego demo"  # the marker a demo folder carries: only such folders are replaced


def build_data(out: Path | None = None, *, force: bool = False) -> list[Path]:
    """Write the shipped synthetic data into ``out`` (default ``data/synthetic``).

    Existing files are replaced only with ``force``: the regenerated data equals
    the shipped data to a micrometre, not bit for bit on every CPU.
    """
    from lego.exemplar import exemplar_dir, write_exemplars
    from lego.morphable import MorphableModel
    from lego.styles import STYLES
    from lego.synthetic import build_tiny_head, tiny_head_path

    target = tiny_head_path() if out is None else Path(out) / "tiny_head.npz"
    folder = exemplar_dir() if out is None else Path(out) / "exemplars"
    names = ["identity.obj", *(f"{s}{ext}" for s in STYLES for ext in (".obj", ".npz"))]
    for path in (target, *(folder / n for n in names)):
        _check_new_output(path, force=force, what="data file")
    build_tiny_head().save(target)
    # Exemplars from the saved model, exactly what users load: in-memory strides can round differently.
    model = MorphableModel.load(target)
    return [target, *write_exemplars(model, folder)]


def demo(out: Path, *, n_faces: int = 6, seed: int = 0, size: int = 256) -> dict:
    """The main job on the embedded model: renders, OBJ meshes and ``summary.json``.

    Writes ``out/`` atomically: identities and expressions grids, the remeshed
    template topologies (checkerboard + wireframe), and every mesh as OBJ.
    ``out`` must be new, empty, or an earlier demo's folder (checked before any work);
    anything else of the user's is left alone.
    """
    from lego import seed_everything
    from lego.mesh import save_mesh
    from lego.remesh import remesh_template
    from lego.synthetic import load_tiny_head
    from lego.utils import atomic_dir, check_output_dir
    from lego.viz import gl_available, image_grid, render_mesh, save_png

    check_output_dir(out, owner=DEMO_OWNER)
    start = time.perf_counter()
    generator = seed_everything(seed)
    model = load_tiny_head()
    faces = model.faces.numpy()
    summary: dict = {
        "model": model.name, "vertices": model.n_verts, "faces": int(faces.shape[0]),
        "identity_components": model.n_shape, "expression_components": model.n_expr,
        "joints": model.n_joints, "renderer": "pyrender" if gl_available() else "matplotlib",
        "seed": seed, "files": [],
    }
    with atomic_dir(out, owner=DEMO_OWNER) as stage:
        def write_mesh(name: str, verts: np.ndarray, f: np.ndarray) -> None:
            save_mesh(stage / f"{name}.obj", verts, f)
            summary["files"].append(f"{name}.obj")

        def write_png(name: str, image: np.ndarray) -> None:
            save_png(stage / f"{name}.png", image)
            summary["files"].append(f"{name}.png")

        write_mesh("template", model.v_template.numpy(), faces)
        write_png("template", image_grid([render_mesh(model.v_template, faces, size=size, azimuth=a)
                                          for a in (0, 30, 90)], ncols=3, labels=["front", "3/4", "profile"]))
        with torch.no_grad():
            beta, _ = model.sample_coefficients(n_faces, generator=generator)
            identities = model(beta).numpy()
            psi = torch.zeros(n_faces, model.n_expr)
            for i in range(n_faces):
                psi[i, i % model.n_expr] = 2.0
            expressions = model(None, psi).numpy()
            jaw = torch.zeros(1, 3 * model.n_joints)
            jaw[0, 6] = 0.35
            jaw_open = model(None, None, jaw).numpy()[0]
        for i in range(n_faces):
            write_mesh(f"identity_{i}", identities[i], faces)
            write_mesh(f"expression_{i}", expressions[i], faces)
        write_mesh("jaw_open", jaw_open, faces)
        names = model.component_names.get("expression", [f"psi{i}" for i in range(model.n_expr)])
        write_png("identities", image_grid([render_mesh(v, faces, size=size, azimuth=20) for v in identities],
                                           ncols=3, labels=[f"identity {i}" for i in range(n_faces)]))
        write_png("expressions", image_grid([render_mesh(v, faces, size=size, azimuth=20) for v in expressions]
                                            + [render_mesh(jaw_open, faces, size=size, azimuth=20)], ncols=4,
                                            labels=[names[i % model.n_expr] for i in range(n_faces)] + ["jaw pose"]))
        tiles, labels, remeshed = [], [], {}
        for kind in ("original", "loop1", "loop2", "simplified"):
            verts, f, _, _ = remesh_template(model.v_template.numpy(), faces, kind)
            write_mesh(f"topology_{kind}", verts, f)
            remeshed[kind] = {"vertices": int(len(verts)), "faces": int(len(f))}
            tiles.append(render_mesh(verts, f, size=size, azimuth=25, checkerboard=True, wireframe=True))
            labels.append(f"{kind}: {len(verts)} v")
        write_png("topologies", image_grid(tiles, ncols=4, labels=labels))
        summary["topologies"] = remeshed
        summary["seconds"] = round(time.perf_counter() - start, 2)
        (stage / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def pretrain_ds(out: Path | None, preset: str, sampler: str, steps: int | None, seed: int,
                resume: bool, conditioning: str, *, force: bool = False, checkpoint_every: int | None = None,
                model_spec: str = "tiny", eval_faces: int = 32) -> dict:
    """Train D_S on the shipped model; print and return its held-out reconstruction errors.

    An existing ``out`` is continued with ``resume`` or replaced with ``force``, never
    silently. Checkpoints every ``checkpoint_every`` steps (default: the preset's) and
    on Ctrl-C / SIGTERM.
    """
    from lego import seed_everything
    from lego.metrics import displacement_rms_mm, held_out_coefficients, reconstruction_errors, template_topologies
    from lego.morphable import load_model
    from lego.nets import SurfaceDeformationNetwork
    from lego.pretrain import PretrainConfig, pretrain
    from lego.utils import data_dir

    seed_everything(seed)
    model = load_model(model_spec)
    overrides = {"sampler": sampler, "seed": seed}
    if steps is not None:
        overrides["steps"] = steps
    if checkpoint_every is not None:
        if checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every must be >= 1, got {checkpoint_every}")
        overrides["checkpoint_every"] = checkpoint_every
    config = PretrainConfig.preset(preset, **overrides)
    if eval_faces < 1:
        raise ValueError(f"--eval-faces must be >= 1, got {eval_faces}")
    # The shipped D_S is the tiny head's; a D_S of another model goes into the working folder.
    default = data_dir() / f"ds_{preset}.pt" if model_spec == "tiny" else Path(f"ds_{preset}_{Path(model_spec).stem}.pt")
    out = _check_new_output(out or default, force=force or resume, what="checkpoint",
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


def train_encoder(out: Path | None, steps: int | None, seed: int, *, force: bool = False) -> dict:
    """Train the tiny image encoder on rig renders of the shipped model."""
    from lego import seed_everything
    from lego.encoders import TinyEncoderConfig, tiny_encoder_path, train_tiny_encoder
    from lego.render import HierarchicalRig
    from lego.synthetic import load_tiny_head

    seed_everything(seed)
    model = load_tiny_head()
    overrides = {"seed": seed} if steps is None else {"seed": seed, "steps": steps}
    config = TinyEncoderConfig.preset("tiny", **overrides)
    out = _check_new_output(out or tiny_encoder_path(), force=force, what="encoder file")
    start = time.perf_counter()
    history = train_tiny_encoder(model, HierarchicalRig.default(model, image_size=config.arch.image_size), config, out)
    return {"path": str(out), "seconds": round(time.perf_counter() - start, 1), "history": history}


def finetune_style(style: str | None, exemplar: list[Path] | None, preset: str, steps: int | None, seed: int,
                   out: Path | None, image_size: int, *, ds_path: Path | None = None, clip_model: str | None = None,
                   clip_weights: Path | None = None, clip_config: Path | None = None, device: str = "cpu",
                   force: bool = False, train: str | None = None, model_spec: str = "tiny",
                   fit_steps: int | None = None) -> dict:
    """Fine-tune a D_S (the shipped one by default) on a procedural style or a user's OBJ pair.

    The image encoder is the shipped tiny one, or a CLIP from ``clip_model`` with local
    ``clip_weights`` (never downloaded). Reports the ground truth for the shipped styles
    only (a user's pair has none, whatever its file is called). An existing ``out`` is
    replaced only with ``force``; every check runs before the first step.
    """
    from lego import seed_everything
    from lego.checkpoints import load_network
    from lego.encoders import load_tiny_encoder
    from lego.exemplar import load_exemplar, load_exemplar_pair
    from lego.finetune import FinetuneConfig, finetune, finetuned_path, trainable_parameters
    from lego.metrics import stylization_errors
    from lego.render import HierarchicalRig
    from lego.morphable import load_model
    from lego.styles import STYLES
    from lego.utils import data_dir

    if (style is None) == (exemplar is None):
        raise ValueError("give exactly one of --style NAME or --exemplar IDENTITY.obj STYLE.obj")
    if (clip_weights is not None or clip_config is not None) and clip_model is None:
        raise ValueError("--clip-weights/--clip-config need --clip-model NAME (e.g. ViT-B-32-quickgelu)")
    if clip_model is not None and clip_weights is None:
        raise ValueError("--clip-model needs --clip-weights FILE: a CLIP with random weights stylizes nothing")
    from lego.utils import resolve_device

    if clip_weights is not None and not Path(clip_weights).is_file():
        raise FileNotFoundError(f"--clip-weights {clip_weights} does not exist (a local CLIP checkpoint expected)")
    torch_device = resolve_device(device)
    if model_spec != "tiny" and style is not None:
        raise ValueError("--style NAME is a procedural style of the tiny head; with --model give your pair "
                         "with --exemplar IDENTITY.obj STYLE.obj")
    if model_spec != "tiny" and ds_path is None:
        raise ValueError("--model needs --ds: the D_S pretrained on that model (lego pretrain --model ...)")
    seed_everything(seed)
    model = load_model(model_spec)
    overrides = {"seed": seed, **({} if steps is None else {"steps": steps}), **({} if train is None else {"train": train}),
                 **({} if fit_steps is None else {"fit_steps": fit_steps})}
    config = FinetuneConfig.preset(preset, **overrides)
    ds_path = ds_path or data_dir() / "ds_tiny.pt"
    ds, _ = load_network(ds_path)
    if (ds.cfg.n_shape, ds.cfg.n_expr) != (model.n_shape, model.n_expr):
        raise ValueError(f"{ds_path}: D_S takes {ds.cfg.n_shape}/{ds.cfg.n_expr} coefficients, the model "
                         f"{model.name} has {model.n_shape}/{model.n_expr}")
    pair = load_exemplar(style) if style is not None else load_exemplar_pair(model, exemplar[0], exemplar[1])
    # Shipped styles go next to the shipped D_S; a user's pair into the working folder.
    out = out or (finetuned_path(pair.style, preset) if style is not None else Path(f"dt_{pair.style}_{preset}.pt"))
    _check_new_output(out, force=force, what="D_T")
    trainable_parameters(ds, config.train)  # a FiLM D_S with a hypernetwork-only recipe fails here, not later
    ds = ds.to(torch_device)
    if clip_model is not None:
        from lego.encoders import OpenCLIPEncoder

        encoder = OpenCLIPEncoder(clip_model, pretrained=clip_weights, model_config=clip_config, device=device)
    else:
        encoder = load_tiny_encoder().to(torch_device)
    start = time.perf_counter()
    dt, history = finetune(ds, pair, HierarchicalRig.default(model, image_size=image_size), encoder,
                           config, model=model, out=out)
    report = {"checkpoint": str(out), "seconds": round(time.perf_counter() - start, 1),
              "final_losses": {k: history[k][-1] for k in history if k.startswith("raw_")}}
    report["model"] = model.name
    if style is not None and pair.style in STYLES:  # a user's "elf.obj" is not the procedural elf
        dt, ds, model = dt.cpu(), ds.cpu(), model.cpu()
        report["ground_truth"] = stylization_errors(dt, model, pair.style)
        report["ground_truth_ds"] = stylization_errors(ds, model, pair.style)
    return report


def _run_build_data(args: argparse.Namespace) -> None:
    for path in build_data(args.out, force=args.force):
        print(f"wrote {path}")


def _run_demo(args: argparse.Namespace) -> None:
    summary = demo(args.out, seed=args.seed, size=args.size)
    print(f"wrote {len(summary['files'])} files and summary.json to {args.out} "
          f"in {summary['seconds']} s ({summary['vertices']} vertices, renderer {summary['renderer']})")


def _run_pretrain(args: argparse.Namespace) -> None:
    report = pretrain_ds(args.out, args.preset, args.sampler, args.steps, args.seed, args.resume,
                         args.conditioning, force=args.force, checkpoint_every=args.checkpoint_every,
                         model_spec=args.model, eval_faces=args.eval_faces)
    print(f"wrote {report['checkpoint']} ({report['model']}) in {report['seconds']} s")
    print(f"held-out faces move {report['held_out_displacement_rms_mm']:.2f} mm RMS from the template")
    for name, e in report["held_out"].items():
        print(f"  {name:10s} {e['vertices']:6d} v  MSE {e['mse'] * 1e5:.3f}e-5 m^2  RMSE {e['rmse_mm']:.3f} mm")


def _run_train_encoder(args: argparse.Namespace) -> None:
    report = train_encoder(args.out, args.steps, args.seed, force=args.force)
    print(f"wrote {report['path']} in {report['seconds']} s")


def _run_finetune(args: argparse.Namespace) -> None:
    report = finetune_style(args.style, args.exemplar, args.preset, args.steps, args.seed, args.out,
                            args.image_size, ds_path=args.ds, clip_model=args.clip_model,
                            clip_weights=args.clip_weights, clip_config=args.clip_config, device=args.device,
                            force=args.force, train=args.train, model_spec=args.model, fit_steps=args.fit_steps)
    print(f"wrote {report['checkpoint']} in {report['seconds']} s")
    if "ground_truth" in report:
        gt, floor = report["ground_truth"], report["ground_truth_ds"]
        print(f"ground truth on 10 unseen identities: D_T {gt['neutral_mm']:.2f} mm neutral "
              f"({gt['neutral_frac']:.0%} of the style's {gt['style_rms_mm']:.2f} mm), "
              f"{gt['expressive_mm']:.2f} mm with expressions; untouched D_S {floor['neutral_mm']:.2f} mm; "
              f"expression displacement error {gt['expression_mm']:.2f} mm of {gt['expression_rms_mm']:.2f} mm")


def build_parser() -> argparse.ArgumentParser:
    """The ``lego`` argument parser; each command's ``func`` is one library call."""
    from lego.finetune import TRAINABLE

    parser = argparse.ArgumentParser(prog="lego", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    force_help = "replace an existing output (never done without it)"
    p = sub.add_parser("build-data", help="regenerate data/synthetic/ (equal to the shipped files to 1e-6 m)")
    p.add_argument("--out", type=Path, default=None, help="folder to write into (default: data/synthetic)")
    p.add_argument("--force", action="store_true", help=force_help)
    p.set_defaults(func=_run_build_data)
    p = sub.add_parser("demo", help="run the demo on the embedded synthetic model")
    p.add_argument("--out", type=Path, default=Path("demo_out"),
                   help="output folder: new, empty, or an earlier demo's (replaced atomically)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=256, help="picture size in pixels")
    p.set_defaults(func=_run_demo)
    model_help = "the morphable model: tiny (the shipped synthetic head) or path/to/generic_model.pkl (FLAME)"
    p = sub.add_parser("pretrain", help="train the surface deformation network D_S on a morphable model")
    p.add_argument("--model", default="tiny", help=model_help)
    p.add_argument("--preset", choices=["tiny", "paper"], default="tiny")
    p.add_argument("--sampler", choices=["sims", "hybrid", "vertex"], default="sims")
    p.add_argument("--conditioning", choices=["hyper", "film"], default="hyper")
    p.add_argument("--steps", type=int, default=None, help="override the preset's number of steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None,
                   help="checkpoint path (default data/synthetic/ds_PRESET.pt; ./ds_PRESET_MODEL.pt for --model FILE)")
    p.add_argument("--resume", action="store_true", help="continue from --out if it exists")
    p.add_argument("--force", action="store_true", help=force_help)
    p.add_argument("--eval-faces", type=int, default=32, metavar="N",
                   help="held-out faces for the reconstruction report after training (default 32)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="save a resumable checkpoint every N steps (default: the preset's); Ctrl-C also saves")
    p.set_defaults(func=_run_pretrain)
    p = sub.add_parser("train-encoder", help="train the tiny image encoder on renders of the synthetic model")
    p.add_argument("--steps", type=int, default=None, help="override the preset's number of steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="weights path (default data/synthetic/tiny_encoder.pt)")
    p.add_argument("--force", action="store_true", help=force_help)
    p.set_defaults(func=_run_train_encoder)
    p = sub.add_parser("finetune", help="one-shot fine-tuning of D_S into a style (D_T)")
    p.add_argument("--model", default="tiny", help=model_help + "; with a FLAME model give --ds and --exemplar")
    p.add_argument("--style", default=None, help="a procedural style: cartoon, goblin, ogre, alien, elf")
    p.add_argument("--exemplar", nargs=2, type=Path, default=None, metavar=("IDENTITY.obj", "STYLE.obj"),
                   help="your own pair, both in template topology")
    p.add_argument("--preset", choices=["tiny", "paper"], default="tiny")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--fit-steps", type=int, default=None, metavar="N",
                   help="steps fitting z_ref to your --exemplar identity through D_S (default 300)")
    p.add_argument("--train", choices=TRAINABLE, default=None, help="which part of D_T trains (default: the preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64, help="rig render size in pixels")
    p.add_argument("--out", type=Path, default=None,
                   help="D_T path (default data/synthetic/styles/dt_STYLE_PRESET.pt, or ./dt_LABEL_PRESET.pt for --exemplar)")
    p.add_argument("--force", action="store_true", help=force_help)
    p.add_argument("--ds", type=Path, default=None, help="the D_S checkpoint (default data/synthetic/ds_tiny.pt)")
    p.add_argument("--clip-model", default=None, help="use a real CLIP image tower of this open_clip architecture")
    p.add_argument("--clip-weights", type=Path, default=None, help="local CLIP checkpoint file (never downloaded)")
    p.add_argument("--clip-config", type=Path, default=None, help="open_clip model config JSON for --clip-model")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    p.set_defaults(func=_run_finetune)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one ``lego`` command; 0 on success, 2 for bad input, 130 when interrupted."""
    from lego.utils import TrainingInterrupted

    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except TrainingInterrupted as stop:
        saved = f"; saved {stop.checkpoint}: continue with --resume" if stop.checkpoint else ""
        print(f"lego {args.command}: interrupted after step {stop.step}{saved}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f"lego {args.command}: interrupted; nothing was written", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, ImportError) as exc:
        print(f"lego {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
