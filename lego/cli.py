"""The ``lego`` command.

    lego build-data [--out DIR]     regenerate data/synthetic/ (head and exemplar pairs, to 1e-6 m)
    lego build-data --model ict --from ict_face_model_light.npz
                                    rebuild data/ict/ (the ICT head and its exemplar pairs)
    lego demo --out DIR             the main job: unseen faces in three topologies, five styles, a blend, a GIF,
                                    a rig (on the ICT head; --model tiny for the procedural one)
    lego pretrain --preset tiny     train D_S (default: data/synthetic/ds_tiny.pt)
    lego train-encoder              train the tiny image encoder (data/synthetic/tiny_encoder.pt)
    lego finetune --style NAME | --exemplar IDENTITY.obj STYLE.obj
                                    one-shot fine-tuning of D_S into D_T
    lego train-mage                 train MAGE, the any-topology encoder (data/synthetic/mage_tiny.pt)
    lego stylize FACE --style NAME --out OUT.obj [--topology template|input|FILE]
                                    a face in any topology (mesh or point cloud), stylized
    lego reconstruct FACE --out OUT.obj [--align]
                                    the 3DMM fit of a face in any topology, in the template's topology
    lego blend FACE --styles A,B --weights 0.5,0.5 --out OUT.obj
                                    the same with a blend of styles
    lego animate FACE --style NAME --clip talk --out OUT.gif
                                    a stylized face driven by an expression clip (GIF, or MP4)
    lego animate FACE --style NAME --arkit TAKE.csv --model ict --out OUT.gif
                                    the same driven by ARKit blendshape weights (Live Link Face, MediaPipe)
    lego export-rig FACE --style NAME --out DIR
                                    the stylized neutral and one target per expression (OBJ, GLB morphs)
    lego avatar PHOTO --style NAME --out DIR
                                    a photo's face fitted and stylized, with its rig (the photo extra)

Every command checks its inputs and that its output can be written before any
work, never replaces an existing output without ``--force`` (``--resume`` for
pretraining), and writes into a temporary file or folder that moves into place
only when it succeeds, so a failure or a kill leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from lego.assets import DEFAULT_HEAD, HEADS, SHIPPED_PRESETS, STYLE_PRESETS
from lego.finetune import TRAINABLE
from lego.mage.fit import MAX_FIT_RESIDUAL_MM
from lego.recipes import DEFAULT_RECIPE, RECIPES
from lego.utils import TrainingInterrupted, apply_thread_setting

__all__ = ["build_parser", "main"]


def _add_mesh_job_options(p: argparse.ArgumentParser, model_option: dict) -> None:
    """The options stylize, blend and reconstruct share (lego.commands.stylize.read_job reads them)."""
    p.add_argument("--out", type=Path, required=True, help="output mesh (.obj, .ply or .glb)")
    p.add_argument("--topology", default="template",
                   help="template (default), input (the face's own vertices), or a mesh file on the template")
    p.add_argument("--expression", default=None, help="psi coefficients, comma-separated, replacing the face's")
    p.add_argument("--align", action="store_true",
                   help="first align the face to the template (another frame or unit); the output comes back "
                        "in the input's own frame and units")
    p.add_argument("--landmarks", type=Path, default=None, metavar="FILE",
                   help="align from a few named points of the face (implies --align): a JSON object from landmark "
                        "names (the head's: nose_tip, multipie_00 ... multipie_67 of the 68-point markup on ICT, "
                        "left_eye, ...) to the input's vertex indices or points, at least 3; for a partial face "
                        "(a mask, a frontal scan), which --align alone can place on another part of the head")
    p.add_argument("--refine-steps", type=int, default=None,
                   help="steps fitting MAGE's latent to the face itself (default: the head's, lego.assets.Head.refine_steps; "
                        "0: MAGE alone, faster and about 5x less accurate)")
    p.add_argument("--model", **model_option)
    _add_fit_check_option(p)


def _fit_bound(text: str) -> float | None:
    """``--max-fit-mm``: millimetres, 0 for no check (None)."""
    value = float(text)
    return None if value == 0 else value


def _add_fit_check_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-fit-mm", type=_fit_bound, default=MAX_FIT_RESIDUAL_MM, metavar="MM",
                   help=f"refuse a face that the refined fit lies farther from than this, RMS (default "
                        f"{MAX_FIT_RESIDUAL_MM:g}: a face in another frame; 0: no check)")


def _add_application_parsers(sub: argparse._SubParsersAction, force_help: str) -> None:
    """The commands of the main job: stylize, blend, animate, export-rig."""
    model_option = dict(default=DEFAULT_HEAD, metavar="HEAD",
                        help=f"the head to run on (default {DEFAULT_HEAD}): ict, the ICT Face Model Light (real "
                             "faces); tiny, the procedural head; or a model file of your own (a FLAME .pkl or a lego "
                             ".npz) with the ds.pt and mage.pt the training commands wrote beside it")
    preset_option = dict(choices=STYLE_PRESETS, default=None,
                         help="which D_T a style name loads, styles/dt_STYLE_PRESET.pt (default auto; the shipped "
                              f"heads ship {', '.join(SHIPPED_PRESETS)}): "
                              + "; ".join(f"{r.name}: {r.summary}" for r in RECIPES.values()))
    for name in ("stylize", "blend"):
        p = sub.add_parser(name, help="stylize a face in any topology (OBJ/PLY/GLB, mesh or point cloud)"
                           if name == "stylize" else "stylize a face with a blend of styles")
        p.add_argument("input", type=Path, help="the face: OBJ, PLY or GLB, a mesh or a point cloud, in meters")
        if name == "stylize":
            p.add_argument("--style", default=None, help="a shipped style: cartoon, goblin, ogre, alien, elf")
            p.add_argument("--dt", type=Path, default=None, help="a D_T file from lego finetune")
        else:
            p.add_argument("--styles", required=True, help="styles or D_T files, comma-separated: goblin,elf")
            p.add_argument("--weights", default=None, help="one weight per style, summing to 1 (default: equal)")
        _add_mesh_job_options(p, model_option)
        p.add_argument("--preset", **preset_option)
        p.add_argument("--force", action="store_true", help=force_help)
        p.set_defaults(command_module="stylize")
    p = sub.add_parser("reconstruct", help="the 3DMM fit of a face in any topology (D_S of its latent), in the "
                       "template's topology")
    p.add_argument("input", type=Path, help="the face: OBJ, PLY or GLB, a mesh or a point cloud, in meters")
    _add_mesh_job_options(p, model_option)
    p.add_argument("--force", action="store_true", help=force_help)
    p.set_defaults(command_module="reconstruct")
    p = sub.add_parser("animate", help="a stylized face driven by an expression clip, as a GIF or MP4")
    p.add_argument("input", type=Path, help="the face: OBJ, PLY or GLB, a mesh or a point cloud, in meters")
    p.add_argument("--style", required=True, help="a shipped style or a D_T file")
    source = p.add_mutually_exclusive_group()  # one clip: a named one or an array, or an ARKit take
    source.add_argument("--clip", default=None,
                        help="talk (the default), smile, surprise, jaw, or a .npy (T, E[+1]) array")
    source.add_argument("--arkit", type=Path, default=None, metavar="CSV",
                        help="instead of --clip: ARKit blendshape weights in [0, 1], one frame per row, as Live "
                             "Link Face or MediaPipe write them (header EyeBlinkLeft,...,JawOpen,... in any case); "
                             "drives a head with ARKit's expression names (--model ict); browInnerUp and "
                             "cheekPuff drive both of ICT's halves, tongueOut nothing")
    p.add_argument("--out", type=Path, required=True, help="output .gif (or .mp4 with imageio-ffmpeg)")
    p.add_argument("--frames", type=int, default=24, help="frames of a named clip")
    p.add_argument("--size", type=int, default=256, help="picture size in pixels")
    p.add_argument("--fps", type=float, default=12)
    p.add_argument("--meshes", type=Path, default=None, help="also write every frame as OBJ into this folder")
    p.add_argument("--model", **model_option)
    p.add_argument("--preset", **preset_option)
    p.add_argument("--force", action="store_true", help=force_help)
    _add_fit_check_option(p)
    p.set_defaults(command_module="animate")
    p = sub.add_parser("export-rig", help="a stylized blend-shape rig: OBJ targets and a GLB with morph targets")
    p.add_argument("input", type=Path, help="the face: OBJ, PLY or GLB, a mesh or a point cloud, in meters")
    p.add_argument("--style", required=True, help="a shipped style or a D_T file")
    p.add_argument("--out", type=Path, required=True, help="output folder (new, empty, or an earlier rig's)")
    p.add_argument("--amplitude", type=float, default=None,
                   help="each expression target's coefficient (default: 1, a full blend shape, on a head whose "
                        "expressions are blend weights such as ICT's; 2 std on a head of normal coefficients)")
    p.add_argument("--jaw", type=float, default=0.3,
                   help="the skinned jaw target's opening, radians (tiny head; ICT's jawOpen is an expression)")
    p.add_argument("--model", **model_option)
    p.add_argument("--preset", **preset_option)
    _add_fit_check_option(p)
    p.set_defaults(command_module="export_rig")
    _add_avatar_parser(sub, model_option, preset_option)


def _add_avatar_parser(sub: argparse._SubParsersAction, model_option: dict, preset_option: dict) -> None:
    p = sub.add_parser("avatar", help="a photo to a stylized, animatable face (the paper's image-based avatar, "
                       "offline; needs the photo extra)")
    p.add_argument("photo", type=Path, help="the photo: PNG, JPEG, ... with a face seen from the front or up to "
                   "about 45 degrees turned")
    p.add_argument("--style", required=True, help="a style of the head (cartoon, goblin, ogre, alien, elf) or a D_T file")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder (new, empty, or an earlier avatar's): fitted.obj, stylized.obj, rig.glb, "
                        "fit.png, report.json")
    p.add_argument("--face", type=int, default=None, metavar="N",
                   help="which face when the photo has several, numbered by the detector's confidence (default 0)")
    p.add_argument("--amplitude", type=float, default=None,
                   help="each rig target's blend weight (default 1, the whole expression)")
    p.add_argument("--model", **{**model_option, "help": f"the head (default {DEFAULT_HEAD}); it needs the 68 "
                                 "landmarks, which the ICT head has"})
    p.add_argument("--preset", **preset_option)
    p.set_defaults(command_module="avatar")


def _add_training_parsers(sub: argparse._SubParsersAction, force_help: str, model_help: str,
                          unfinished_help: str) -> None:
    """The commands that train the shipped networks: pretrain, train-encoder, train-mage."""
    p = sub.add_parser("pretrain", help="train the surface deformation network D_S on a morphable model")
    p.add_argument("--model", default="tiny", help=model_help)
    p.add_argument("--preset", choices=["tiny", "face", "paper"], default="tiny",
                   help="tiny: the procedural head on a CPU; face: a real face (ICT) on a CPU in an hour; paper: LeGO's sizes")
    p.add_argument("--sampler", choices=["sims", "hybrid", "vertex"], default="sims")
    p.add_argument("--conditioning", choices=["hyper", "film"], default="hyper")
    p.add_argument("--steps", type=int, default=None, help="override the preset's number of steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None,
                   help="checkpoint path (default data/synthetic/ds_PRESET.pt; for a model file of your own, ds.pt beside it)")
    p.add_argument("--resume", action="store_true", help="continue from --out if it exists")
    p.add_argument("--force", action="store_true", help=force_help)
    p.add_argument("--eval-faces", type=int, default=32, metavar="N",
                   help="held-out faces for the reconstruction report after training (default 32)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="save a resumable checkpoint every N steps (default: the preset's); Ctrl-C also saves")
    p.set_defaults(command_module="pretrain")
    p = sub.add_parser("train-encoder", help="train the tiny image encoder on renders of the synthetic model")
    p.add_argument("--steps", type=int, default=None, help="override the preset's number of steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="weights path (default data/synthetic/tiny_encoder.pt)")
    p.add_argument("--force", action="store_true", help=force_help)
    p.set_defaults(command_module="train_encoder")
    p = sub.add_parser("train-mage", help="train MAGE, the encoder from a face in any topology to D_S's latent")
    p.add_argument("--model", default="tiny", metavar="HEAD",
                   help="the head whose D_S MAGE encodes for: tiny (default), ict, or a model file of your own "
                        "(its D_S ds.pt beside it; MAGE is written there as mage.pt)")
    p.add_argument("--steps", type=int, default=None, help="override the tiny preset's number of steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="weights path (default data/synthetic/mage_tiny.pt)")
    p.add_argument("--warm-start", type=int, default=None, metavar="N",
                   help="faces for the ridge warm start of the projection head (default: the preset's 512)")
    p.add_argument("--ds", type=Path, default=None, help="the D_S checkpoint (default: the head's own, ds.pt beside a model file of your own)")
    p.add_argument("--allow-unfinished", action="store_true", help=unfinished_help)
    p.add_argument("--force", action="store_true", help=force_help)
    p.set_defaults(command_module="train_mage")


def build_parser() -> argparse.ArgumentParser:
    """The ``lego`` argument parser; each command's ``command_module`` (in :mod:`lego.commands`) runs it."""
    parser = argparse.ArgumentParser(prog="lego", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    force_help = "replace an existing output (never done without it)"
    unfinished_help = "use a D_S whose pretraining stopped early (an interrupted or periodic checkpoint)"
    p = sub.add_parser("build-data", help="regenerate a head's shipped data: data/synthetic/ (equal to the shipped "
                       "files to 1e-6 m), or data/ict/ with --model ict --from PATH")
    p.add_argument("--model", choices=("tiny", "ict"), default="tiny", help="the head whose data to build")
    p.add_argument("--from", dest="source", type=Path, default=None,
                   help="with --model ict: the packed ict_face_model_light.npz (LICENSE-ICT-FaceKit beside it)")
    p.add_argument("--out", type=Path, default=None, help="folder to write into (default: the head's data folder)")
    p.add_argument("--force", action="store_true", help=force_help)
    p.set_defaults(command_module="build_data")
    p = sub.add_parser("demo", help="the main job on the shipped models: unseen faces in three topologies, five styles, "
                       "a blend, a talking GIF, index.html")
    p.add_argument("--model", choices=sorted(HEADS), default=DEFAULT_HEAD,
                   help=f"the shipped head to run on (default {DEFAULT_HEAD})")
    p.add_argument("--out", type=Path, default=Path("demo_out"),
                   help="output folder: new, empty, or an earlier demo's (replaced atomically)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=256, help="picture size in pixels")
    p.set_defaults(command_module="demo")
    model_help = ("the morphable model: a shipped head (tiny, the synthetic one; ict, the ICT Face Model Light), "
                  "or path/to/generic_model.pkl (FLAME)")
    _add_training_parsers(sub, force_help, model_help, unfinished_help)
    _add_application_parsers(sub, force_help)
    p = sub.add_parser("finetune", help="one-shot fine-tuning of D_S into a style (D_T)")
    p.add_argument("--model", default="tiny", help=model_help + "; with a model file of your own give --exemplar (the D_S is read from ds.pt beside it, the D_T written to styles/ there)")
    p.add_argument("--style", default=None, help="a procedural style: cartoon, goblin, ogre, alien, elf")
    p.add_argument("--exemplar", nargs=2, type=Path, default=None, metavar=("IDENTITY.obj", "STYLE.obj"),
                   help="your own pair, both in template topology")
    p.add_argument("--preset", choices=tuple(RECIPES), default=DEFAULT_RECIPE,
                   help="the recipe (lego.recipes): " + "; ".join(f"{r.name}: {r.summary}" for r in RECIPES.values())
                   + ". auto reads --second-exemplar (for --style, the style on three other identities)")
    p.add_argument("--second-exemplar", nargs=2, type=Path, default=None, action="append",
                   metavar=("IDENTITY2.obj", "STYLE2.obj"),
                   help="for --preset auto: the same style made on another identity, both in template topology; "
                        "repeat it for more validation pairs")
    p.add_argument("--steps", type=int, default=None, help="override the recipe's steps (a fit to a transfer: its fitting steps)")
    p.add_argument("--fit-steps", type=int, default=None, metavar="N",
                   help="steps fitting z_ref to your --exemplar identity through D_S (default 300)")
    p.add_argument("--pool", type=int, default=None, metavar="N",
                   help="a fitting recipe's pool of the model's faces with their transfers computed once "
                        "(auto: 3000; fewer fit faster)")
    p.add_argument("--train", choices=TRAINABLE, default=None, help="which part of D_T trains (default: the preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64, help="rig render size in pixels")
    p.add_argument("--out", type=Path, default=None,
                   help="D_T path (default data/synthetic/styles/dt_STYLE_PRESET.pt, or ./dt_LABEL_PRESET.pt for --exemplar)")
    p.add_argument("--force", action="store_true", help=force_help)
    p.add_argument("--ds", type=Path, default=None, help="the D_S checkpoint (default: the head's own, ds.pt beside a model file of your own)")
    p.add_argument("--allow-unfinished", action="store_true", help=unfinished_help)
    p.add_argument("--clip-model", default=None, help="use a real CLIP image tower of this open_clip architecture")
    p.add_argument("--clip-weights", type=Path, default=None, help="local CLIP checkpoint file (never downloaded)")
    p.add_argument("--clip-config", type=Path, default=None, help="open_clip model config JSON for --clip-model")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    p.set_defaults(command_module="finetune")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one ``lego`` command; 0 on success, 2 for bad input, 130 when interrupted."""
    args = build_parser().parse_args(argv)
    try:
        apply_thread_setting()  # a bad LEGO_THREADS is an error of this command, not a traceback at import
        # Lazy on purpose: a command imports only its own stack (the renderer, GL, trimesh).
        importlib.import_module(f"lego.commands.{args.command_module}").main(args)
    except TrainingInterrupted as stop:
        saved = f"; saved {stop.checkpoint}: continue with --resume" if stop.checkpoint else ""
        print(f"lego {args.command}: interrupted after step {stop.step}{saved}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f"lego {args.command}: interrupted; nothing was written", file=sys.stderr)
        return 130
    except (ValueError, ImportError, OSError) as exc:  # OSError: a missing file, a full disk, a file-size limit
        print(f"lego {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
