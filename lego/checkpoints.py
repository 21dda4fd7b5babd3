"""Checkpoints: weights with their config, frame and identity; atomic, weights-only.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts, so
``torch.load(weights_only=True)`` reads it and a file cannot run code. Each
network gets a stable id: a hash of its weights. A fine-tuned D_T records the
id of the D_S it came from, and loading it against another D_S is an error.
A checkpoint saved with a ``base`` network stores only the tensors that differ
from it (a D_T that trained a few biases is kilobytes, not megabytes) and
needs that base, checked by id, to load.

Loading trusts nothing in the file: its fields are checked for presence and
type, and its ``net_config`` is checked against the stored tensors' shapes
(computed from the config, allocating nothing) and a size bound before the
network is built, so a small edited file cannot make lego allocate gigabytes.
"""

from __future__ import annotations

import hashlib
import math
import numbers
from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any

import torch

from lego.nets import NetConfig, SurfaceDeformationNetwork, _siren_shapes
from lego.utils import atomic_path, read_format_file

FORMAT = "lego-checkpoint-v1"

#: The most parameters a checkpoint's network may have. The paper preset has about 35 M;
#: the bound only stops a forged config from allocating memory the weights never needed.
MAX_PARAMETERS = 500_000_000

# Top-level entries every checkpoint has (save_checkpoint writes them all), with their types.
_REQUIRED = {"kind": (str,), "id": (str,), "net_config": (Mapping,), "frame": (Mapping,),
             "state_dict": (Mapping,)}
# Entries with a default when absent.
_OPTIONAL = {"base_id": ((str, type(None)), lambda: None), "extra": ((Mapping,), dict)}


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
    """The checkpoint dict (``weights_only=True``), its fields checked.

    Checks that every entry is present with the right type, that ``net_config``
    is a valid ``NetConfig`` and that ``frame`` is a valid frame; fills in
    ``base_id`` (None) and ``extra`` ({}) when absent. The tensors are checked
    by ``load_network``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file and the field, for anything else.
    """
    payload = read_format_file(path, FORMAT, "a lego checkpoint")
    for name, types in _REQUIRED.items():
        if name not in payload:
            raise ValueError(f"{path}: the checkpoint has no {name!r} entry (file truncated, edited, "
                             "or not written by lego)")
        if not isinstance(payload[name], types):
            raise ValueError(f"{path}: checkpoint entry {name!r} should be {_type_names(types)}, "
                             f"got {type(payload[name]).__name__}")
    for name, (types, default) in _OPTIONAL.items():
        payload.setdefault(name, default())
        if not isinstance(payload[name], types):
            raise ValueError(f"{path}: checkpoint entry {name!r} should be {_type_names(types)}, "
                             f"got {type(payload[name]).__name__}")
    _stored_config(path, payload)
    _stored_frame(path, payload)
    return payload


def load_network(path: str | PathLike, *, expect_config: NetConfig | None = None,
                 expect_source_id: str | None = None,
                 base: SurfaceDeformationNetwork | None = None) -> tuple[SurfaceDeformationNetwork, dict[str, Any]]:
    """Rebuild the network of a checkpoint; return it with the checkpoint dict.

    Nothing is allocated until the stored config is known to match the stored
    tensors and to be of a sane size (``MAX_PARAMETERS``).

    Args:
        expect_config: if given, the stored config must equal it (ValueError otherwise,
            naming the fields that differ).
        expect_source_id: for a D_T, the id of the D_S it must have come from.
        base: the network a delta checkpoint was saved against (checked by id).
    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not a valid lego checkpoint (naming the field or tensor),
            or does not meet the expectations above.
    """
    payload = read_checkpoint(path)
    cfg = _stored_config(path, payload)
    centre, scale = _stored_frame(path, payload)
    if expect_config is not None and cfg != expect_config:
        a, b = cfg.to_dict(), expect_config.to_dict()
        diff = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
        raise ValueError(f"{path}: network config differs from the expected one (stored, expected): {diff}")
    if expect_source_id is not None:
        source = payload["extra"].get("source_id")
        if source != expect_source_id:
            hint = _shipped_ds_hint(source) if isinstance(source, str) else ""
            raise ValueError(f"{path} was fine-tuned from the D_S with id {source!r}{hint}, not from the given "
                             f"D_S {expect_source_id!r}: load it with the D_S it came from")
    state = dict(payload["state_dict"])
    base_id = payload["base_id"]
    if base_id is not None:
        _check_base(path, payload, cfg, base)
        assert base is not None  # _check_base refuses a missing base
    _check_tensors(path, cfg, state, delta=base_id is not None)
    if base_id is not None:
        state = {**{k: v.cpu() for k, v in base.state_dict().items()}, **state}
    net = SurfaceDeformationNetwork(cfg, torch.tensor(centre), scale)
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:  # not expected after _check_tensors; kept so a user never sees a traceback
        raise ValueError(f"{path}: the stored weights do not fit the network: {exc}") from exc
    if weights_id(net) != payload["id"]:
        raise ValueError(f"{path}: weights do not match the stored id (file corrupted?)")
    return net, payload


# -- checks ---------------------------------------------------------------------------------------


def _type_names(types: tuple[type, ...]) -> str:
    names = {Mapping: "a dict", str: "a string", type(None): "None"}
    return " or ".join(names.get(t, t.__name__) for t in types)


def _stored_config(path: str | PathLike, payload: dict[str, Any]) -> NetConfig:
    """The checkpoint's ``NetConfig``; ``ValueError`` naming the file and the field."""
    d = payload["net_config"]
    # save_checkpoint writes every field, so a missing one means an edited or foreign file;
    # filling it with a default could silently change the network (omega is not in the weights).
    missing = [f for f in NetConfig.__dataclass_fields__ if f not in d]
    if missing:
        raise ValueError(f"{path}: net_config lacks the fields {missing} (file edited or not written by lego)")
    try:
        return NetConfig.from_dict(d)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: invalid net_config: {exc}") from None


def _real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))


def _stored_frame(path: str | PathLike, payload: dict[str, Any]) -> tuple[list[float], float]:
    """The checkpoint's frame as ``(centre, scale)``: 3 finite numbers and a positive finite number."""
    frame = payload["frame"]
    for name in ("centre", "scale"):
        if name not in frame:
            raise ValueError(f"{path}: the checkpoint's frame has no {name!r} entry")
    centre, scale = frame["centre"], frame["scale"]
    if not isinstance(centre, (list, tuple)) or len(centre) != 3 or not all(_real(c) for c in centre):
        raise ValueError(f"{path}: frame centre must be 3 finite numbers (meters), got {centre!r}")
    if not _real(scale) or not float(scale) > 0:
        raise ValueError(f"{path}: frame scale must be a positive finite number (meters), got {scale!r}")
    return [float(c) for c in centre], float(scale)


def _shipped_ds_hint(base_id: str) -> str:
    """`` (the shipped D_S ...)`` when ``base_id`` is the shipped D_S, else nothing: tells the user
    which file they need. Best effort: any trouble reading the shipped file gives no hint."""
    from lego.utils import data_dir

    shipped = data_dir() / "ds_tiny.pt"
    try:
        if read_format_file(shipped, FORMAT, "a lego checkpoint").get("id") == base_id:
            return f" (that is the shipped D_S, {shipped})"
    except (OSError, ValueError):
        pass
    return ""


def _check_base(path: str | PathLike, payload: dict[str, Any], cfg: NetConfig,
                base: SurfaceDeformationNetwork | None) -> None:
    """A delta checkpoint needs the very network it was saved against; say which, in user terms."""
    base_id, kind = payload["base_id"], payload["kind"]
    if kind == "D_T":
        what = (f"{path} is a fine-tuned D_T stored as its difference from the D_S with id {base_id!r}"
                f"{_shipped_ds_hint(base_id)}")
        how = ("load it together with that D_S: lego.finetune.load_finetuned(path, ds), or "
               "lego.checkpoints.load_network(path, base=ds); it cannot stand in for a D_S "
               "(for example as `lego finetune --ds`)")
    else:
        what = f"{path} is a {kind} stored as its difference from the network with id {base_id!r}"
        how = "load it together with that network: lego.checkpoints.load_network(path, base=that network)"
    if base is None:
        raise ValueError(f"{what}; {how}")
    given = weights_id(base)
    if given != base_id:
        raise ValueError(f"{what}, but the network given with it has id {given!r}; {how}")
    if base.cfg != cfg:  # same weights id, other config (omega, conditioning): not the same network
        raise ValueError(f"{what}, but the network given with it has another config; {how}")


def _mlp_shapes(prefix: str, sizes: list[int]) -> dict[str, tuple[int, ...]]:
    """State-dict shapes of ``nets._mlp(sizes)``: a Linear at every even index (activations between)."""
    shapes: dict[str, tuple[int, ...]] = {}
    for i in range(len(sizes) - 1):
        shapes[f"{prefix}{2 * i}.weight"] = (sizes[i + 1], sizes[i])
        shapes[f"{prefix}{2 * i}.bias"] = (sizes[i + 1],)
    return shapes


def expected_shapes(cfg: NetConfig) -> dict[str, tuple[int, ...]]:
    """The state-dict names and shapes of ``SurfaceDeformationNetwork(cfg)``, computed without building it.

    Computed from the config, not by building the network on torch's ``meta`` device:
    that would allocate nothing either, but its first ``torch.cat`` imports torch's meta
    kernels, seconds added to every command that loads a checkpoint. A test checks this
    layout against real networks of both conditionings.
    """
    shapes: dict[str, tuple[int, ...]] = {"centre": (3,), "scale": ()}
    shapes |= _mlp_shapes("map_shape.net.", [cfg.n_shape, *cfg.shape_hidden, cfg.z_shape])
    shapes |= _mlp_shapes("map_expr.net.", [cfg.n_expr, *cfg.expr_hidden, cfg.z_expr])
    hidden = [cfg.hyper_hidden] * cfg.hyper_hidden_layers
    siren = _siren_shapes(cfg.siren_width, cfg.siren_hidden_layers)
    if cfg.conditioning == "hyper":
        for i, (out_f, in_f) in enumerate(siren):
            shapes |= _mlp_shapes(f"deform.hyper.{i}.", [cfg.z_dim, *hidden, out_f * (in_f + 1)])
    else:
        for i, (out_f, in_f) in enumerate(siren):
            shapes[f"deform.weights.{i}"] = (out_f, in_f + 1)
        shapes |= _mlp_shapes("deform.film.", [cfg.z_dim, *hidden, 2 * cfg.siren_width * (len(siren) - 1)])
    return shapes


def _check_tensors(path: str | PathLike, cfg: NetConfig, state: dict[str, Any], *, delta: bool) -> None:
    """Check the stored tensors against the network ``cfg`` describes, allocating nothing.

    A delta checkpoint may store any subset of the tensors (the rest come from
    its base); a full one must store them all. Then the size bound.
    """
    expected = expected_shapes(cfg)
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{path}: state_dict entry {key!r} is a {type(value).__name__}, not a tensor")
        if key not in expected:
            raise ValueError(f"{path}: stored tensor {key!r} is not part of the network its net_config describes "
                             "(file edited, or not a lego network?)")
        if tuple(value.shape) != expected[key]:
            raise ValueError(f"{path}: stored tensor {key!r} has shape {tuple(value.shape)}, but the file's "
                             f"net_config implies {expected[key]}: the config does not describe these weights "
                             "(file edited or corrupted?)")
        if not value.is_floating_point():
            raise ValueError(f"{path}: stored tensor {key!r} holds {value.dtype}, not floating-point weights")
    if not delta:
        missing = [k for k in expected if k not in state]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise ValueError(f"{path}: the stored weights lack tensor {missing[0]!r}{more} of the network its "
                             "net_config describes (file truncated or edited?)")
    n = sum(math.prod(shape) for key, shape in expected.items() if key not in ("centre", "scale"))
    if n > MAX_PARAMETERS:
        raise ValueError(f"{path}: net_config describes a network of {n:,} parameters, more than the "
                         f"{MAX_PARAMETERS:,} lego loads (the paper preset has about 35 M); refused before "
                         "allocating it")
