"""The registry of shipped files: for each head, where its morphable model, D_S, MAGE,
image encoder, exemplar pairs and D_T per style live, and how they load.

    from lego.assets import load_model, load_ds, load_style
    model = load_model("tiny")                    # the shipped synthetic head
    ds = load_ds("tiny")                          # its pretrained D_S
    dt = load_style("goblin", ds)                 # a shipped style's D_T, checked against that D_S

A head of one's own (a licensed FLAME, say) works the same way: give the model file instead of a
name (``load_ds("my/generic_model.pkl")``, ``lego stylize --model my/generic_model.pkl``) and its
networks are read from beside it, in the shipped heads' layout (:func:`user_head`)::

    my/generic_model.pkl            the model (a FLAME pickle, or a lego .npz)
    my/ds.pt                        lego pretrain --model my/generic_model.pkl --preset paper
    my/mage.pt                      lego train-mage --model my/generic_model.pkl
    my/styles/dt_STYLE_PRESET.pt    lego finetune --model my/generic_model.pkl --exemplar A.obj B.obj

This is the one module that knows file names under ``data/``: inference code
(:mod:`lego.stylize`) loads through it and never imports a trainer, and a second
head is one more :data:`HEADS` entry. It sits above the methods (it loads their
networks) and below the applications.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import torch

from lego.checkpoints import load_dt, load_network
from lego.encoders.tiny import TinyImageEncoder, load_tiny_encoder
from lego.exemplar import Exemplar, check_style_name, read_exemplar
from lego.mage.files import load_mage as load_mage_file
from lego.mage.fit import DEFAULT_REFINE_LR, DEFAULT_REFINE_STEPS, MAX_FIT_POINTS
from lego.mage.model import MAGE
from lego.morphable import MorphableModel
from lego.nets import SurfaceDeformationNetwork
from lego.photo.embedding import LandmarkEmbedding
from lego.recipes import RECIPES, SHIPPED_RECIPES
from lego.styles import STYLES
from lego.utils import data_dir, data_root

__all__ = ["DEFAULT_HEAD", "Head", "HEADS", "head_files", "user_head", "MODEL_SUFFIXES", "dt_path", "load_model", "load_ds", "load_style", "load_encoder", "load_mage",
           "load_exemplar", "load_landmark_embedding", "DEFAULT_STYLE_PRESET", "STYLE_PRESETS", "SHIPPED_PRESETS"]

#: The head the main job (demo, stylize, blend, animate, export-rig, reconstruct) runs on.
DEFAULT_HEAD = "ict"
#: The files a head of one's own may be given as: a FLAME pickle or a lego model (``MorphableModel.save``).
MODEL_SUFFIXES = (".pkl", ".npz")
#: The preset of the shipped D_T files a style name loads.
DEFAULT_STYLE_PRESET = "auto"
#: Every preset a D_T file may be named after (``dt_STYLE_PRESET.pt``): each recipe of ``lego.recipes``.
STYLE_PRESETS = tuple(RECIPES)
#: The presets whose D_T ships for every named style.
SHIPPED_PRESETS = SHIPPED_RECIPES


@dataclass(frozen=True)
class Head:
    """Where one head's shipped files live (all inside ``folder()``).

    Attributes:
        name: the registry key (``lego ... --model NAME``).
        folder: the head's data folder (a function: ``LEGO_DATA`` may move it at run time).
        model_file, ds_file, mage_file, encoder_file: file names inside the folder (``encoder_file``
            None: the head renders like the tiny one and shares its image encoder).
        styles: the named styles whose exemplar pairs and D_T files ship.
        rebuild: the command that regenerates a missing model file.
        ds_preset: the ``lego pretrain --preset`` its shipped D_S was trained with.
        refine_lr: the learning rate :func:`lego.mage.refine_latent` polishes MAGE's latent with. On the
            ICT head's D_S (z 64 + 64) the tiny head's 0.02 overshoots and the surface slides: measured on
            held-out faces with expressions, 0.01 took a 25 % simplification from 5.8 mm (vertex RMS
            from the true face) to 1.0 mm and the template mesh from 2.2 to 0.8 mm (a 3k cloud: 1.8 to 2.1).
        refine_steps, refine_points: the refinement's Adam steps, and at most how many of the face's points
            take part. The ICT head's 75 and 4,000 (against 150 and 6,000) took ``lego stylize`` of a
            10k-vertex face from 6.4 to 3.6 s: measured on 4 held-out faces with expressions, the face region's
            surface error went from 0.596 / 0.686 / 0.580 mm (a 2k decimation / a 4k noisy cloud / a 10k
            remesh) to 0.615 / 0.681 / 0.597 mm, and the refinement of the 10k mesh from 6.3 to 2.4 s;
            50 steps gave 0.659 / 0.694 / 0.672 mm, and larger learning rates at fewer steps were worse
            (``benchmarks/refine_settings.py``).
        photo_landmarks: the file of the landmark embedding a photo's 68 detected points are fitted with
            (:mod:`lego.photo.embedding`; None: the model's own ``multipie_NN`` vertices, if it has them).
    """

    name: str
    folder: Callable[[], Path]
    model_file: str
    ds_file: str
    mage_file: str
    encoder_file: str | None
    styles: tuple[str, ...]
    rebuild: str
    ds_preset: str = "tiny"
    refine_lr: float = DEFAULT_REFINE_LR
    refine_steps: int = DEFAULT_REFINE_STEPS
    refine_points: int = MAX_FIT_POINTS
    photo_landmarks: str | None = None

    @property
    def model_path(self) -> Path:
        return self.folder() / self.model_file

    def ds_path(self, preset: str | None = None) -> Path:
        """The shipped D_S (``preset=None``), or where ``lego pretrain --preset PRESET`` writes this head's."""
        return self.folder() / (self.ds_file if preset is None else f"ds_{preset}.pt")

    @property
    def mage_path(self) -> Path:
        return self.folder() / self.mage_file

    @property
    def encoder_path(self) -> Path:
        return HEADS["tiny"].encoder_path if self.encoder_file is None else self.folder() / self.encoder_file

    @property
    def exemplar_dir(self) -> Path:
        return self.folder() / "exemplars"

    def dt_path(self, style: str, preset: str) -> Path:
        """Where the D_T of ``style`` fitted with ``preset`` lives: ``styles/dt_STYLE_PRESET.pt``."""
        return self.folder() / "styles" / f"dt_{style}_{preset}.pt"


#: Every head lego ships, by name.
HEADS: dict[str, Head] = {
    "tiny": Head("tiny", data_dir, "tiny_head.npz", "ds_tiny.pt", "mage_tiny.pt", "tiny_encoder.pt",
                 tuple(STYLES), "lego build-data"),
    # The ICT Face Model Light (lego.heads.ict): real faces. It renders like the tiny head (the same
    # cameras and shading), so it shares the tiny head's image encoder.
    "ict": Head("ict", lambda: data_root() / "ict", "ict_head.npz", "ds.pt", "mage.pt", None, tuple(STYLES),
                "lego build-data --model ict --from PATH/TO/ict_face_model_light.npz", ds_preset="face",
                refine_lr=0.01, refine_steps=75, refine_points=4000, photo_landmarks="photo_landmarks.json"),
}


def head_files(name: str | PathLike = "tiny") -> Head:
    """The registry entry of a shipped head, or for a model file (``.pkl``, ``.npz``) the head of one's own
    it stands for (:func:`user_head`); a clear error naming the choices for anything else."""
    key = str(name)
    if key in HEADS:
        return HEADS[key]
    if Path(key).suffix in MODEL_SUFFIXES:
        return user_head(key)
    raise ValueError(f"unknown head {key!r}: the shipped heads are {', '.join(sorted(HEADS))}, or give a model file "
                     "(a FLAME generic_model.pkl or a lego .npz) with its ds.pt and mage.pt beside it")


def user_head(model_file: str | PathLike) -> Head:
    """A head of one's own: the model file, and its networks beside it in the shipped layout (``ds.pt``,
    ``mage.pt``, ``styles/dt_STYLE_PRESET.pt``; the module docstring shows which command writes each).

    Its name is the path as given; its styles are the names of the D_T files in ``styles/``; it renders
    like the tiny head and shares its image encoder; its refinement runs at
    :data:`~lego.mage.fit.DEFAULT_REFINE_LR`. The files are looked for when they are loaded, so a missing
    one is reported with the command that makes it.

    Raises:
        ValueError: not a ``.pkl`` or ``.npz`` file name.
    """
    path = Path(model_file)
    if path.suffix not in MODEL_SUFFIXES:
        raise ValueError(f"a head of one's own is given as its model file ({' or '.join(MODEL_SUFFIXES)}), "
                         f"got {str(model_file)!r}")
    folder = path.parent
    # Its styles are the D_T files lego finetune wrote there (dt_STYLE_PRESET.pt; a style's name may hold "_").
    styles = tuple(sorted({f.stem[3:].rsplit("_", 1)[0] for f in (folder / "styles").glob("dt_*_*.pt")}))
    return Head(str(model_file), lambda: folder, path.name, "ds.pt", "mage.pt", None, styles,
                f"lego pretrain --model {model_file}", ds_preset="paper")


def dt_path(style: str, preset: str, head_name: str = "tiny") -> Path:
    """Where a shipped style's D_T lives (see :meth:`Head.dt_path`)."""
    return head_files(head_name).dt_path(style, preset)


def load_model(spec: str | PathLike = "tiny", *, n_shape: int = 300, n_expr: int = 100) -> MorphableModel:
    """The model a command runs on: a shipped head's name (``"tiny"``), a FLAME
    ``generic_model.pkl``, or a lego ``.npz`` written by :meth:`MorphableModel.save`.

    ``n_shape`` / ``n_expr`` apply to a FLAME pickle (FLAME 2020/2023 carry 300 / 100).

    Raises:
        FileNotFoundError: a shipped head's file is missing (says how to rebuild it), or no such file.
        ValueError: a file that is neither ``.pkl`` nor ``.npz``.
    """
    if str(spec) in HEADS:
        entry = HEADS[str(spec)]
        if not entry.model_path.exists():
            raise FileNotFoundError(f"{entry.model_path} is missing; run `{entry.rebuild}` to regenerate it")
        return MorphableModel.load(entry.model_path)
    path = Path(spec)
    if not path.is_file():
        raise FileNotFoundError(f"--model {spec}: no such file (use {' or '.join(sorted(HEADS))}, "
                                "or a model file: a FLAME generic_model.pkl or a lego .npz)")
    if path.suffix == ".npz":
        return MorphableModel.load(path)
    if path.suffix != ".pkl":
        raise ValueError(f"--model {spec}: expected {' or '.join(sorted(HEADS))}, a FLAME .pkl or a lego .npz")
    return MorphableModel.from_flame(path, n_shape=n_shape, n_expr=n_expr)


def load_ds(head_name: str = "tiny") -> SurfaceDeformationNetwork:
    """A head's pretrained D_S: a shipped head's, or ``ds.pt`` beside a model file of one's own (:func:`user_head`).

    Raises:
        FileNotFoundError: the file is missing (says how to restore or retrain it).
    """
    entry = head_files(head_name)
    path = entry.ds_path()
    if not path.is_file():
        restore = "restore it from git or " if str(head_name) in HEADS else ""
        raise FileNotFoundError(f"the {head_name} head's D_S is missing ({path}); {restore}train it "
                                f"with `lego pretrain --model {head_name} --preset {entry.ds_preset} --out {path}`")
    return load_network(path)[0]


def load_style(style: str | PathLike, ds: SurfaceDeformationNetwork, *, preset: str = DEFAULT_STYLE_PRESET,
               head_name: str = "tiny") -> SurfaceDeformationNetwork:
    """A D_T in eval mode: a style's name (its ``preset`` file in the head's ``styles/``) or a D_T file, checked
    against ``ds``.

    Raises:
        ValueError: neither a shipped style nor a ``.pt`` file, or a D_T of another D_S.
        FileNotFoundError: no such D_T file.
    """
    entry, key = head_files(head_name), str(style)
    if key in entry.styles:
        path = entry.dt_path(key, preset)
    elif Path(key).suffix == ".pt":
        path = Path(key)
    else:
        named = f"one of {', '.join(entry.styles)}" if entry.styles else f"a style in {entry.folder() / 'styles'}"
        raise ValueError(f"unknown style {key!r}: give {named} or a D_T file (.pt)")
    if not path.is_file():
        raise FileNotFoundError(f"no D_T at {path}; make it with `lego finetune`")
    return load_dt(path, ds)[0].eval()


def load_encoder(head_name: str = "tiny", *, device: str | torch.device | None = None) -> TinyImageEncoder:
    """A shipped head's tiny image encoder, in eval mode and frozen."""
    return load_tiny_encoder(head_files(head_name).encoder_path, device=device)


def load_mage(head_name: str = "tiny", *, ds: SurfaceDeformationNetwork | None = None,
              device: str | torch.device | None = None) -> MAGE:
    """A head's MAGE (shipped, or ``mage.pt`` beside a model file of one's own), checked against ``ds`` (default: the head's shipped D_S, by its stored id)."""
    entry = head_files(head_name)
    if not entry.mage_path.is_file():
        restore = "restore it from git or " if str(head_name) in HEADS else ""
        raise FileNotFoundError(f"the {head_name} head's MAGE is missing ({entry.mage_path}); {restore}"
                                f"train it with `lego train-mage --model {head_name}` (a few CPU minutes)")
    return load_mage_file(entry.mage_path, ds=ds, ds_file=entry.ds_path() if ds is None else None, device=device)


def load_exemplar(style: str, head_name: str = "tiny") -> Exemplar:
    """A shipped style's exemplar pair (M_S, M_T) with its coefficients Phi_ref.

    Raises:
        ValueError: not a shipped style (says what to use for one's own pair).
        FileNotFoundError: the file is missing (says how to rebuild it).
    """
    entry = head_files(head_name)
    check_style_name(style)
    if style not in entry.styles:
        raise ValueError(f"unknown style {style!r}; shipped styles: {sorted(entry.styles)}")
    return read_exemplar(entry.exemplar_dir / f"{style}.npz", hint=f"run `{entry.rebuild}` to regenerate it")


def load_landmark_embedding(head_name: str | PathLike = DEFAULT_HEAD, model: MorphableModel | None = None
                            ) -> LandmarkEmbedding:
    """Where a photo's 68 detected landmarks lie on a head: its calibrated file (``Head.photo_landmarks``), or
    the model's own ``multipie_NN`` vertices.

    Raises:
        ValueError: the head has neither (the tiny head, a FLAME pickle: no 68-point landmarks).
        FileNotFoundError: the head's calibrated file is missing.
    """
    entry = head_files(head_name)
    model = load_model(head_name) if model is None else model
    if entry.photo_landmarks is None:
        return LandmarkEmbedding.from_vertices(model)
    path = entry.folder() / entry.photo_landmarks
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing; restore it from git or rebuild it with "
                                "`python benchmarks/avatar_fit.py --calibrate` (needs the photo extra)")
    return LandmarkEmbedding.load(path).check(model)
