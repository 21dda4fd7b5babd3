"""Checkpoints: weights with their config, frame and identity; atomic, weights-only.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts, so
``torch.load(weights_only=True)`` reads it and a file cannot run code. Each
network gets a stable id: a hash of its weights. A fine-tuned D_T records the
id of the D_S it came from, and loading it against another D_S is an error.
A checkpoint saved with a ``base`` network stores only the tensors that differ
from it (a D_T that trained a few biases is kilobytes, not megabytes) and
needs that base, checked by id, to load.
"""

from __future__ import annotations

import hashlib
from os import PathLike
from pathlib import Path
from typing import Any

import torch

from lego.nets import NetConfig, SurfaceDeformationNetwork
from lego.utils import atomic_path, read_format_file

FORMAT = "lego-checkpoint-v1"


def weights_id(module: torch.nn.Module) -> str:
    """A stable 16-hex-digit id of a module's weights (same weights, same id)."""
    h = hashlib.sha256()
    for key, value in sorted(module.state_dict().items()):
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def save_checkpoint(path: str | PathLike, net: SurfaceDeformationNetwork, *, kind: str = "D_S",
                    extra: dict[str, Any] | None = None, base: SurfaceDeformationNetwork | None = None) -> Path:
    """Write ``net`` with its config, frame and id (plus ``extra``) atomically.

    Returns the path. ``extra`` may hold training state (optimizer state dict,
    step, history, the training config) as long as it is weights-only loadable.
    ``base``: store only the tensors of ``net`` that differ from ``base`` (same
    config); loading then needs ``base`` again.
    """
    state = net.state_dict()
    base_id = None
    if base is not None:
        if base.cfg != net.cfg:
            raise ValueError("a delta checkpoint needs a base network of the same config")
        ref = base.state_dict()
        state = {k: v for k, v in state.items() if not torch.equal(v.cpu(), ref[k].cpu())}
        base_id = weights_id(base)
    payload = {
        "format": FORMAT, "kind": kind, "id": weights_id(net), "net_config": net.cfg.to_dict(),
        "frame": net.frame, "state_dict": state, "base_id": base_id, "extra": dict(extra or {}),
    }
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def read_checkpoint(path: str | PathLike) -> dict[str, Any]:
    """The raw checkpoint dict (``weights_only=True``); clear errors for foreign files."""
    return read_format_file(path, FORMAT, "a lego checkpoint")


def load_network(path: str | PathLike, *, expect_config: NetConfig | None = None,
                 expect_source_id: str | None = None,
                 base: SurfaceDeformationNetwork | None = None) -> tuple[SurfaceDeformationNetwork, dict[str, Any]]:
    """Rebuild the network of a checkpoint; return it with the checkpoint dict.

    Args:
        expect_config: if given, the stored config must equal it (ValueError otherwise,
            naming the fields that differ).
        expect_source_id: for a D_T, the id of the D_S it must have come from.
        base: the network a delta checkpoint was saved against (checked by id).
    """
    payload = read_checkpoint(path)
    cfg = NetConfig.from_dict(payload["net_config"])
    if expect_config is not None and cfg != expect_config:
        a, b = cfg.to_dict(), expect_config.to_dict()
        diff = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
        raise ValueError(f"{path}: network config differs from the expected one (stored, expected): {diff}")
    if expect_source_id is not None:
        source = payload["extra"].get("source_id")
        if source != expect_source_id:
            raise ValueError(f"{path} was fine-tuned from D_S {source!r}, not from this D_S {expect_source_id!r}")
    frame = payload["frame"]
    net = SurfaceDeformationNetwork(cfg, torch.tensor(frame["centre"]), frame["scale"])
    state = payload["state_dict"]
    base_id = payload.get("base_id")
    if base_id is not None:
        if base is None or weights_id(base) != base_id:
            raise ValueError(f"{path} stores only what differs from network {base_id!r}; "
                             "pass that network as base= to load it")
        state = {**{k: v.cpu() for k, v in base.state_dict().items()}, **state}
    net.load_state_dict(state)
    if weights_id(net) != payload["id"]:
        raise ValueError(f"{path}: weights do not match the stored id (file corrupted?)")
    return net, payload
