"""Checkpoints: one weights-only file format for every lego network; atomic writes.

Every network lego saves (the surface deformation networks D_S and D_T, the
tiny image encoder, and the encoders to come) is written by ``save_module``
and read back by ``read_module``, as one plain dict of tensors, numbers,
strings, lists and dicts, so ``torch.load(weights_only=True)`` reads it and a
file cannot run code::

    {"format": "lego-checkpoint-v1", "kind": "D_S" | "D_T" | "tiny_encoder" | ...,
     "id": weights_id(module), "net_config": {...the kind's config...},
     ...the kind's own entries (D_S/D_T: "frame")...,
     "state_dict": {name: tensor}, "base_id": None | id, "extra": {...}}

Each network gets a stable id: a hash of its weights. A fine-tuned D_T records
the id of the D_S it came from, and loading it against another D_S is an error.
A checkpoint saved with a ``base`` network stores only the tensors that differ
from it (a D_T that trained a few biases is kilobytes, not megabytes) and needs
that base, checked by id, to load.

Loading trusts nothing in the file: its fields are checked for presence and
type, the kind's config is validated, and the stored tensors are checked
against the shapes the config implies (computed from the config, allocating
nothing) and against a size bound before the network is built
(``check_state``), so a small edited file cannot make lego allocate gigabytes.
``save_checkpoint`` / ``read_checkpoint`` / ``load_network`` are that layer for
D_S and D_T; ``lego.encoders.TinyImageEncoder.save`` / ``load`` for the encoder.

Also here: ``write_npz_deterministic``, the byte-reproducible ``.npz`` writer of
the shipped data (re-exported by ``lego.morphable``).
"""

from __future__ import annotations

import hashlib
import io
import math
import numbers
import zipfile
from collections.abc import Callable, Collection, Mapping
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lego.nets import NetConfig, SurfaceDeformationNetwork, _siren_shapes
from lego.utils import atomic_path, data_dir, read_format_file

__all__ = [
    "FORMAT", "MAX_PARAMETERS", "KINDS", "describe_kind", "weights_id", "save_module", "read_module",
    "check_state", "load_state", "save_checkpoint", "read_checkpoint", "load_network", "load_dt", "save_dt",
    "expected_shapes", "write_npz_deterministic",
]

FORMAT = "lego-checkpoint-v1"

#: The most parameters a D_S/D_T checkpoint's network may have. The paper preset has about
#: 35 M; the bound only stops a forged config from allocating memory the weights never needed.
MAX_PARAMETERS = 500_000_000

#: Each known ``kind``: what it is, and what loads it (for messages when a file reaches the
#: wrong loader). A new network kind (the MAGE encoder) adds its entry here.
KINDS: dict[str, tuple[str, str]] = {
    "D_S": ("a D_S surface deformation network", "lego.checkpoints.load_network"),
    "D_T": ("a fine-tuned D_T", "lego.checkpoints.load_dt with its D_S"),
    "tiny_encoder": ("a tiny image encoder", "lego.encoders.TinyImageEncoder.load"),
    "MAGE": ("a MAGE mesh encoder", "lego.mage.load_mage"),
}
# The kinds read_checkpoint / load_network serve: they hold a frame and a NetConfig.
_SURFACE_KINDS = ("D_S", "D_T")

# Top-level entries every file has (save_module writes them all), with their types; a kind's
# own required entries (D_S/D_T: "frame") come between "net_config" and "state_dict".
_REQUIRED_HEAD = {"kind": (str,), "id": (str,), "net_config": (Mapping,)}
_REQUIRED_TAIL = {"state_dict": (Mapping,)}
# Entries with a default when absent.
_OPTIONAL = {"base_id": ((str, type(None)), lambda: None), "extra": ((Mapping,), dict),
             "delta_dtype": ((str, type(None)), lambda: None)}
_SURFACE_FIELDS = {"frame": (Mapping,)}


def describe_kind(kind: str, *, loader: bool = True) -> str:
    """``"a tiny image encoder (load it with ...)"``: a file's kind in words, for messages."""
    what, how = KINDS.get(kind, (f"a {kind!r} network", ""))
    return f"{what} (load it with {how})" if loader and how else what


def weights_id(module: nn.Module) -> str:
    """A stable 16-hex-digit id of a module's weights (same weights, same id)."""
    h = hashlib.sha256()
    for key, value in sorted(module.state_dict().items()):
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


# -- the generic layer: any network ------------------------------------------------------------


def save_module(path: str | PathLike, module: nn.Module, *, kind: str, config: Mapping[str, Any],
                extra: Mapping[str, Any] | None = None, base: nn.Module | None = None,
                fields: Mapping[str, Any] | None = None, half_delta: bool = False) -> Path:
    """Write ``module``'s weights with its ``kind``, ``config`` and id atomically; return the path.

    Args:
        kind: what the network is (a key of ``KINDS``); loaders refuse other kinds.
        config: everything needed to rebuild the network (stored as ``net_config``):
            plain numbers, strings, lists and dicts.
        extra: training state (optimizer state dict, step, history, the training
            config), as long as it is weights-only loadable.
        base: store only the tensors of ``module`` that differ from ``base`` (same
            tensor names and shapes); loading then needs ``base`` again, checked by id.
        fields: the kind's own top-level entries (D_S/D_T: ``frame``).
        half_delta: with ``base``, store each changed tensor as its difference from ``base`` in
            float16 (half the bytes: a D_T of the ICT head's D_S is 1.9 MB, not 3.7). ``module`` is
            rounded in place to exactly what the file loads back (base + the float16 difference, a
            few micrometres of deformation), so the id and every figure measured after are the file's.
    """
    state = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    base_id = None
    if base is not None:
        ref = {k: v.detach().cpu() for k, v in base.state_dict().items()}
        if set(ref) != set(state) or any(ref[k].shape != v.shape for k, v in state.items()):
            raise ValueError("a delta checkpoint needs a base network of the same architecture")
        state = {k: v for k, v in state.items() if not torch.equal(v, ref[k])}
        if half_delta:
            state = {k: _half_difference(k, v, ref[k]) for k, v in state.items()}
            with torch.no_grad():
                module.load_state_dict({**module.state_dict(), **{k: ref[k] + d.float() for k, d in state.items()}})
        base_id = weights_id(base)
    elif half_delta:
        raise ValueError("half_delta stores differences from a base network: give base")
    payload = {"format": FORMAT, "kind": kind, "id": weights_id(module), "net_config": dict(config),
               **dict(fields or {}), "state_dict": state, "base_id": base_id, "extra": dict(extra or {}),
               **({"delta_dtype": "float16"} if half_delta else {})}
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def _half_difference(name: str, value: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """``value - ref`` in float16; refused where float16 cannot hold it (a difference beyond 6e4)."""
    difference = (value.float() - ref.float()).half()
    if not torch.isfinite(difference).all():
        raise ValueError(f"tensor {name!r} moved too far from its base for a float16 difference; save without "
                         "half_delta")
    return difference


def read_module(path: str | PathLike, *, kind: str | Collection[str] | None = None,
                what: str = "a lego checkpoint", fields: Mapping[str, tuple[type, ...]] | None = None
                ) -> dict[str, Any]:
    """The file's dict (``weights_only=True``) with its common entries checked.

    Checks the format, that ``kind`` is one of the accepted kinds (``None``: any),
    that every entry ``save_module`` writes (and the kind's ``fields``, name to
    accepted types) is present with the right type, and fills in ``base_id``
    (None) and ``extra`` ({}) when absent. The kind's config and the tensors are
    the loader's to check (``check_state``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file and the entry, or ``what`` the file should have
            been and what it is, for anything else.
    """
    accepted = (kind,) if isinstance(kind, str) else kind
    return _read(path, what, dict(fields or {}), lambda k: accepted is None or k in accepted)


def check_state(path: str | PathLike, state: Mapping[str, Any], expected: Mapping[str, tuple[int, ...]], *,
                delta: bool = False, max_parameters: int | None = None, uncounted: Collection[str] = (),
                size_hint: str = "") -> None:
    """Check stored tensors against the shapes a config implies, allocating nothing.

    Args:
        state: the file's ``state_dict``.
        expected: tensor name -> shape of the network the file's ``net_config``
            describes, computed from the config without building the network.
        delta: the file stores a subset (the rest comes from its base); otherwise
            it must store every expected tensor.
        max_parameters: refuse configs describing more parameters (the entries of
            ``expected`` except ``uncounted`` buffers); ``None``: no bound.
        size_hint: appended to the size refusal (what a sane network's size is).
    Raises:
        ValueError: naming the file and the tensor.
    """
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{path}: state_dict entry {key!r} is a {type(value).__name__}, not a tensor")
        if key not in expected:
            raise ValueError(f"{path}: stored tensor {key!r} is not part of the network its net_config describes "
                             "(file edited, or not a lego network?)")
        if tuple(value.shape) != tuple(expected[key]):
            raise ValueError(f"{path}: stored tensor {key!r} has shape {tuple(value.shape)}, but the file's "
                             f"net_config implies {tuple(expected[key])}: the config does not describe these "
                             "weights (file edited or corrupted?)")
        if not value.is_floating_point():
            raise ValueError(f"{path}: stored tensor {key!r} holds {value.dtype}, not floating-point weights")
    if not delta:
        missing = [k for k in expected if k not in state]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise ValueError(f"{path}: the stored weights lack tensor {missing[0]!r}{more} of the network its "
                             "net_config describes (file truncated or edited?)")
    n = sum(math.prod(shape) for key, shape in expected.items() if key not in uncounted)
    if max_parameters is not None and n > max_parameters:
        raise ValueError(f"{path}: net_config describes a network of {n:,} parameters, more than the "
                         f"{max_parameters:,} lego loads{size_hint}; refused before allocating it")


def load_state(path: str | PathLike, module: nn.Module, payload: Mapping[str, Any], *,
               base: nn.Module | None = None) -> nn.Module:
    """Load a checked payload's weights into the freshly built ``module``; verify the stored id.

    A delta payload (``base_id`` set) takes its missing tensors from ``base``,
    which must be the network it was saved against. Call ``check_state`` first:
    this is the step that trusts the tensors' shapes.

    Raises:
        ValueError: a stored tensor holds NaN or infinite values, the base is missing or another
            network, the weights do not fit, or they fail the stored id (file corrupted).
    """
    state = dict(payload["state_dict"])
    for name, tensor in state.items():  # a NaN weight would run the whole pipeline and fail at the output
        if isinstance(tensor, torch.Tensor) and tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise ValueError(f"{path}: the stored tensor {name!r} holds NaN or infinite values; refused")
    if payload["base_id"] is not None:
        if base is None or weights_id(base) != payload["base_id"]:
            raise ValueError(f"{path} is stored as its difference from the network with id "
                             f"{payload['base_id']!r}: load it together with that network")
        base_state = {k: v.detach().cpu() for k, v in base.state_dict().items()}
        if payload.get("delta_dtype") == "float16":  # differences from the base, not the weights themselves
            state = {k: base_state[k] + v.float() for k, v in state.items()}
        elif payload.get("delta_dtype") is not None:
            raise ValueError(f"{path}: unknown delta_dtype {payload['delta_dtype']!r} (not written by this lego?)")
        state = {**base_state, **state}
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:  # not expected after check_state; kept so a user never sees a traceback
        raise ValueError(f"{path}: the stored weights do not fit the network: {exc}") from exc
    if weights_id(module) != payload["id"]:
        raise ValueError(f"{path}: weights do not match the stored id (file corrupted?)")
    return module


def _read(path: str | PathLike, what: str, fields: dict[str, tuple[type, ...]],
          accept: Callable[[str], bool]) -> dict[str, Any]:
    payload = read_format_file(path, FORMAT, what)
    required = {**_REQUIRED_HEAD, **fields, **_REQUIRED_TAIL}
    _check_entry(path, payload, "kind", required["kind"])
    if not accept(payload["kind"]):  # before the other entries: a foreign kind lacks ours
        raise ValueError(f"{path} is {describe_kind(payload['kind'])}, not {what}")
    for name, types in required.items():
        _check_entry(path, payload, name, types)
    for name, (types, default) in _OPTIONAL.items():
        payload.setdefault(name, default())
        _check_entry(path, payload, name, types)
    return payload


def _check_entry(path: str | PathLike, payload: dict[str, Any], name: str, types: tuple[type, ...]) -> None:
    if name not in payload:
        raise ValueError(f"{path}: the checkpoint has no {name!r} entry (file truncated, edited, "
                         "or not written by lego)")
    if not isinstance(payload[name], types):
        raise ValueError(f"{path}: checkpoint entry {name!r} should be {_type_names(types)}, "
                         f"got {type(payload[name]).__name__}")


# -- D_S and D_T -----------------------------------------------------------------------------------


def save_checkpoint(path: str | PathLike, net: SurfaceDeformationNetwork, *, kind: str = "D_S",
                    extra: dict[str, Any] | None = None, base: SurfaceDeformationNetwork | None = None,
                    half_delta: bool = False) -> Path:
    """Write ``net`` with its config, frame and id (plus ``extra``) atomically.

    Returns the path. ``extra`` may hold training state (optimizer state dict,
    step, history, the training config) as long as it is weights-only loadable.
    ``base``: store only the tensors of ``net`` that differ from ``base`` (same
    config); loading then needs ``base`` again.
    """
    if base is not None and base.cfg != net.cfg:
        raise ValueError("a delta checkpoint needs a base network of the same config")
    return save_module(path, net, kind=kind, config=net.cfg.to_dict(), extra=extra, base=base,
                       fields={"frame": net.frame}, half_delta=half_delta)


def read_checkpoint(path: str | PathLike) -> dict[str, Any]:
    """The D_S/D_T checkpoint dict (``weights_only=True``), its fields checked.

    Checks that every entry is present with the right type, that ``net_config``
    is a valid ``NetConfig`` and that ``frame`` is a valid frame; fills in
    ``base_id`` (None) and ``extra`` ({}) when absent. The tensors are checked
    by ``load_network``. Files of other networks (``KINDS``: the tiny encoder)
    are refused, naming what they are.

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file and the field, for anything else.
    """
    payload = _read(path, "a lego checkpoint", _SURFACE_FIELDS,
                    lambda k: k in _SURFACE_KINDS or k not in KINDS)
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
    delta = payload["base_id"] is not None
    if delta:
        _check_base(path, payload, cfg, base)
    # MAX_PARAMETERS is read here, at call time, so that tests can lower it.
    check_state(path, payload["state_dict"], expected_shapes(cfg), delta=delta, max_parameters=MAX_PARAMETERS,
                uncounted=("centre", "scale"), size_hint=" (the paper preset has about 35 M)")
    net = SurfaceDeformationNetwork(cfg, torch.tensor(centre), scale)
    load_state(path, net, payload, base=base)
    return net, payload


def save_dt(path: str | PathLike, dt: SurfaceDeformationNetwork, ds: SurfaceDeformationNetwork, *,
            method: str, recipe: str | None, config: Mapping[str, Any], style: str,
            history: Mapping[str, list[float]], z_ref: torch.Tensor) -> Path:
    """Save a D_T as its difference from ``ds`` in float16 (``dt`` is rounded in place to what the file
    holds; see :func:`save_module`), with ``ds``'s id (so :func:`load_dt` refuses another D_S), the
    ``method`` that made it (``"finetune"`` or ``"distill"``) and its config as ``METHOD_config``."""
    return save_checkpoint(path, dt, kind="D_T", base=ds, half_delta=True, extra={
        "source_id": weights_id(ds), "method": method, "recipe": recipe or "custom", f"{method}_config": dict(config),
        "style": style, "history": dict(history), "z_ref": z_ref.detach().cpu()})


def load_dt(path: str | PathLike, ds: SurfaceDeformationNetwork) -> tuple[SurfaceDeformationNetwork, dict[str, Any]]:
    """Load a fine-tuned D_T checked against the D_S it must have come from, on that D_S's device.

    Raises:
        ValueError: not a D_T (says what loads the file instead), or a D_T of another D_S.
    """
    kind = read_checkpoint(path)["kind"]
    if kind != "D_T":
        raise ValueError(f"{path} holds a {kind}, not a fine-tuned D_T: load a D_S with "
                         "lego.checkpoints.load_network, or make a D_T with lego finetune")
    dt, payload = load_network(path, expect_config=ds.cfg, expect_source_id=weights_id(ds), base=ds)
    return dt.to(ds.centre.device), payload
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
    """`` (the shipped D_S ...)`` when ``base_id`` is a shipped D_S, else nothing: tells the user
    which file they need. Best effort: any trouble reading a shipped file gives no hint."""
    for shipped in sorted(data_dir().glob("ds_*.pt")):
        try:
            if read_format_file(shipped, FORMAT, "a lego checkpoint").get("id") == base_id:
                return f" (that is the shipped D_S, {shipped})"
        except (OSError, ValueError):
            continue
    return ""


def _check_base(path: str | PathLike, payload: dict[str, Any], cfg: NetConfig,
                base: SurfaceDeformationNetwork | None) -> None:
    """A delta checkpoint needs the very network it was saved against; say which, in user terms."""
    base_id, kind = payload["base_id"], payload["kind"]
    if kind == "D_T":
        what = (f"{path} is a fine-tuned D_T stored as its difference from the D_S with id {base_id!r}"
                f"{_shipped_ds_hint(base_id)}")
        how = ("load it together with that D_S: lego.checkpoints.load_dt(path, ds), or "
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


# -- deterministic .npz ------------------------------------------------------------------------------


def write_npz_deterministic(path: str | PathLike, arrays: Mapping[str, np.ndarray]) -> None:
    """Like ``np.savez_compressed`` but byte-identical across runs.

    numpy stamps each member with the current time; a fixed timestamp and a
    sorted member order make regenerated data files compare equal byte-for-byte.
    """
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=9)
