"""Bad checkpoint files get a ValueError naming the file and the problem, never a traceback.

Each bad file is crafted in ``tmp_path`` from a shipped checkpoint (read with
``read_checkpoint``, modified, ``torch.save``d): configs that contradict the
weights (refused before anything is allocated), missing or malformed fields,
pickled code (refused, and never run), delta checkpoints without their D_S,
bad ``--clip-weights`` files for ``OpenCLIPEncoder``, and the same checks for
the tiny encoder's files, which share the one checkpoint format
(``save_module`` / ``read_module``).
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import pytest
import torch

import lego.checkpoints as checkpoints
from lego.assets import head_files
from lego.checkpoints import (
    check_state,
    expected_shapes,
    load_dt,
    load_network,
    load_state,
    read_checkpoint,
    read_module,
    save_dt,
    save_module,
    weights_id,
)
from lego.encoders import OpenCLIPEncoder, TinyImageEncoder, load_tiny_encoder
from lego.nets import MAX_SIZE, NetConfig, SurfaceDeformationNetwork, count_parameters

DS = head_files("tiny").ds_path()
DT = head_files("tiny").dt_path("ogre", "tiny")


@pytest.fixture(scope="module")
def ds_payload() -> dict[str, Any]:
    return read_checkpoint(DS)


@pytest.fixture(scope="module")
def dt_payload() -> dict[str, Any]:
    return read_checkpoint(DT)


@pytest.fixture(scope="module")
def ds() -> SurfaceDeformationNetwork:
    return load_network(DS)[0]


def crafted(tmp_path: Path, payload: dict[str, Any], edit: Callable[[dict[str, Any]], Any],
            name: str = "bad.pt") -> Path:
    """A copy of ``payload`` changed by ``edit`` and saved as a format-valid checkpoint."""
    payload = copy.deepcopy(payload)
    edit(payload)
    path = tmp_path / name
    torch.save(payload, path)
    return path


def refused(call: Callable[[], Any], path: Path, pattern: str) -> str:
    """Assert ``call`` raises a ValueError that names ``path`` and matches ``pattern``; return its message."""
    with pytest.raises(ValueError, match=pattern) as info:
        call()
    message = str(info.value)
    assert str(path) in message, message
    return message


class _NotAllowed:
    """Stands in for the network class: building a network at all before the check is the bug."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise AssertionError("a network was built before the checkpoint was checked")


# -- 1: the config is checked against the weights before anything is allocated ----------------


@pytest.mark.parametrize("width", [1024, 100_000, MAX_SIZE])
def test_config_contradicting_the_weights_is_refused_before_allocation(ds_payload, tmp_path, monkeypatch, width):
    # 1024 asked for 4.8 GB before the fix, 100000 for terabytes: neither may be built, even on the way.
    path = crafted(tmp_path, ds_payload, lambda p: p["net_config"].update(siren_width=width))
    monkeypatch.setattr(checkpoints, "SurfaceDeformationNetwork", _NotAllowed)
    start = time.perf_counter()
    refused(lambda: load_network(path), path, r"stored tensor '.*' has shape \(.*net_config implies")
    assert time.perf_counter() - start < 5.0


def test_conditioning_swapped_in_the_config_is_refused(ds_payload, tmp_path, monkeypatch):
    path = crafted(tmp_path, ds_payload, lambda p: p["net_config"].update(conditioning="film"))
    monkeypatch.setattr(checkpoints, "SurfaceDeformationNetwork", _NotAllowed)
    refused(lambda: load_network(path), path, r"stored tensor 'deform\.hyper\..*' is not part of the network")


def test_too_large_network_is_refused(ds_payload, tmp_path, monkeypatch):
    # A consistent file is as large as its network, so the bound is exercised with a lower limit.
    path = crafted(tmp_path, ds_payload, lambda p: None)
    monkeypatch.setattr(checkpoints, "MAX_PARAMETERS", 1000)
    monkeypatch.setattr(checkpoints, "SurfaceDeformationNetwork", _NotAllowed)
    refused(lambda: load_network(path), path, r"587,283 parameters, more than the 1,000")


def test_paper_preset_is_under_the_parameter_bound():
    shapes = expected_shapes(NetConfig.preset("paper", 300, 100))
    n = sum(math.prod(s) for k, s in shapes.items() if k not in ("centre", "scale"))
    assert 30e6 < n < checkpoints.MAX_PARAMETERS


@pytest.mark.parametrize("overrides", [
    {}, {"conditioning": "film"}, {"hyper_hidden_layers": 0, "shape_hidden": (), "siren_hidden_layers": 1},
    {"conditioning": "film", "hyper_hidden_layers": 2, "expr_hidden": [5, 6, 7], "siren_width": 16},
])
def test_expected_shapes_match_real_networks(overrides):
    cfg = NetConfig.preset("tiny", 24, 12, **overrides)
    net = SurfaceDeformationNetwork(cfg, torch.zeros(3), 0.1)
    assert expected_shapes(cfg) == {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert sum(math.prod(s) for k, s in expected_shapes(cfg).items()) - 4 == count_parameters(net)


def test_delta_tensor_of_the_wrong_shape_is_refused(dt_payload, ds, tmp_path):
    def edit(p: dict[str, Any]) -> None:
        p["state_dict"]["deform.hyper.0.2.bias"] = torch.zeros(7)

    path = crafted(tmp_path, dt_payload, edit)
    refused(lambda: load_dt(path, ds), path, r"'deform\.hyper\.0\.2\.bias' has shape \(7,\).*implies \(256,\)")
    path = crafted(tmp_path, dt_payload, lambda p: p["state_dict"].update(extra_layer=torch.zeros(3)))
    refused(lambda: load_dt(path, ds), path, "'extra_layer' is not part of the network")


# -- 2: missing and malformed fields ------------------------------------------------------------


def _pop(*keys: str) -> Callable[[dict[str, Any]], None]:
    def edit(p: dict[str, Any]) -> None:
        d = p
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]
    return edit


def _set(*keys: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(p: dict[str, Any]) -> None:
        d = p
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return edit


BAD_FIELDS = {
    "no frame": (_pop("frame"), r"no 'frame' entry"),
    "frame a list": (_set("frame", value=[0.0, 0.0, 0.0]), r"'frame' should be a dict"),
    "no centre": (_pop("frame", "centre"), r"frame has no 'centre'"),
    "centre of 2": (_set("frame", "centre", value=[0.0, 0.0]), r"frame centre must be 3 finite numbers"),
    "centre text": (_set("frame", "centre", value=["a", 0.0, 0.0]), r"frame centre must be 3 finite numbers"),
    "centre NaN": (_set("frame", "centre", value=[float("nan"), 0.0, 0.0]), r"frame centre"),
    "no scale": (_pop("frame", "scale"), r"frame has no 'scale'"),
    "scale negative": (_set("frame", "scale", value=-0.1), r"frame scale must be a positive finite number"),
    "scale zero": (_set("frame", "scale", value=0), r"frame scale"),
    "scale infinite": (_set("frame", "scale", value=float("inf")), r"frame scale"),
    "scale text": (_set("frame", "scale", value="0.15"), r"frame scale"),
    "no state_dict": (_pop("state_dict"), r"no 'state_dict' entry"),
    "state_dict a list": (_set("state_dict", value=[torch.zeros(3)]), r"'state_dict' should be a dict"),
    "no net_config": (_pop("net_config"), r"no 'net_config' entry"),
    "net_config text": (_set("net_config", value="tiny"), r"'net_config' should be a dict"),
    "no id": (_pop("id"), r"no 'id' entry"),
    "kind a number": (_set("kind", value=3), r"'kind' should be a string"),
    "base_id a number": (_set("base_id", value=7), r"'base_id' should be a string or None"),
    "extra a list": (_set("extra", value=[]), r"'extra' should be a dict"),
    "width as text": (_set("net_config", "siren_width", value="64"), r"siren_width must be an integer"),
    "width as float": (_set("net_config", "siren_width", value=64.0), r"siren_width must be an integer"),
    "width as bool": (_set("net_config", "siren_width", value=True), r"siren_width must be an integer"),
    "width zero": (_set("net_config", "siren_width", value=0), r"siren_width must be an integer from 1"),
    "layers negative": (_set("net_config", "hyper_hidden_layers", value=-1), r"hyper_hidden_layers"),
    "hidden as text": (_set("net_config", "shape_hidden", value="64"), r"shape_hidden must be a list"),
    "hidden entry bad": (_set("net_config", "expr_hidden", value=[32, -1]), r"expr_hidden\[1\]"),
    "omega as text": (_set("net_config", "omega", value="30"), r"omega must be a positive finite number"),
    "omega NaN": (_set("net_config", "omega", value=float("nan")), r"omega"),
    "conditioning a number": (_set("net_config", "conditioning", value=1), r"conditioning must be"),
    "unknown field": (_set("net_config", "depth", value=3), r"unknown NetConfig fields \['depth'\]"),
    "missing field": (_pop("net_config", "omega"), r"net_config lacks the fields \['omega'\]"),
    "missing n_shape": (_pop("net_config", "n_shape"), r"lacks the fields \['n_shape'\]"),
    "tensor not a tensor": (_set("state_dict", "scale", value=0.15), r"'scale' is a float, not a tensor"),
    "tensor missing": (_pop("state_dict", "map_expr.net.0.weight"), r"lack tensor 'map_expr\.net\.0\.weight'"),
    "integer tensor": (_set("state_dict", "centre", value=torch.zeros(3, dtype=torch.int64)), r"not floating"),
}


@pytest.mark.parametrize("case", sorted(BAD_FIELDS))
def test_malformed_checkpoint_gives_a_value_error_naming_file_and_field(ds_payload, tmp_path, case):
    edit, pattern = BAD_FIELDS[case]
    path = crafted(tmp_path, ds_payload, edit)
    refused(lambda: load_network(path), path, pattern)


def test_read_checkpoint_checks_fields_and_fills_defaults(ds_payload, tmp_path):
    path = crafted(tmp_path, ds_payload, _pop("frame"))
    refused(lambda: read_checkpoint(path), path, "no 'frame' entry")
    path = crafted(tmp_path, ds_payload, lambda p: (p.pop("extra"), p.pop("base_id")), name="old.pt")
    payload = read_checkpoint(path)
    assert payload["extra"] == {} and payload["base_id"] is None
    load_network(path)  # still loads: both entries are optional
    read_checkpoint(crafted(tmp_path, ds_payload, _pop("extra"), name="a.pt"))["extra"]["x"] = 1
    assert read_checkpoint(crafted(tmp_path, ds_payload, _pop("extra"), name="b.pt"))["extra"] == {}


def test_net_config_bounds_and_types():
    with pytest.raises(ValueError, match="n_shape"):
        NetConfig(0, 10)
    with pytest.raises(ValueError, match="siren_width"):
        NetConfig(10, 10, siren_width=MAX_SIZE + 1)
    with pytest.raises(ValueError, match="siren_hidden_layers"):
        NetConfig(10, 10, siren_hidden_layers=10_000)
    with pytest.raises(ValueError, match="dict"):
        NetConfig.from_dict([("n_shape", 10)])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"missing NetConfig fields \['n_expr'\]"):
        NetConfig.from_dict({"n_shape": 10})
    cfg = NetConfig(10, 10, shape_hidden=[64], omega=30)  # lists become tuples, an integer omega a float
    assert cfg.shape_hidden == (64,) and isinstance(cfg.omega, float)
    assert NetConfig.from_dict(cfg.to_dict()) == cfg
    # Absent list fields keep their defaults (they once became empty, silently changing the network).
    assert NetConfig.from_dict({"n_shape": 10, "n_expr": 10}) == NetConfig(10, 10)


# -- 3: pickled code is refused, not run, and the message says so plainly -----------------------


class _Evil:
    """Unpickling this calls ``func(*args)``: what a malicious checkpoint does."""

    def __init__(self, func: Callable[..., Any], *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


def _evil_file(path: Path, marker: Path, func: Callable[..., Any] = os.system) -> Path:
    args = (f"echo pwned > {marker}",) if func is os.system else (f"open({str(marker)!r}, 'w')",)
    torch.save({"format": "lego-checkpoint-v1", "state_dict": {}, "x": _Evil(func, *args)}, path)
    return path


def _assert_plain_refusal(message: str) -> None:
    assert "weights_only" not in message and "safe_globals" not in message and "\x1b" not in message, message
    assert "only tensors and plain values" in message


@pytest.mark.parametrize("func, shown", [(os.system, "os.system"), (eval, "builtins.eval")])
def test_pickled_code_is_refused_and_not_run(tmp_path, func, shown):
    marker = tmp_path / "pwned"
    path = _evil_file(tmp_path / "evil.pt", marker, func)
    for load in (read_checkpoint, load_network):
        with pytest.raises(ValueError, match=rf"holds code \(a pickled call to {shown}\) and was refused") as info:
            load(path)
        assert str(path) in str(info.value) and info.value.__cause__ is None and info.value.__suppress_context__
        _assert_plain_refusal(str(info.value))
    assert not marker.exists()


def test_pickled_code_in_a_tiny_encoder_file_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = _evil_file(tmp_path / "enc.pt", marker)
    for load in (TinyImageEncoder.load, load_tiny_encoder):
        with pytest.raises(ValueError, match=r"holds code \(a pickled call to os\.system\).*not a tiny-encoder file"):
            load(path)
    assert not marker.exists()


@pytest.mark.parametrize("content", [b"\x00" * 64, b"hello, not a checkpoint", b"PK\x03\x04 truncated zip"])
def test_garbage_is_not_a_lego_checkpoint(tmp_path, content):
    path = tmp_path / "garbage.pt"
    path.write_bytes(content)
    message = refused(lambda: read_checkpoint(path), path, "is not a lego checkpoint")
    assert "weights_only" not in message and "holds code" not in message


# -- 4: a delta D_T says what it is and what it needs ---------------------------------------------


def test_delta_d_t_without_its_d_s_says_how_to_load_it(ds, tmp_path):
    message = refused(lambda: load_network(DT), DT, "is a fine-tuned D_T stored as its difference from the D_S")
    assert read_checkpoint(DT)["base_id"] in message and "load_dt" in message
    assert "shipped D_S" in message  # the shipped D_T names the shipped D_S file it needs
    other = SurfaceDeformationNetwork(ds.cfg, ds.centre, float(ds.scale), seed=5)
    refused(lambda: load_network(DT, base=other), DT, "but the network given with it has id")
    refused(lambda: load_dt(DT, other), DT, r"was fine-tuned from the D_S with id '\w+' \(that is the "
            r"shipped D_S.*not from the given D_S")
    dt, _ = load_dt(DT, ds)  # and the right way still works
    assert dt.cfg == ds.cfg


def test_a_d_t_stored_as_a_float16_difference_loads_back_exactly_what_was_kept(ds, tmp_path):
    dt = copy.deepcopy(ds)
    with torch.no_grad():
        for p in dt.deform.parameters():
            p.add_(1e-3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    before = {k: v.clone() for k, v in dt.state_dict().items()}
    full = save_module(tmp_path / "full.pt", copy.deepcopy(dt), kind="D_T", config=ds.cfg.to_dict(), base=ds,
                       fields={"frame": ds.frame}, extra={"source_id": weights_id(ds)})
    half = save_dt(tmp_path / "half.pt", dt, ds, method="distill", recipe="copy", config={}, style="x",
                   history={}, z_ref=torch.zeros(1, ds.cfg.z_dim))
    assert half.stat().st_size < 0.6 * full.stat().st_size  # half the bytes of the weights
    moved = max(float((dt.state_dict()[k] - before[k]).abs().max()) for k in before)
    assert 0 < moved < 4e-6  # rounded in place, by half of float16's step at differences up to about 5e-3
    loaded, payload = load_dt(half, ds)
    assert payload["delta_dtype"] == "float16" and weights_id(loaded) == weights_id(dt)  # exactly what was kept
    bad = read_module(half, kind="D_T")
    bad["delta_dtype"] = "int4"
    torch.save(bad, tmp_path / "bad.pt")
    refused(lambda: load_dt(tmp_path / "bad.pt", ds), tmp_path / "bad.pt", "unknown delta_dtype")


# -- 5: bad --clip-weights files ----------------------------------------------------------------


def test_clip_unknown_architecture(tiny_clip):
    name, ckpt, _ = tiny_clip
    with pytest.raises(ValueError, match=r"unknown open_clip architecture 'no-such-vit'.*ViT-B-32"):
        OpenCLIPEncoder("no-such-vit", pretrained=ckpt, device="cpu")
    with pytest.raises(ValueError, match=rf"did you mean .*{name}"):
        OpenCLIPEncoder(name.replace("vit", "vt"), device="cpu")


def test_clip_weights_that_are_not_a_checkpoint(tiny_clip, tmp_path):
    name, _, _ = tiny_clip
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="are not a loadable checkpoint") as info:
        OpenCLIPEncoder(name, pretrained=garbage, device="cpu")
    assert "weights_only" not in str(info.value)
    marker = tmp_path / "pwned"
    evil = _evil_file(tmp_path / "evil.pt", marker)
    with pytest.raises(ValueError, match=r"hold code \(a pickled call to os\.system\) and were refused") as info:
        OpenCLIPEncoder(name, pretrained=evil, device="cpu")
    assert "weights_only" not in str(info.value) and not marker.exists()
    not_a_state_dict = tmp_path / "list.pt"
    torch.save([1, 2, 3], not_a_state_dict)
    with pytest.raises(ValueError, match="not a state dict"):
        OpenCLIPEncoder(name, pretrained=not_a_state_dict, device="cpu")


def test_clip_weights_that_do_not_fit_the_architecture(tiny_clip, open_clip, tmp_path):
    name, _, folder = tiny_clip
    with pytest.raises(ValueError, match="are a lego file"):
        OpenCLIPEncoder(name, pretrained=DS, device="cpu")
    timm = tmp_path / "timm.pt"  # a timm ViT's state dict: other names throughout
    torch.save({"pos_embed": torch.zeros(1, 5, 8), "patch_embed.proj.weight": torch.zeros(8, 3, 4, 4)}, timm)
    with pytest.raises(ValueError, match=rf"do not fit the open_clip architecture '{name}': .* not in the file"):
        OpenCLIPEncoder(name, pretrained=timm, device="cpu")
    # Same names, other shapes: the weights of a sibling architecture with a smaller embedding.
    from conftest import TINY_CLIP

    other = folder / "lego-test-tiny-vit-e8.json"
    other.write_text(json.dumps({**TINY_CLIP, "embed_dim": 8}))
    open_clip.add_model_config(other)
    small = tmp_path / "small.pt"
    torch.save(open_clip.create_model("lego-test-tiny-vit-e8", pretrained=None).state_dict(), small)
    with pytest.raises(ValueError, match="do not fit .*size mismatch"):
        OpenCLIPEncoder(name, pretrained=small, device="cpu")


def test_clip_good_weights_load_without_a_random_init_warning(tiny_clip, caplog):
    name, ckpt, _ = tiny_clip
    with caplog.at_level(logging.WARNING, logger="open_clip"):
        enc = OpenCLIPEncoder(name, pretrained=ckpt, device="cpu")
    assert "initialized randomly" not in caplog.text
    reference = torch.load(ckpt, weights_only=True)
    assert all(torch.equal(v, reference[k]) for k, v in enc.clip.state_dict().items())


# -- 6: the tiny encoder's files get the same checks ----------------------------------------------


@pytest.fixture(scope="module")
def enc_payload() -> dict[str, Any]:
    return TinyImageEncoder.read(head_files("tiny").encoder_path)


def _no_encoder(monkeypatch) -> None:
    monkeypatch.setattr(TinyImageEncoder, "__init__", _NotAllowed.__init__)


@pytest.mark.parametrize("channels, pattern", [
    ([8192] * 5, r"invalid stored encoder arch: channels\[0\] must be an integer from 1 to 2048"),
    ([1024] * 5, r"stored tensor 'features\.0\.weight' has shape \(24, 3, 5, 5\), but the file's net_config "
                 r"implies \(1024, 3, 5, 5\)"),
    ([2048] * 8, r"invalid stored encoder arch: the arch describes .* parameters, more than the 50,000,000"),
])
def test_tiny_encoder_claiming_huge_layers_is_refused_before_allocation(enc_payload, tmp_path, monkeypatch,
                                                                        channels, pattern):
    # 8192 channels x 5 layers would be 2.4 G parameters (10 GB) if the encoder were built first.
    path = crafted(tmp_path, enc_payload, lambda p: p["net_config"].update(channels=channels))
    _no_encoder(monkeypatch)
    start = time.perf_counter()
    for load in (TinyImageEncoder.load, load_tiny_encoder):
        refused(lambda: load(path), path, pattern)
    assert time.perf_counter() - start < 5.0


BAD_ENCODER_FIELDS = {
    "no net_config": (_pop("net_config"), r"no 'net_config' entry"),
    "missing field": (_pop("net_config", "groups"), r"net_config lacks the fields \['groups'\]"),
    "no normalize": (_pop("net_config", "normalize"), r"net_config lacks the fields \['normalize'\]"),
    "normalize text": (_set("net_config", "normalize", value="yes"), r"normalize must be true or false"),
    "unknown field": (_set("net_config", "depth", value=3), r"unknown TinyEncoderArch fields \['depth'\]"),
    "dim as float": (_set("net_config", "dim", value=128.0), r"dim must be an integer"),
    "channels text": (_set("net_config", "channels", value="24"), r"channels must be a list"),
    "tensor missing": (_pop("state_dict", "head.bias"), r"lack tensor 'head\.bias'"),
    "tensor extra": (_set("state_dict", "extra_layer", value=torch.zeros(3)), r"'extra_layer' is not part"),
    "tensor not a tensor": (_set("state_dict", "mean", value=[0.5, 0.5, 0.5]), r"'mean' is a list, not a tensor"),
    "integer tensor": (_set("state_dict", "std", value=torch.ones(3, dtype=torch.int64)), r"not floating"),
    "tampered weights": (lambda p: p["state_dict"]["head.bias"].add_(1), r"weights do not match the stored id"),
    "a delta": (_set("base_id", value="0123456789abcdef"), r"stores all its weights, but this one is stored as"),
    "no id": (_pop("id"), r"no 'id' entry"),
    "kind D_S": (_set("kind", value="D_S"), r"is a D_S surface deformation network \(load it with "
                                            r"lego\.checkpoints\.load_network\), not a tiny-encoder file"),
    "kind unknown": (_set("kind", value="mage"), r"is a 'mage' network, not a tiny-encoder file"),
}


@pytest.mark.parametrize("case", sorted(BAD_ENCODER_FIELDS))
def test_malformed_tiny_encoder_file_gives_a_value_error_naming_file_and_field(enc_payload, tmp_path, monkeypatch,
                                                                               case):
    edit, pattern = BAD_ENCODER_FIELDS[case]
    path = crafted(tmp_path, enc_payload, edit)
    if case != "tampered weights":  # the id is checked on the built network; the rest before
        _no_encoder(monkeypatch)
    refused(lambda: TinyImageEncoder.load(path), path, pattern)


def test_networks_files_do_not_load_as_each_other(tmp_path):
    enc = head_files("tiny").encoder_path
    refused(lambda: load_network(enc), enc, r"is a tiny image encoder \(load it with "
            r"lego\.encoders\.TinyImageEncoder\.load\), not a lego checkpoint")
    refused(lambda: read_checkpoint(enc), enc, "is a tiny image encoder")
    refused(lambda: TinyImageEncoder.load(DS), DS, "is a D_S surface deformation network .*not a tiny-encoder file")
    refused(lambda: TinyImageEncoder.load(DT), DT, "is a fine-tuned D_T .*not a tiny-encoder file")


# -- 7: the generic layer, on a network of a kind of its own ------------------------------------------


class _Toy(torch.nn.Module):
    def __init__(self, width: int, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.a, self.b = torch.nn.Linear(3, width), torch.nn.Linear(width, 2)

    @staticmethod
    def shapes(width: int) -> dict[str, tuple[int, ...]]:
        return {"a.weight": (width, 3), "a.bias": (width,), "b.weight": (2, width), "b.bias": (2,)}


def test_save_module_round_trip_with_config_extra_and_kind(tmp_path):
    toy = _Toy(4)
    path = save_module(tmp_path / "toy.pt", toy, kind="toy", config={"width": 4}, extra={"step": 3})
    payload = read_module(path, kind="toy")
    assert payload["net_config"] == {"width": 4} and payload["extra"] == {"step": 3} and payload["base_id"] is None
    assert payload["id"] == weights_id(toy)
    check_state(path, payload["state_dict"], _Toy.shapes(4), max_parameters=100)
    back = load_state(path, _Toy(payload["net_config"]["width"], seed=1), payload)
    assert weights_id(back) == weights_id(toy)
    assert read_module(path, kind=("toy", "other"))["kind"] == "toy"
    refused(lambda: read_module(path, kind="tiny_encoder", what="a tiny-encoder file"), path,
            "is a 'toy' network, not a tiny-encoder file")
    refused(lambda: check_state(path, payload["state_dict"], _Toy.shapes(8)), path, "net_config implies")
    refused(lambda: check_state(path, payload["state_dict"], _Toy.shapes(4), max_parameters=10), path,
            "a network of 26 parameters, more than the 10 lego loads; refused before allocating it")


def test_save_module_delta_needs_its_base(tmp_path):
    base = _Toy(4)
    tuned = copy.deepcopy(base)
    with torch.no_grad():
        tuned.b.bias.add_(1)
    path = save_module(tmp_path / "delta.pt", tuned, kind="toy", config={"width": 4}, base=base)
    payload = read_module(path)
    assert set(payload["state_dict"]) == {"b.bias"} and payload["base_id"] == weights_id(base)
    check_state(path, payload["state_dict"], _Toy.shapes(4), delta=True)
    refused(lambda: check_state(path, payload["state_dict"], _Toy.shapes(4)), path, "lack tensor 'a.weight'")
    assert weights_id(load_state(path, _Toy(4, seed=2), payload, base=base)) == weights_id(tuned)
    refused(lambda: load_state(path, _Toy(4), payload), path, "stored as its difference from the network")
    refused(lambda: load_state(path, _Toy(4), payload, base=_Toy(4, seed=3)), path, "stored as its difference")
    with pytest.raises(ValueError, match="same architecture"):
        save_module(tmp_path / "bad.pt", _Toy(5), kind="toy", config={"width": 5}, base=base)


def test_write_npz_deterministic_moved_to_checkpoints_and_still_imports_from_morphable(tmp_path):
    import numpy as np

    from lego.checkpoints import write_npz_deterministic
    from lego.morphable import write_npz_deterministic as old_name

    assert old_name is write_npz_deterministic
    arrays = {"b": np.arange(5.0), "a": np.eye(2, dtype=np.int64)}
    write_npz_deterministic(tmp_path / "1.npz", arrays)
    write_npz_deterministic(tmp_path / "2.npz", dict(reversed(arrays.items())))
    assert (tmp_path / "1.npz").read_bytes() == (tmp_path / "2.npz").read_bytes()
    with np.load(tmp_path / "1.npz") as d:
        assert sorted(d.files) == ["a", "b"] and np.array_equal(d["b"], arrays["b"])


# -- issue 28: archives that unpack to gigabytes, and fuzzed files ---------------------------------


def test_a_compressed_or_foreign_archive_member_is_refused_before_loading(tmp_path):
    import zipfile

    from lego.assets import load_ds

    ds = load_ds()
    with zipfile.ZipFile(DT) as src:
        members = [(info, src.read(info)) for info in src.infolist()]
    prefix = members[0][0].filename.split("/", 1)[0]
    for label, extra_member, compression in (("compressed", None, zipfile.ZIP_DEFLATED),
                                             ("foreign", f"{prefix}/payload.bin", zipfile.ZIP_STORED)):
        forged = tmp_path / f"{label}.pt"
        with zipfile.ZipFile(forged, "w") as dst:
            for info, data in members:
                dst.writestr(info.filename, data, compress_type=compression)
            if extra_member:
                dst.writestr(extra_member, b"\0" * 1024)
        with pytest.raises(ValueError, match="compressed|never writes"):
            load_dt(forged, ds)


def test_a_fuzzed_checkpoint_is_refused_or_loads_unchanged(tmp_path):
    """Random byte flips anywhere in a real D_T file: a clean refusal, or the very same network."""
    import numpy as np

    from lego.assets import load_ds

    ds = load_ds()
    reference = {k: v.clone() for k, v in load_dt(DT, ds)[0].state_dict().items()}
    data = DT.read_bytes()
    rng = np.random.default_rng(28)
    for trial in range(40):
        blob = bytearray(data)
        for at in rng.integers(0, len(blob), size=int(rng.integers(1, 8))):
            blob[at] ^= int(rng.integers(1, 256))
        path = tmp_path / f"fuzz{trial}.pt"
        path.write_bytes(bytes(blob))
        try:
            dt, _ = load_dt(path, ds)
        except (ValueError, FileNotFoundError):
            continue
        assert all(torch.equal(reference[k], v) for k, v in dt.state_dict().items()), f"trial {trial} loaded changed"


def _cache_case(head, tmp_path):
    import numpy as np

    from lego.mage.operators import clear_operator_cache, surface_operators

    v, f = head.v_template.numpy().astype(np.float64), head.faces.numpy()
    fresh = surface_operators(v, f, k=24, cache=False)
    cache = tmp_path / "cache"
    clear_operator_cache()  # so the call computes and writes the file, not serves the memory's copy
    surface_operators(v, f, k=24, cache_dir=cache)
    (path,) = cache.glob("*.npz")
    return v, f, fresh, path


def _same_operators(a, b) -> bool:
    """Bit-equal operators. Exact by construction: both sides are computed in this process, on this CPU,
    from the same input with a fixed eigensolver start, or read back from the file that computation wrote."""
    import numpy as np

    dense = all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ("mass", "evals", "evecs", "frames"))
    return dense and all((getattr(a, n) != getattr(b, n)).nnz == 0 for n in ("L", "grad_x", "grad_y"))


@pytest.mark.parametrize("resign", [False, True], ids=["corrupted", "planted with a valid checksum"])
def test_a_fuzzed_operator_cache_file_is_recomputed_never_used(head, tmp_path, resign):
    """Each array of a real cache file corrupted in turn (random values, indices out of range, a
    non-monotone index pointer, huge or NaN values, another shape): the next call recomputes the
    operators exactly as a fresh computation gives them, in this process (no crash) and on disk."""
    import numpy as np

    from lego.mage import operator_store
    from lego.mage.operators import clear_operator_cache, surface_operators

    v, f, fresh, path = _cache_case(head, tmp_path)
    with np.load(path, allow_pickle=False) as z:
        original = {name: np.array(z[name]) for name in z.files}
    rng = np.random.default_rng(0)
    arrays = [n for n in original if n not in ("version", "key", "checksum")]
    for name in arrays:
        a = original[name]
        # What breaks the file's structure (a shape, an index, a pointer, a NaN) is refused even under a
        # valid checksum; random or huge values are refused by the checksum (and, where the operators'
        # own properties show it, by those: positive masses, ascending eigenvalues, normalized bases).
        variants = [a[: max(1, len(a) // 2)]]
        if a.dtype.kind == "f":
            variants.append(np.where(np.arange(a.size).reshape(a.shape) == 0, np.nan, a))
        else:
            variants.append(np.full_like(a, 10**9))
        if name.endswith("indptr"):
            variants.append(a[::-1].copy())
        if not resign:
            variants += [rng.standard_normal(a.shape).astype(a.dtype) if a.dtype.kind == "f"
                         else rng.integers(0, 10**6, a.shape).astype(a.dtype), np.full_like(a, 1e30)]
        for bad in variants:
            planted = {**original, name: bad}
            if resign:
                planted["checksum"] = np.array(operator_store._checksum(
                    {k: planted[k] for k in arrays}))
            np.savez(path, **planted)
            clear_operator_cache()
            got = surface_operators(v, f, k=24, cache_dir=path.parent)
            assert _same_operators(got, fresh), f"{name}: a planted cache file was used"
            clear_operator_cache()
            assert _same_operators(surface_operators(v, f, k=24, cache_dir=path.parent), fresh)  # rewritten
    clear_operator_cache()


def test_a_compressed_operator_cache_file_is_never_unpacked(head, tmp_path):
    import zipfile

    from lego.mage.operators import clear_operator_cache, surface_operators

    v, f, fresh, path = _cache_case(head, tmp_path)
    with zipfile.ZipFile(path) as src:
        members = [(info.filename, src.read(info)) for info in src.infolist()]
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for name, data in members:
            dst.writestr(name, data)
    clear_operator_cache()
    assert _same_operators(surface_operators(v, f, k=24, cache_dir=path.parent), fresh)
    with zipfile.ZipFile(path) as rewritten:
        assert {info.compress_type for info in rewritten.infolist()} == {zipfile.ZIP_STORED}
    clear_operator_cache()
