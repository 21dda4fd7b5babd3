"""ARKit blendshape weights (a CSV, one frame per row) as a morphable model's expression coefficients.

Face trackers write ARKit's 52 blendshape weights, each in [0, 1], one row per
frame: Live Link Face with UpperCamel names (``Timecode, BlendShapeCount,
EyeBlinkLeft, ..., JawOpen, ..., TongueOut, HeadYaw, ...``), MediaPipe's face
landmarker with lowerCamel ones (``_neutral, browDownLeft, ..., jawOpen, ...``).
:func:`load_arkit` reads either and returns ``(T, E)`` coefficients for a model
whose expression components carry ARKit's names, as the ICT head's do
(``lego.assets.load_model("ict")``)::

    psi = load_arkit("take.csv", model)   # (T, E) float32, each in [0, 1]
    clip = make_clip(psi, model)          # lego.animate: jaw 0, the jaw opens by jawOpen

Names are matched after :func:`normalise_name`: case-insensitive, a ``Left`` /
``Right`` suffix read as ``_L`` / ``_R``. ``jawLeft``, ``jawRight``, ``mouthLeft``
and ``mouthRight`` name directions of motion, not sides of the face, and keep
their names. Two special cases on ICT:

* ICT splits ARKit's ``browInnerUp`` and ``cheekPuff`` into a left and a right
  shape; the one ARKit column drives both (any unsided ARKit name does this on a
  model that has only its ``_L`` and ``_R`` halves).
* ``tongueOut`` has no ICT shape (ICT Face Model Light has no tongue): it is
  unmapped, its column ignored, and :func:`arkit_to_expression` warns when it
  carries a non-zero weight.

Sides: ARKit's ``eyeBlinkLeft`` closes the subject's own left eye (the one on the
viewer's right), and ICT's ``_L`` is the subject's left too, so ``Left`` goes
to ``_L`` with no swap. Measured on the mesh, in lego's head frame (y up, the
face toward +z, so the subject's left is +x): ``eyeBlink_L``'s displacement sits
at x = +0.032 m on average (weighted by its size), ``eyeBlink_R``'s at -0.032 m,
``mouthSmile_L``'s at +0.029 m (``tests/test_arkit.py`` checks it).

The mapping onto ICT (:func:`arkit_mapping`; the test reads this table and
compares it with the function)::

    ARKit name          ICT expression(s)
    eyeBlinkLeft        eyeBlink_L
    eyeLookDownLeft     eyeLookDown_L
    eyeLookInLeft       eyeLookIn_L
    eyeLookOutLeft      eyeLookOut_L
    eyeLookUpLeft       eyeLookUp_L
    eyeSquintLeft       eyeSquint_L
    eyeWideLeft         eyeWide_L
    eyeBlinkRight       eyeBlink_R
    eyeLookDownRight    eyeLookDown_R
    eyeLookInRight      eyeLookIn_R
    eyeLookOutRight     eyeLookOut_R
    eyeLookUpRight      eyeLookUp_R
    eyeSquintRight      eyeSquint_R
    eyeWideRight        eyeWide_R
    jawForward          jawForward
    jawLeft             jawLeft
    jawRight            jawRight
    jawOpen             jawOpen
    mouthClose          mouthClose
    mouthFunnel         mouthFunnel
    mouthPucker         mouthPucker
    mouthLeft           mouthLeft
    mouthRight          mouthRight
    mouthSmileLeft      mouthSmile_L
    mouthSmileRight     mouthSmile_R
    mouthFrownLeft      mouthFrown_L
    mouthFrownRight     mouthFrown_R
    mouthDimpleLeft     mouthDimple_L
    mouthDimpleRight    mouthDimple_R
    mouthStretchLeft    mouthStretch_L
    mouthStretchRight   mouthStretch_R
    mouthRollLower      mouthRollLower
    mouthRollUpper      mouthRollUpper
    mouthShrugLower     mouthShrugLower
    mouthShrugUpper     mouthShrugUpper
    mouthPressLeft      mouthPress_L
    mouthPressRight     mouthPress_R
    mouthLowerDownLeft  mouthLowerDown_L
    mouthLowerDownRight mouthLowerDown_R
    mouthUpperUpLeft    mouthUpperUp_L
    mouthUpperUpRight   mouthUpperUp_R
    browDownLeft        browDown_L
    browDownRight       browDown_R
    browInnerUp         browInnerUp_L, browInnerUp_R
    browOuterUpLeft     browOuterUp_L
    browOuterUpRight    browOuterUp_R
    cheekPuff           cheekPuff_L, cheekPuff_R
    cheekSquintLeft     cheekSquint_L
    cheekSquintRight    cheekSquint_R
    noseSneerLeft       noseSneer_L
    noseSneerRight      noseSneer_R
    tongueOut           (none)

Columns that are not blendshapes (:data:`NON_BLENDSHAPE_COLUMNS`: the timecode,
the count, Live Link's head and eye rotations, MediaPipe's ``_neutral``) are
skipped; the head and eye rotations do not drive the head (ICT has one joint).
Any other column is named in one warning and ignored.
"""

from __future__ import annotations

import csv
import math
import warnings
from os import PathLike
from pathlib import Path

import numpy as np

from lego.morphable import MorphableModel, check_coefficients

__all__ = ["ARKIT_NAMES", "NON_BLENDSHAPE_COLUMNS", "WEIGHT_TOLERANCE", "normalise_name", "arkit_mapping",
           "read_arkit_csv", "arkit_to_expression", "load_arkit"]

#: ARKit's 52 blendshapes (``ARFaceAnchor.BlendShapeLocation``), in Apple's order and spelling.
ARKIT_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel",
    "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft",
    "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft", "mouthPressRight",
    "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight", "browDownLeft",
    "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "cheekPuff", "cheekSquintLeft",
    "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)
#: Columns a tracker writes that are not blendshape weights (compared lower-case): Live Link Face's
#: timecode, count and head / eye rotations, MediaPipe's ``_neutral`` score, common frame and time columns.
NON_BLENDSHAPE_COLUMNS: frozenset[str] = frozenset({
    "timecode", "blendshapecount", "headyaw", "headpitch", "headroll", "lefteyeyaw", "lefteyepitch", "lefteyeroll",
    "righteyeyaw", "righteyepitch", "righteyeroll", "_neutral", "frame", "time", "timestamp", "timestamp_ms",
})
#: How far outside [0, 1] a weight may stray and be clipped back (a tracker's rounding);
#: a weight farther out is refused, since ARKit's weights lie in [0, 1].
WEIGHT_TOLERANCE = 1e-3

# Stems whose Left / Right is a direction of motion (the jaw or the mouth moves left), not a side of the face.
_DIRECTIONAL = ("jaw", "mouth")
_BY_KEY: dict[str, str] = {}  # normalised name -> ARKit's spelling, filled below


def normalise_name(name: str) -> str:
    """A blendshape name for matching: lower-case, a side suffix as ``_l`` / ``_r``.

    ``"EyeBlinkLeft"``, ``"eyeBlinkLeft"`` and ``"eyeBlink_L"`` all give ``"eyeblink_l"``;
    ``"jawLeft"`` and ``"jaw_L"`` give ``"jawleft"`` (a direction, see the module's docstring).
    """
    key = name.strip().lower()
    for word, short in (("left", "_l"), ("right", "_r")):
        for suffix in (word, "_" + word, short):
            if key.endswith(suffix) and len(key) > len(suffix):
                stem = key[: -len(suffix)].rstrip("_")
                return stem + (word if stem in _DIRECTIONAL else short)
    return key


_BY_KEY.update({normalise_name(n): n for n in ARKIT_NAMES})


def arkit_mapping(model: MorphableModel) -> dict[str, list[int]]:
    """``{ARKit name: [indices into model.expression_names]}`` for all 52 of :data:`ARKIT_NAMES`.

    A name maps onto the model's component of the same normalised name; an unsided
    ARKit name (``browInnerUp``) the model lacks maps onto its ``_L`` and ``_R`` halves
    if it has them; a name with no match maps onto ``[]`` (unmapped: ``tongueOut`` on ICT).

    Raises:
        ValueError: none of ARKit's names matches the model's expressions (the tiny head's
            ``jaw open``, ``smile``, ...; FLAME's unnamed ``psi0, psi1, ...``).
    """
    index: dict[str, list[int]] = {}
    for i, name in enumerate(model.expression_names):
        index.setdefault(normalise_name(name), []).append(i)
    mapping = {}
    for name in ARKIT_NAMES:
        key = normalise_name(name)
        hits = index.get(key, [])
        if not hits and not key.endswith(("_l", "_r")):
            hits = index.get(key + "_l", []) + index.get(key + "_r", [])
        mapping[name] = sorted(hits)
    if not any(mapping.values()):
        shown = ", ".join(model.expression_names[:6]) + (", ..." if model.n_expr > 6 else "")
        raise ValueError(f"the model {model.name!r} names its expressions {shown}: none is an ARKit blendshape "
                         "(eyeBlinkLeft, jawOpen, ...), so ARKit weights cannot drive it; use the ict head "
                         "(--model ict)")
    return mapping


def _header(path: Path, header: list[str] | None) -> tuple[list[int], tuple[str, ...]]:
    """The blendshape columns of ``header``: their positions and ARKit names; warns once about unknown ones."""
    if header is None or not any(cell.strip() for cell in header):
        raise ValueError(f"{path} is empty: expected a CSV whose header names ARKit blendshapes")
    columns, names, unknown = [], [], []
    for j, cell in enumerate(header):
        name = _BY_KEY.get(normalise_name(cell))
        if name is None:
            if cell.strip().lower() not in NON_BLENDSHAPE_COLUMNS:
                unknown.append(cell.strip() or f"(column {j + 1}, unnamed)")
            continue
        if name in names:
            raise ValueError(f"{path}: the header names {name} twice (columns {columns[names.index(name)] + 1} "
                             f"and {j + 1})")
        columns.append(j)
        names.append(name)
    if not names:
        raise ValueError(f"{path}: no column of the header is an ARKit blendshape; expected a header such as "
                         "Live Link Face's (Timecode,BlendShapeCount,EyeBlinkLeft,...,JawOpen,...,TongueOut) "
                         f"or MediaPipe's (_neutral,browDownLeft,...,jawOpen,...); got: {','.join(header)[:200]}")
    if unknown:
        warnings.warn(f"{path}: ignoring {len(unknown)} column(s) that are neither ARKit blendshapes nor known "
                      f"tracker columns: {', '.join(unknown)}", stacklevel=3)
    return columns, tuple(names)


def _weight(path: Path, cell: str, row: int, line: int, column: str) -> float:
    """One cell as an ARKit weight in [0, 1]: rounding within :data:`WEIGHT_TOLERANCE` clipped, the rest refused."""
    where = f"{path}: row {row} (line {line}), column {column}"
    try:
        value = float(cell)
    except ValueError:
        raise ValueError(f"{where}: {cell.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{where}: {cell.strip()!r} is not a finite number")
    if not -WEIGHT_TOLERANCE <= value <= 1 + WEIGHT_TOLERANCE:
        raise ValueError(f"{where}: {value:g} is not an ARKit weight (they lie in [0, 1])")
    return min(max(value, 0.0), 1.0)


def read_arkit_csv(path: str | PathLike) -> tuple[tuple[str, ...], np.ndarray]:
    """The blendshape columns of an ARKit CSV: their names (:data:`ARKIT_NAMES`' spelling) and ``(T, K)`` weights.

    The header names the columns (Live Link Face's or MediaPipe's spelling, any case),
    each later row is one frame; blank lines are skipped. Non-blendshape columns are
    skipped unread (:data:`NON_BLENDSHAPE_COLUMNS`), unknown ones too, named in one warning.

    Returns:
        ``names`` (K ARKit names, in the file's order) and ``weights (T, K)`` float32 in [0, 1].

    Raises:
        ValueError: an empty file, a header without any ARKit name (the message shows the
            expected header), a name twice, no frames, a row of the wrong length, or a cell that
            is not a finite number in [0, 1] (named by row, line and column).
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:  # -sig: a spreadsheet's byte-order mark
            reader = csv.reader(f)
            columns, names = _header(path, next(reader, None))
            width, rows = max(columns) + 1, []
            for row in reader:
                if not any(cell.strip() for cell in row):
                    continue
                if len(row) < width:
                    raise ValueError(f"{path}: row {len(rows) + 1} (line {reader.line_num}) has {len(row)} "
                                     f"cells; the header's columns need {width}")
                rows.append([_weight(path, row[j], len(rows) + 1, reader.line_num, names[k])
                             for k, j in enumerate(columns)])
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path} is not a text CSV ({exc.reason} at byte {exc.start})") from None
    except csv.Error as exc:
        raise ValueError(f"{path} is not a well-formed CSV: {exc}") from None
    if not rows:
        raise ValueError(f"{path} has a header but no frames: expected one row of weights per frame")
    return names, np.asarray(rows, dtype=np.float32)


def arkit_to_expression(names: tuple[str, ...] | list[str], weights: np.ndarray,
                        model: MorphableModel) -> np.ndarray:
    """``(T, E)`` float32 expression coefficients of ``model`` from ARKit ``weights (T, K)`` of ``names``.

    Every component of the model that no given name drives stays 0. A name that drives
    nothing on this model (``tongueOut`` on ICT) is dropped, with a warning when its weights
    are not all zero.

    Raises:
        ValueError: a model that no ARKit name drives (:func:`arkit_mapping`), a name that is
            not ARKit's, ``weights`` not ``(T, len(names))``, or weights beyond the model's range.
    """
    mapping = arkit_mapping(model)
    weights = np.asarray(weights, dtype=np.float32)
    if weights.ndim != 2 or weights.shape[1] != len(names) or len(weights) < 1:
        raise ValueError(f"ARKit weights must be (T, {len(names)}) with T >= 1, got {weights.shape}")
    unknown = [n for n in names if n not in mapping]
    if unknown:
        raise ValueError(f"not ARKit blendshape names: {', '.join(unknown)} (see lego.arkit.ARKIT_NAMES)")
    psi = np.zeros((len(weights), model.n_expr), np.float32)
    dropped = []
    for k, name in enumerate(names):
        for i in mapping[name]:
            psi[:, i] = weights[:, k]
        if not mapping[name] and np.any(weights[:, k] != 0):
            dropped.append(f"{name} (up to {float(np.abs(weights[:, k]).max()):.3g})")
    if dropped:
        warnings.warn(f"the model {model.name!r} has no shape for {', '.join(dropped)}: dropped", stacklevel=2)
    check_coefficients(psi, "the expression coefficients from ARKit weights")
    return psi


def load_arkit(path: str | PathLike, model: MorphableModel) -> np.ndarray:
    """``(T, E)`` float32 expression coefficients of ``model`` from the ARKit CSV at ``path``, one row per frame.

    The model is checked first (a model without ARKit's names is refused before the file
    is read), then the file (:func:`read_arkit_csv`), then :func:`arkit_to_expression`.
    """
    arkit_mapping(model)
    names, weights = read_arkit_csv(path)
    return arkit_to_expression(names, weights, model)
