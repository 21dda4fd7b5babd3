"""MAGE on disk: save and load (the shipped one: ``lego.assets.load_mage``).

A MAGE file is a lego checkpoint (``lego.checkpoints.save_module``) of kind
``"MAGE"``: its :class:`~lego.mage.model.MAGEConfig`, its latent sizes and the
id of the D_S whose latent it predicts. Like a D_T, a MAGE is bound to that
D_S: its outputs mean nothing to another one, so :func:`load_mage` refuses the
pair. The stored tensors are checked against the shapes the config implies
(a network built on the ``meta`` device, which allocates nothing) and a size
bound before the encoder is built.
"""

from __future__ import annotations

import math
from os import PathLike
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lego.checkpoints import (
    check_state,
    load_state,
    read_checkpoint,
    read_module,
    save_module,
    weights_id,
)
from lego.mage.model import MAGE, MAGEConfig

__all__ = ["MAGE_KIND", "MAX_MAGE_PARAMETERS", "save_mage", "load_mage", "read_mage"]

MAGE_KIND = "MAGE"
#: The paper preset has a few million parameters; the bound only stops a forged config.
MAX_MAGE_PARAMETERS = 200_000_000


def save_mage(path: str | PathLike, mage: MAGE, ds: nn.Module, *, extra: dict[str, Any] | None = None) -> Path:
    """Write ``mage`` with its config and the id of ``ds`` (the D_S it encodes for), atomically."""
    if mage.z_shape != ds.cfg.z_shape or mage.z_expr != ds.cfg.z_expr:
        raise ValueError(f"save_mage: the MAGE outputs z_s {mage.z_shape} + z_e {mage.z_expr}, the D_S "
                         f"{ds.cfg.z_shape} + {ds.cfg.z_expr}: not the D_S it was trained for")
    config = {"mage": mage.config.to_dict(), "z_shape": mage.z_shape, "z_expr": mage.z_expr,
              "n_template": int(mage.template_verts.shape[0]) if mage.config.template_offset else 0,
              "n_template_faces": int(mage.template_faces.shape[0]) if mage.config.template_offset else 0}
    return save_module(path, mage, kind=MAGE_KIND, config=config, extra=extra,
                       fields={"source_id": weights_id(ds)})


def read_mage(path: str | PathLike) -> dict[str, Any]:
    """The MAGE file's dict (``weights_only=True``), its common entries checked."""
    return read_module(path, kind=MAGE_KIND, what="a MAGE file", fields={"source_id": (str,)})


def _build(path: str | PathLike, stored: Any, device: str | torch.device = "cpu") -> MAGE:
    try:
        config = MAGEConfig.from_dict(dict(stored["mage"]))
        z_shape, z_expr, n_template = (int(stored[k]) for k in ("z_shape", "z_expr", "n_template"))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: the stored MAGE config is not valid ({exc})") from exc
    if min(z_shape, z_expr) < 1 or n_template < (3 if config.template_offset else 0) or n_template > 10_000_000:
        raise ValueError(f"{path}: the stored latent sizes ({z_shape}, {z_expr}) or template size "
                         f"({n_template}) are not valid")
    # Placeholders of the right shapes; load_state fills in the stored values.
    tv = torch.zeros(n_template, 3, device=device) if config.template_offset else None
    n_faces = int(stored.get("n_template_faces", 0))
    tf = torch.zeros(n_faces, 3, device=device) if config.template_offset else None
    anchors = torch.zeros(n_template, config.anchor_channels, device=device) if config.template_offset else None
    return MAGE(config, z_shape, z_expr, torch.zeros(3, device=device), 1.0, tv, tf, anchors)


def load_mage(path: str | PathLike, *, ds: nn.Module | None = None, ds_file: str | PathLike | None = None,
              device: str | torch.device | None = None) -> MAGE:
    """A saved MAGE, in eval mode (the shipped one: ``lego.assets.load_mage``).

    Args:
        path: a file written by :func:`save_mage` (``lego train-mage``).
        ds: the D_S it must belong to (its id is checked).
        ds_file: without ``ds``, a D_S file whose stored id is the reference (read, not loaded).
        device: where to put it (default CPU).

    Raises:
        FileNotFoundError: no such file (says how to make one).
        ValueError: not a MAGE file, an invalid or oversized config, weights that
            do not fit it or fail their id, or a MAGE of another D_S.
    """
    path = Path(path)
    if (ds is None) == (ds_file is None):
        raise ValueError("load_mage: give the D_S the MAGE belongs to, as ds= or ds_file=")
    if not path.is_file():
        raise FileNotFoundError(f"MAGE weights not found at {path}; train them with `lego train-mage` "
                                "(a few CPU minutes)")
    payload = read_mage(path)
    if payload["base_id"] is not None:
        raise ValueError(f"{path}: a MAGE file stores all its weights, but this one is stored as a difference "
                         "from another network (file edited?)")
    if ds is not None:
        source, what = weights_id(ds), "the given D_S"
    else:
        source, what = read_checkpoint(ds_file)["id"], f"the D_S of {Path(ds_file).name}"
    if payload["source_id"] != source:
        raise ValueError(f"{path} encodes for the D_S with id {payload['source_id']!r}, not {what} "
                         f"(id {source!r}); train a MAGE for it with `lego train-mage --ds ...`")
    with torch.device("meta"):  # shapes only: nothing is allocated for a forged config
        shapes = {k: tuple(v.shape) for k, v in _build(path, payload["net_config"], "meta").state_dict().items()}
    if sum(math.prod(s) for s in shapes.values()) > MAX_MAGE_PARAMETERS:
        raise ValueError(f"{path}: the stored config describes more than {MAX_MAGE_PARAMETERS:,} parameters; refused")
    check_state(path, payload["state_dict"], shapes)
    mage = _build(path, payload["net_config"])
    load_state(path, mage, payload)
    mage.extra = dict(payload["extra"])
    return mage.to(device or "cpu").eval()
