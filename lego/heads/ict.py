"""The ICT Face Model Light as a lego head: real light-stage identities and 53 ARKit-named expressions.

Source: ICT-FaceKit (USC Institute for Creative Technologies, ``ICT-VGL/ICT-FaceKit``, folder
``FaceXModel/``), MIT licence; packed losslessly as ``ict_face_model_light.npz`` (centimetres, its
polygons, 100 identity modes, 53 expressions, the Multi-PIE 68 landmarks). :func:`build_ict_head`
turns it into a :class:`~lego.morphable.MorphableModel`:

* the face and the head and neck submeshes (ICT's vertices ``[0, 11248)``), quads split into
  triangles, and the two eyeballs (ICT's inner eyeball spheres, ``[22221, 23021)`` and
  ``[23791, 24591)``; the outer ones are the corneas): without them a render shows empty eye
  holes. The mouth and eye sockets, teeth, corneas and lashes are left out;
* metres, in ICT's own frame: y up, the face toward +z, the origin of ICT's model space
  (about the centre of the head, behind the nose);
* decimated part by part (the head to ``vertices`` vertices, each eyeball to
  ``EYEBALL_VERTICES``) by quadric decimation, each new vertex moved onto its part's original
  surface and every shape (the neutral, each identity mode, each expression) resampled
  there barycentrically, so the model is the original one evaluated at those surface points;
* the first ``identity_modes`` identity modes (coefficients ~ N(0, 1), as ICT draws them) and all
  53 expressions with their ARKit names (blend weights, ICT's range [0, 1]);
* regions found geometrically around the nose tip (``lego.morphable.flame_regions``: ICT shares
  FLAME's frame convention and an adult's proportions), and the 68 landmarks as ``multipie_NN`` (``nose_tip``: ``multipie_30``);
* no skinning: one root joint. The jaw opens through the ``jawOpen`` blendshape;
* expressions sampled as blend weights in [0, 1] (``expression_prior="blendshape"``).

``build_report`` measures what the decimation loses: the distance of the original surface's
face-region vertices to the decimated surface, in mm, for the neutral and for random faces.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from lego.morphable import MorphableModel, flame_regions
from lego.remesh import closest_point, decimate

__all__ = ["ICT_HEAD_VERTICES", "ICT_FACE_VERTICES", "ICT_EYEBALLS", "EYEBALL_VERTICES", "DEFAULT_VERTICES", "DEFAULT_IDENTITY_MODES", "read_ict",
           "ict_parts", "ict_surface", "ict_regions", "build_ict_head", "build_report"]

#: ICT's submeshes by vertex range: the face is [0, 9409), the head and neck [9409, 11248).
ICT_FACE_VERTICES, ICT_HEAD_VERTICES = 9409, 11248
#: ICT's inner eyeball spheres (left of the face, right of the face), by vertex range.
ICT_EYEBALLS = ((22221, 23021), (23791, 24591))
#: Each eyeball's vertex count after decimation: a sphere reads as one at this size.
EYEBALL_VERTICES = 120
#: The lego head's size: about FLAME's 5,023 vertices, which keeps CPU training practical.
DEFAULT_VERTICES = 5000
#: Identity modes kept: the first 40 hold 97 % of the identity variance on the face (ICT's README).
DEFAULT_IDENTITY_MODES = 40
_CM = 0.01  # ICT's centimetres, in metres
_KEYS = {"neutral": 2, "faces": 2, "identity": 3, "expression": 3, "expression_names": 1, "landmarks_multipie68": 1}


def read_ict(path: str | PathLike) -> dict[str, np.ndarray]:
    """The packed ICT Face Model Light (``ict_face_model_light.npz``), its keys and shapes checked.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a key is missing or an array has the wrong shape.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (the packed ICT model, ict_face_model_light.npz, expected)")
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in _KEYS if k not in z.files]
        if missing:
            raise ValueError(f"{path} is not the packed ICT Face Model Light: it has no {missing}")
        data = {k: np.array(z[k]) for k in _KEYS}
    n = len(data["neutral"])
    if (data["neutral"].shape != (n, 3) or data["faces"].ndim != 2 or data["faces"].shape[1] != 4
            or data["identity"].shape[1:] != (n, 3) or data["expression"].shape[1:] != (n, 3)
            or len(data["expression_names"]) != len(data["expression"]) or n < ICT_HEAD_VERTICES):
        raise ValueError(f"{path}: the arrays do not have the ICT Face Model Light's layout "
                         f"({ {k: v.shape for k, v in data.items()} })")
    return data


def _triangles(polygons: np.ndarray) -> np.ndarray:
    """ICT's polygons ``(F, 4)`` (a triangle's 4th index -1) as triangles, each quad split in two."""
    quads = polygons[polygons[:, 3] >= 0]
    return np.concatenate([polygons[polygons[:, 3] < 0, :3], quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def ict_parts(data: dict[str, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The parts lego keeps, each as ``(vertex ids into ICT's model (N,), faces (F, 3) into those ids)``:
    the face plus head and neck, then the two eyeballs."""
    polygons = data["faces"].astype(np.int64)
    parts = []
    for lo, hi in ((0, ICT_HEAD_VERTICES), *ICT_EYEBALLS):
        corners = np.where(polygons < 0, lo, polygons)  # a triangle's -1 fourth index passes the test
        inside = polygons[((corners >= lo) & (corners < hi)).all(1)]
        parts.append((np.arange(lo, hi), np.where(inside < 0, -1, inside - lo)))
    return [(ids, _triangles(f)) for ids, f in parts]


def ict_surface(data: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The face plus head and neck: ``(verts (11248, 3) m, faces (F, 3))``, quads split into two triangles."""
    ids, faces = ict_parts(data)[0]
    return data["neutral"][ids].astype(np.float64) * _CM, faces


def _resample(shapes: np.ndarray, faces: np.ndarray, face_id: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """``(K, N, 3)`` shapes on the original vertices -> ``(K, P, 3)`` at the surface points ``(face_id, bary)``."""
    corners = faces[face_id]  # (P, 3)
    return np.einsum("kpjc,pj->kpc", shapes[:, corners], bary)


def ict_regions(template: np.ndarray, head_vertices: int) -> dict[str, np.ndarray]:
    """Named regions of the lego ICT head ``(P, 3)`` m (the head's ``head_vertices`` first, then the eyeballs).

    ``flame_regions``' geometric regions (ICT shares FLAME's frame convention and an adult's
    proportions), each eye's region holding its whole eyeball, plus ``scalp`` (the head above the
    forehead's top and behind the hairline) and ``neck`` (below the chin and behind the jaw).
    """
    regions = flame_regions(template[:head_vertices])
    tip = template[regions["nose"]].mean(0)
    eyeballs = np.arange(head_vertices, len(template))
    for key, sign in (("left_eye", 1.0), ("right_eye", -1.0)):
        own = eyeballs[sign * template[eyeballs, 0] > 0]
        regions[key] = np.union1d(regions[key], own)
    y, z = template[:head_vertices, 1], template[:head_vertices, 2]
    regions["scalp"] = np.flatnonzero((y > tip[1] + 0.07) & (z < tip[2] - 0.06))
    regions["neck"] = np.flatnonzero((y < tip[1] - 0.08) & (z < tip[2] - 0.06))
    return regions


def build_ict_head(source: str | PathLike, *, vertices: int = DEFAULT_VERTICES,
                   identity_modes: int = DEFAULT_IDENTITY_MODES) -> MorphableModel:
    """The ICT Face Model Light as a lego :class:`MorphableModel` (see the module's docstring).

    Args:
        source: ``ict_face_model_light.npz`` (``../shared/ict/`` in the course's workplace).
        vertices: the decimated head's vertex count (about; quadric decimation lands within 5 %).
        identity_modes: how many of the 100 identity modes to keep (1 to 100).

    Raises:
        ValueError: a bad file (see :func:`read_ict`), or ``vertices`` / ``identity_modes`` out of range.
    """
    if not 500 <= vertices <= ICT_HEAD_VERTICES:
        raise ValueError(f"vertices must be from 500 to {ICT_HEAD_VERTICES}, got {vertices}")
    data = read_ict(source)
    if not 1 <= identity_modes <= len(data["identity"]):
        raise ValueError(f"identity_modes must be from 1 to {len(data['identity'])}, got {identity_modes}")
    shapes = np.concatenate([data["neutral"][None], data["identity"][:identity_modes],
                             data["expression"]]).astype(np.float64) * _CM  # (1 + S + E, 26719, 3) metres
    pieces, faces, offset = [], [], 0
    for k, (ids, f) in enumerate(ict_parts(data)):
        v = shapes[0, ids]
        dv, df = decimate(v, f, vertex_count=vertices if k == 0 else EYEBALL_VERTICES)
        _, face_id, bary, _ = closest_point(v, f, dv)  # each part onto its own surface: no lid-to-eyeball snaps
        pieces.append(_resample(shapes[:, ids], f, face_id, bary))
        faces.append(df + offset)
        offset += len(dv)
    resampled = np.concatenate(pieces, 1)  # (1 + S + E, P, 3)
    template, dirs = resampled[0], resampled[1:].transpose(1, 2, 0)  # (P, 3), (P, 3, S + E)
    df = np.concatenate(faces)
    head = len(pieces[0][0])  # the head's vertices come first, the eyeballs after
    v = shapes[0, :ICT_HEAD_VERTICES]
    n = len(template)
    landmarks = {}
    for i, idx in enumerate(data["landmarks_multipie68"].astype(np.int64)):
        landmarks[f"multipie_{i:02d}"] = int(np.argmin(np.square(template[:head] - v[idx]).sum(1)))
    landmarks["nose_tip"] = landmarks["multipie_30"]  # the 68-point markup's nose tip: the styles' anchor
    names = {"identity": [f"identity{i:03d}" for i in range(identity_modes)],
             "expression": [str(x) for x in data["expression_names"]]}
    return MorphableModel(template.astype(np.float32), df, dirs.astype(np.float32), identity_modes,
                          np.zeros((n, 3, 0), np.float32), np.full((1, n), 1.0 / n, np.float32),
                          np.ones((n, 1), np.float32), np.array([[-1], [0]]), ict_regions(template, head), landmarks,
                          name="ict-face-model-light", component_names=names, expression_prior="blendshape")


def build_report(source: str | PathLike, model: MorphableModel, *, faces: int = 8, seed: int = 0) -> dict[str, Any]:
    """What the decimation loses, in mm: the original face-region vertices' distance to the decimated
    surface (RMS and max), for the neutral and for ``faces`` random faces (identity ~ N(0, 1), expression
    weights ~ U(0, 0.5) on five random expressions), with the sizes of the model."""
    data = read_ict(source)
    v, _ = ict_surface(data)
    rng = np.random.default_rng(seed)
    s, e = model.n_shape, model.n_expr
    out: dict[str, Any] = {"vertices": int(model.n_verts), "faces": int(len(model.faces)), "identity_modes": s,
                           "expressions": e, "source_vertices": ICT_HEAD_VERTICES}
    errors = []
    for k in range(faces + 1):
        beta = np.zeros(s) if k == 0 else rng.standard_normal(s)
        psi = np.zeros(e)
        if k:
            psi[rng.choice(e, 5, replace=False)] = rng.uniform(0, 0.5, 5)
        truth = v + np.einsum("snc,s->nc", data["identity"][:s, :ICT_HEAD_VERTICES] * _CM, beta) + np.einsum(
            "enc,e->nc", data["expression"][:, :ICT_HEAD_VERTICES] * _CM, psi)
        ours = model.v_template.double().numpy() + model.shapedirs.double().numpy() @ np.concatenate([beta, psi])
        _, _, _, dist = closest_point(ours, model.faces.numpy(), truth[:ICT_FACE_VERTICES])
        errors.append(dist * 1000)
    errors = np.stack(errors)
    out["neutral_face_rms_mm"] = round(float(np.sqrt(np.square(errors[0]).mean())), 4)
    out["neutral_face_max_mm"] = round(float(errors[0].max()), 4)
    out["random_faces_rms_mm"] = round(float(np.sqrt(np.square(errors[1:]).mean())), 4)
    out["random_faces_max_mm"] = round(float(errors[1:].max()), 4)
    return out
