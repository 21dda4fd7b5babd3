"""The 3D morphable model in FLAME's layout, with FLAME's linear blend skinning.

One class serves both the tiny synthetic head that this project generates and
ships (``data/synthetic/tiny_head.npz``) and a real, user-supplied FLAME
``generic_model.pkl`` (``MorphableModel.from_flame``).

Conventions (as FLAME): meters, y up, the face looks toward +z. ``shapedirs``
holds the identity columns first, then the expression columns; coefficients
are unit-normal (beta ~ N(0, I)), the scale lives in the basis. ``pose`` is
``(B, 3 * J)`` axis-angle, for FLAME J = 5: global, neck, jaw, left eye,
right eye.
"""

from __future__ import annotations

import json
import zipfile
from os import PathLike
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import Tensor, nn

# write_npz_deterministic lives with the other writers in lego.checkpoints; imported here for
# save() and so that `from lego.morphable import write_npz_deterministic` keeps working.
from lego.checkpoints import write_npz_deterministic
from lego.flame_layout import flame_arrays
from lego.flame_pickle import read_flame_pickle
from lego.utils import atomic_path

__all__ = ["FLAME_JOINTS", "STAGE_REGIONS", "REQUIRED_REGIONS", "batch_rodrigues", "MorphableModel", "flame_regions",
           "MAX_COEFFICIENT", "MAX_JAW_RADIANS", "EXPRESSION_PRIORS", "BLENDSHAPE_ACTIVE", "check_coefficients"]

#: The largest identity or expression coefficient lego takes, in the model's standard deviations
#: (its coefficients are drawn N(0, 1)): beyond it a face is no longer one the model describes.
MAX_COEFFICIENT = 5.0
#: The largest jaw opening lego takes, radians (about 57 degrees).
MAX_JAW_RADIANS = 1.0
#: How a model's expression coefficients are distributed (``MorphableModel.expression_prior``).
EXPRESSION_PRIORS = ("normal", "blendshape")
#: Under the ``"blendshape"`` prior, the chance that a sampled face uses each shape.
BLENDSHAPE_ACTIVE = 0.2

#: Joint order of FLAME's kinematic tree.
FLAME_JOINTS = ("global", "neck", "jaw", "left_eye", "right_eye")

#: What each stage needs from a model, in one place: a model must name these
#: regions (vertex index lists), and is checked for them when it is built.
#: ``flame_regions`` derives all of them for a real FLAME, which ships none.
STAGE_REGIONS: dict[str, tuple[str, ...]] = {
    "the rig's medium views and close-ups (lego.render.HierarchicalRig)": ("face", "left_eye", "right_eye", "nose",
                                                                          "mouth"),
    "landmarks for styles and random warps (lego.styles)": ("chin", "forehead"),
}

#: Every region some stage needs (the union of ``STAGE_REGIONS``).
REQUIRED_REGIONS = tuple(dict.fromkeys(r for names in STAGE_REGIONS.values() for r in names))

_FORMAT = "lego-morphable-v1"


def check_coefficients(values: Tensor | np.ndarray | float, what: str, limit: float = MAX_COEFFICIENT) -> None:
    """Refuse non-finite ``values`` or any beyond ``limit`` in absolute value, naming ``what`` and the range."""
    v = torch.as_tensor(np.asarray(values, dtype=np.float64))
    if not torch.isfinite(v).all():
        raise ValueError(f"{what} must be finite numbers")
    if v.numel() and float(v.abs().max()) > limit:
        raise ValueError(f"{what} must lie within +-{limit:g} (the model's standard deviations for coefficients, "
                         f"radians for the jaw), got {float(v.abs().max()):.4g}")


def batch_rodrigues(axis_angle: Tensor) -> Tensor:
    """Rotation matrices from axis-angle vectors.

    Args:
        axis_angle: ``(..., 3)`` radians times unit axis.
    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    # The +1e-8 keeps the gradient finite at the zero rotation (FLAME does the same).
    angle = torch.linalg.norm(axis_angle + 1e-8, dim=-1, keepdim=True)
    axis = axis_angle / angle
    cos = torch.cos(angle)[..., None]
    sin = torch.sin(angle)[..., None]
    x, y, z = axis.unbind(-1)
    zeros = torch.zeros_like(x)
    skew = torch.stack([zeros, -z, y, z, zeros, -x, -y, x, zeros], dim=-1)
    skew = skew.reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + sin * skew + (1 - cos) * (skew @ skew)


class MorphableModel(nn.Module):
    """A FLAME-layout linear face model with linear blend skinning.

    Args:
        v_template: ``(N, 3)`` template vertices, meters.
        faces: ``(F, 3)`` triangle vertex indices.
        shapedirs: ``(N, 3, S + E)`` blend shapes, identity columns first.
        n_shape: S, the number of identity columns.
        posedirs: ``(N, 3, 9 * (J - 1))`` pose-corrective blend shapes.
        J_regressor: ``(J, N)`` joint regressor (dense).
        weights: ``(N, J)`` skinning weights, rows summing to 1.
        kintree_table: ``(2, J)``; row 0 the parent of each joint (-1 for the root).
        regions: name -> vertex indices; must include ``REQUIRED_REGIONS``.
        landmarks: name -> a single vertex index (defaults to each region's
            vertex closest to the region's centroid, and ``nose_tip`` to the
            nose region's most forward, +z, vertex).
        name: a label stored with the model.
        component_names: optional ``{"identity": [...], "expression": [...]}``
            labels of the basis columns (the synthetic head names its own).
        expression_prior: how :meth:`sample_coefficients` draws expressions (``EXPRESSION_PRIORS``):
            ``"normal"``, zero-mean normals in the model's standard deviations (FLAME's PCA, the
            tiny head); ``"blendshape"``, blend weights in [0, 1] (ICT's ARKit shapes).
    """

    def __init__(
        self,
        v_template: np.ndarray | Tensor,
        faces: np.ndarray | Tensor,
        shapedirs: np.ndarray | Tensor,
        n_shape: int,
        posedirs: np.ndarray | Tensor,
        J_regressor: np.ndarray | Tensor,
        weights: np.ndarray | Tensor,
        kintree_table: np.ndarray | Tensor,
        regions: Mapping[str, np.ndarray | Tensor],
        landmarks: Mapping[str, int] | None = None,
        name: str = "model",
        component_names: Mapping[str, list[str]] | None = None,
        expression_prior: str = "normal",
    ) -> None:
        super().__init__()
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        i64 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.int64))  # noqa: E731
        v_template, shapedirs, posedirs = f32(v_template), f32(shapedirs), f32(posedirs)
        J_regressor, weights = f32(J_regressor), f32(weights)
        faces, kintree_table = i64(faces), i64(kintree_table)
        self._validate(v_template, faces, shapedirs, n_shape, posedirs, J_regressor, weights, kintree_table)
        self.register_buffer("v_template", v_template)
        self.register_buffer("faces", faces)
        self.register_buffer("shapedirs", shapedirs)
        self.register_buffer("posedirs", posedirs)
        self.register_buffer("J_regressor", J_regressor)
        self.register_buffer("weights", weights)
        self.register_buffer("kintree_table", kintree_table)
        self.n_shape = int(n_shape)
        self.n_expr = int(shapedirs.shape[2] - n_shape)
        if expression_prior not in EXPRESSION_PRIORS:
            raise ValueError(f"expression_prior must be one of {EXPRESSION_PRIORS}, got {expression_prior!r}")
        self.expression_prior = expression_prior
        self.name = name
        self.component_names = {k: list(v) for k, v in (component_names or {}).items()}
        self.regions: dict[str, Tensor] = {}
        n = v_template.shape[0]
        for key, idx in regions.items():
            idx = i64(idx).reshape(-1)
            if idx.numel() == 0 or idx.min() < 0 or idx.max() >= n:
                raise ValueError(f"region {key!r} is empty or has vertex indices outside [0, {n})")
            self.regions[key] = idx
        missing = [r for r in REQUIRED_REGIONS if r not in self.regions]
        if missing:
            needs = [stage for stage, names in STAGE_REGIONS.items() if set(names) & set(missing)]
            raise ValueError(f"model regions miss {missing} (has: {sorted(self.regions)}), needed by "
                             f"{'; '.join(needs)}; pass regions= with vertex indices for them")
        self.landmarks: dict[str, int] = {}
        for key, idx in self.regions.items():
            pts = v_template[idx]
            centre = pts.mean(0)
            self.landmarks[key] = int(idx[torch.argmin(((pts - centre) ** 2).sum(-1))])
        # lego.styles.Anchors needs the tip too: by default the most forward (+z) vertex of the nose.
        nose = self.regions["nose"]
        self.landmarks["nose_tip"] = int(nose[torch.argmax(v_template[nose, 2])])
        for key, idx in (landmarks or {}).items():
            if not 0 <= int(idx) < n:
                raise ValueError(f"landmark {key!r} = {idx} is outside [0, {n})")
            self.landmarks[key] = int(idx)

    @staticmethod
    def _validate(v, f, sd, n_shape, pd, jr, w, kt) -> None:
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
            raise ValueError(f"v_template must be (N, 3) with N > 0, got {tuple(v.shape)}")
        n = v.shape[0]
        if not torch.isfinite(v).all():
            raise ValueError("v_template has NaN or infinite coordinates")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise ValueError(f"faces must be (F, 3) with F > 0, got {tuple(f.shape)}")
        if f.min() < 0 or f.max() >= n:
            raise ValueError(f"faces index vertices outside [0, {n}): range [{int(f.min())}, {int(f.max())}]")
        if sd.ndim != 3 or sd.shape[:2] != (n, 3):
            raise ValueError(f"shapedirs must be ({n}, 3, S+E), got {tuple(sd.shape)}")
        if not 0 <= n_shape <= sd.shape[2]:
            raise ValueError(f"n_shape={n_shape} outside [0, {sd.shape[2]}]")
        if kt.ndim != 2 or kt.shape[0] != 2:
            raise ValueError(f"kintree_table must be (2, J), got {tuple(kt.shape)}")
        j = kt.shape[1]
        parents = kt[0]
        if parents[0] != -1 or any(not 0 <= int(parents[i]) < i for i in range(1, j)):
            raise ValueError(f"kintree_table parents must be -1 for the root and precede each joint, got {parents.tolist()}")
        if pd.ndim != 3 or pd.shape != (n, 3, 9 * (j - 1)):
            raise ValueError(f"posedirs must be ({n}, 3, {9 * (j - 1)}), got {tuple(pd.shape)}")
        if jr.shape != (j, n):
            raise ValueError(f"J_regressor must be ({j}, {n}), got {tuple(jr.shape)}")
        if w.shape != (n, j):
            raise ValueError(f"weights must be ({n}, {j}), got {tuple(w.shape)}")
        for label, arr in (("shapedirs", sd), ("posedirs", pd), ("J_regressor", jr), ("weights", w)):
            if not torch.isfinite(arr).all():
                raise ValueError(f"{label} has NaN or infinite entries")

    # -- sizes and views ---------------------------------------------------------------
    @property
    def f(self) -> Tensor:
        """FLAME's name for ``faces``."""
        return self.faces

    @property
    def expression_names(self) -> tuple[str, ...]:
        """The expression components' names (ARKit's for ICT; ``psi0, psi1, ...`` when the model names none)."""
        names = self.component_names.get("expression")
        return tuple(names) if names else tuple(f"psi{i}" for i in range(self.n_expr))

    @property
    def n_verts(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.kintree_table.shape[1])

    @property
    def parents(self) -> list[int]:
        return [int(p) for p in self.kintree_table[0]]

    @property
    def identity_dirs(self) -> Tensor:
        """``(N, 3, S)`` identity blend shapes."""
        return self.shapedirs[:, :, : self.n_shape]

    @property
    def expression_dirs(self) -> Tensor:
        """``(N, 3, E)`` expression blend shapes."""
        return self.shapedirs[:, :, self.n_shape :]

    def extra_repr(self) -> str:
        return (f"name={self.name!r}, verts={self.n_verts}, faces={self.faces.shape[0]}, "
                f"shape={self.n_shape}, expression={self.n_expr}, joints={self.n_joints}")

    # -- evaluation -------------------------------------------------------------------
    def _coefficients(self, shape: Tensor | None, expression: Tensor | None, pose: Tensor | None) -> tuple[Tensor, Tensor]:
        given = [t for t in (shape, expression, pose) if t is not None]
        batch = given[0].shape[0] if given else 1
        dev, dt = self.v_template.device, self.v_template.dtype

        def block(t: Tensor | None, width: int, label: str) -> Tensor:
            if t is None:
                return torch.zeros(batch, width, device=dev, dtype=dt)
            if t.ndim != 2 or t.shape[0] != batch:
                raise ValueError(f"{label} must be (B, <= {width}) with B = {batch}, got {tuple(t.shape)}")
            if t.shape[1] > width:
                raise ValueError(f"{label} has {t.shape[1]} columns; this model has {width}")
            if not torch.isfinite(t).all():
                raise ValueError(f"{label} has NaN or infinite values")
            t = t.to(device=dev, dtype=dt)
            # Fewer columns than the model has means "the rest are zero", as FLAME users expect.
            return torch.nn.functional.pad(t, (0, width - t.shape[1]))

        coeffs = torch.cat([block(shape, self.n_shape, "shape"), block(expression, self.n_expr, "expression")], 1)
        pose = block(pose, 3 * self.n_joints, "pose")
        return coeffs, pose

    def blend_shapes(self, shape: Tensor | None = None, expression: Tensor | None = None) -> Tensor:
        """``v_template + shapedirs @ [beta; psi]`` without skinning: ``(B, N, 3)``."""
        coeffs, _ = self._coefficients(shape, expression, None)
        return self.v_template + torch.einsum("bl,nkl->bnk", coeffs, self.shapedirs)

    def forward(
        self,
        shape: Tensor | None = None,
        expression: Tensor | None = None,
        pose: Tensor | None = None,
        return_joints: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """FLAME(beta, psi, theta): vertices ``(B, N, 3)`` in meters.

        Args:
            shape: ``(B, <=S)`` identity coefficients beta.
            expression: ``(B, <=E)`` expression coefficients psi.
            pose: ``(B, 3J)`` axis-angle per joint (radians), optional.
            return_joints: also return the posed joints ``(B, J, 3)``.
        """
        coeffs, pose = self._coefficients(shape, expression, pose)
        v_shaped = self.v_template + torch.einsum("bl,nkl->bnk", coeffs, self.shapedirs)
        return self.pose_vertices(v_shaped, pose, return_joints=return_joints)

    def pose_vertices(self, v_shaped: Tensor, pose: Tensor,
                      return_joints: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Linear blend skinning of template-topology vertices: ``(B, N, 3)`` rest shape -> posed.

        The second half of :meth:`forward`, for any vertices in the template's
        topology (a stylized face from D_T): joints regressed from them, pose
        correctives, then skinning. ``pose`` ``(B, 3J)`` axis-angle, radians.
        """
        batch = v_shaped.shape[0]
        if pose.shape != (batch, 3 * self.n_joints) or v_shaped.shape[1:] != self.v_template.shape:
            raise ValueError(f"pose_vertices: expected vertices (B, {self.n_verts}, 3) and pose (B, "
                             f"{3 * self.n_joints}), got {tuple(v_shaped.shape)} and {tuple(pose.shape)}")
        joints = torch.einsum("jn,bnk->bjk", self.J_regressor, v_shaped)
        rot = batch_rodrigues(pose.reshape(batch, self.n_joints, 3))
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        pose_feature = (rot[:, 1:] - eye).reshape(batch, -1)
        v_posed = v_shaped + torch.einsum("bp,nkp->bnk", pose_feature, self.posedirs)

        # Forward kinematics along the tree; J is tiny (5 for FLAME), so a loop is fine.
        parents = self.parents
        rel = joints.clone()
        rel[:, 1:] = joints[:, 1:] - joints[:, parents[1:]]
        local = torch.zeros(batch, self.n_joints, 4, 4, dtype=rot.dtype, device=rot.device)
        local[:, :, :3, :3] = rot
        local[:, :, :3, 3] = rel
        local[:, :, 3, 3] = 1.0
        chain = [local[:, 0]]
        for j in range(1, self.n_joints):
            chain.append(chain[parents[j]] @ local[:, j])
        world = torch.stack(chain, 1)
        posed_joints = world[:, :, :3, 3]
        # Remove the rest-pose joint location so each transform acts on rest-pose vertices.
        offset = torch.einsum("bjxy,bjy->bjx", world[:, :, :3, :3], joints)
        skin = world.clone()
        skin[:, :, :3, 3] = world[:, :, :3, 3] - offset
        blended = torch.einsum("nj,bjxy->bnxy", self.weights, skin)
        verts = torch.einsum("bnxy,bny->bnx", blended[..., :3, :3], v_posed) + blended[..., :3, 3]
        return (verts, posed_joints) if return_joints else verts

    def sample_coefficients(
        self, batch: int, *, shape_std: float = 1.0, expression_std: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Random ``(beta (B,S), psi (B,E))``: identities from zero-mean normals (``shape_std``), expressions
        by the model's ``expression_prior``: normals (``expression_std``), or for blend weights each shape
        active with probability ``BLENDSHAPE_ACTIVE`` at a weight ~ U(0, ``expression_std``), clipped to 1
        (``expression_std=0``: neutral faces either way)."""
        beta = torch.randn(batch, self.n_shape, generator=generator) * shape_std
        if self.expression_prior == "normal":
            psi = torch.randn(batch, self.n_expr, generator=generator) * expression_std
        else:
            weight = torch.rand(batch, self.n_expr, generator=generator) * expression_std
            active = torch.rand(batch, self.n_expr, generator=generator) < BLENDSHAPE_ACTIVE
            psi = weight.clamp(max=1.0) * active
        return beta.to(self.v_template.device), psi.to(self.v_template.device)

    def region_centre(self, name: str, verts: Tensor | None = None) -> Tensor:
        """Centroid of a named region on ``verts`` (``(B,N,3)`` or ``(N,3)``), default the template."""
        if name not in self.regions:
            raise ValueError(f"unknown region {name!r}; known: {sorted(self.regions)}")
        verts = self.v_template if verts is None else verts
        return verts[..., self.regions[name], :].mean(-2)

    # -- IO ----------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every array of the model plus a JSON metadata entry, as numpy."""
        arrays = {k: getattr(self, k).detach().cpu().numpy() for k in
                  ("v_template", "faces", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")}
        for key, idx in self.regions.items():
            arrays[f"region__{key}"] = idx.cpu().numpy()
        meta = {"format": _FORMAT, "name": self.name, "n_shape": self.n_shape, "landmarks": self.landmarks,
                "component_names": self.component_names}
        if self.expression_prior != "normal":  # written only when set: older files read as "normal"
            meta["expression_prior"] = self.expression_prior
        arrays["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
        return arrays

    def save(self, path: str | PathLike) -> Path:
        """Write the project's ``.npz`` format atomically and byte-reproducibly."""
        path = Path(path)
        with atomic_path(path) as tmp:
            write_npz_deterministic(tmp, self.to_arrays())
        return path

    @classmethod
    def load(cls, path: str | PathLike) -> "MorphableModel":
        """Read a model written by :meth:`save`."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            raise ValueError(f"{path} is not a lego morphable-model .npz: {exc}") from exc
        if "meta" not in arrays:
            raise ValueError(f"{path} is not a lego morphable-model .npz: no 'meta' entry")
        meta = json.loads(arrays.pop("meta").tobytes().decode())
        if meta.get("format") != _FORMAT:
            raise ValueError(f"{path}: unknown format {meta.get('format')!r}, expected {_FORMAT!r}")
        regions = {k[len("region__"):]: v for k, v in arrays.items() if k.startswith("region__")}
        return cls(arrays["v_template"], arrays["faces"], arrays["shapedirs"], meta["n_shape"],
                   arrays["posedirs"], arrays["J_regressor"], arrays["weights"], arrays["kintree_table"],
                   regions, meta.get("landmarks"), meta.get("name", "model"), meta.get("component_names"),
                   meta.get("expression_prior", "normal"))

    @classmethod
    def from_flame(cls, path: str | PathLike, n_shape: int = 300, n_expr: int = 100,
                   regions: Mapping[str, np.ndarray] | None = None) -> "MorphableModel":
        """Load a real FLAME ``generic_model.pkl`` (2020 or 2023) without chumpy.

        The pickle is read through a restricted unpickler (``lego.flame_pickle``)
        that refuses every class but numpy arrays, scipy sparse matrices and
        chumpy's array holders, so a malicious file cannot run code.

        Args:
            path: the licensed FLAME pickle (never shipped with this project).
            n_shape, n_expr: how many identity / expression columns to keep.
            regions: optional name -> vertex indices; by default they are found
                geometrically around the nose tip (see ``flame_regions``).
        """
        arrays = flame_arrays(read_flame_pickle(path), n_shape=n_shape, n_expr=n_expr)
        if regions is None:
            regions = flame_regions(arrays["v_template"])
        return cls(arrays["v_template"], arrays["faces"], arrays["shapedirs"], n_shape,
                   arrays["posedirs"], arrays["J_regressor"], arrays["weights"], arrays["kintree_table"],
                   regions, name=f"FLAME:{Path(path).name}")


def flame_regions(v_template: np.ndarray) -> dict[str, np.ndarray]:
    """Approximate named regions of a FLAME-like template, found geometrically.

    FLAME's pickle carries no landmarks, so the regions are balls around points
    placed relative to the nose tip (the most forward vertex near the midline)
    with an adult's typical proportions, in meters. The ears are the points of the
    head farthest out to each side, at about the nose's height and behind the face.
    Pass ``regions=`` to ``from_flame`` to use exact index lists instead.
    """
    v = np.asarray(v_template, dtype=np.float64)
    width = v[:, 0].max() - v[:, 0].min()
    midline = np.abs(v[:, 0]) < 0.05 * width
    tip = v[midline][np.argmax(v[midline, 2])]
    offsets = {
        # the face the medium views frame: forehead to chin, cheek to cheek, in front of the ears
        "face": ((0.0, 0.005, -0.045), 0.095),
        "left_eye": ((0.032, 0.036, -0.032), 0.016), "right_eye": ((-0.032, 0.036, -0.032), 0.016),
        "nose": ((0.0, 0.012, -0.012), 0.018), "mouth": ((0.0, -0.035, -0.014), 0.022),
        "chin": ((0.0, -0.072, -0.022), 0.016), "forehead": ((0.0, 0.085, -0.035), 0.025),
    }
    regions = {}
    for key, (off, radius) in offsets.items():
        dist = np.linalg.norm(v - (tip + np.asarray(off)), axis=1)
        idx = np.flatnonzero(dist < radius)
        regions[key] = idx if idx.size else np.array([int(np.argmin(dist))])
    band = (np.abs(v[:, 1] - tip[1] - 0.01) < 0.04) & (v[:, 2] < tip[2] - 0.06)
    candidates = np.flatnonzero(band) if band.any() else np.arange(len(v))
    for key, sign in (("left_ear", 1.0), ("right_ear", -1.0)):
        ear = v[candidates[np.argmax(sign * v[candidates, 0])]]
        regions[key] = np.flatnonzero(np.linalg.norm(v - ear, axis=1) < 0.02)
    return regions
