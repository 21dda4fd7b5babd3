"""Image encoders: the tiny CNN (shape, gradients, IO, validation, the shipped weights'
separation of identity, view jitter and style) and the open_clip wrapper (on a tiny
random CLIP written to a local checkpoint: no network)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch
from conftest import TINY_CLIP  # the tiny open_clip config the fixtures register

from lego.assets import head_files, load_encoder
from lego.encoders import (
    EncoderModule,
    ImageEncoder,
    OpenCLIPEncoder,
    TinyEncoderArch,
    TinyEncoderConfig,
    TinyImageEncoder,
    check_images,
    load_tiny_encoder,
    resize_images,
    sample_meshes,
    train_tiny_encoder,
    view_info_nce,
)
from lego.encoders.train import BankConfig
from lego.scores import separation_report
from lego.styles import WarpConfig, random_style_warp

SMALL = TinyEncoderArch(channels=(8, 16, 16), groups=4, dim=16, image_size=32)


def _images(b: int = 3, h: int = 32, w: int = 32, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, h, w, 3, generator=torch.Generator().manual_seed(seed))


# -- the tiny CNN --------------------------------------------------------------------------------


def test_tiny_shape_protocol_and_normalized_output() -> None:
    enc = TinyImageEncoder(SMALL).eval()
    assert isinstance(enc, ImageEncoder) and isinstance(enc, EncoderModule)
    out = enc.encode(_images(5))
    assert out.shape == (5, 16) and enc.dim == 16 and enc.name == "tiny"
    assert torch.allclose(out.norm(dim=-1), torch.ones(5), atol=1e-5)
    raw = TinyImageEncoder(SMALL, normalize=False).eval().encode(_images(5))
    assert not torch.allclose(raw.norm(dim=-1), torch.ones(5), atol=1e-3)


def test_tiny_gradient_reaches_images_even_when_frozen() -> None:
    enc = TinyImageEncoder(SMALL).freeze()
    assert enc.frozen and not enc.training
    x = _images(2).requires_grad_()
    enc.encode(x)[:, 0].sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert all(p.grad is None for p in enc.parameters())
    enc.unfreeze()
    assert not enc.frozen and enc.training


def test_tiny_is_deterministic_in_eval_and_seeded_at_init() -> None:
    a, b = TinyImageEncoder(SMALL, seed=3).eval(), TinyImageEncoder(SMALL, seed=3).eval()
    x = _images(4)
    assert torch.equal(a.encode(x), a.encode(x))
    assert torch.equal(a.encode(x), b.encode(x))
    assert not torch.equal(a.encode(x), TinyImageEncoder(SMALL, seed=4).eval().encode(x))


def test_tiny_resizes_other_sizes() -> None:
    enc = TinyImageEncoder(SMALL).eval()
    for h, w in ((64, 64), (20, 20), (48, 40)):
        assert enc.encode(_images(2, h, w)).shape == (2, 16)
    # A 2x nearest upsampling of an image is close to the image after antialiased resizing back.
    x = _images(2, 32, 32)
    up = x.repeat_interleave(2, 1).repeat_interleave(2, 2)
    cos = (enc.encode(x) * enc.encode(up)).sum(-1)
    assert (cos > 0.9).all()


@pytest.mark.parametrize("bad, match", [
    (torch.rand(32, 32, 3), "B, H, W, 3"),
    (torch.rand(2, 3, 32, 32), "B, H, W, 3"),
    (torch.rand(2, 32, 32, 4), "B, H, W, 3"),
    (torch.rand(2, 32, 32, 3) * 255, r"\[0, 1\]"),
    (torch.rand(2, 32, 32, 3) - 0.5, r"\[0, 1\]"),
    ((torch.rand(2, 32, 32, 3) * 255).to(torch.uint8), "floating"),
    (torch.full((1, 8, 8, 3), float("nan")), "NaN"),
    (np.zeros((1, 8, 8, 3), np.float32), "torch.Tensor"),
])
def test_images_are_validated(bad, match) -> None:
    with pytest.raises(ValueError, match=match):
        TinyImageEncoder(SMALL).encode(bad)


def test_check_images_tolerates_rounding_overshoot() -> None:
    x = _images(1)
    x[0, 0, 0, 0] = 1.0005
    assert check_images(x) is x


def test_tiny_save_load_round_trip(tmp_path) -> None:
    enc = TinyImageEncoder(SMALL, seed=1)
    enc.set_normalization([0.9, 0.8, 0.7], [0.2, 0.3, 0.25])
    path = enc.save(tmp_path / "enc.pt", extra={"note": "x"})
    loaded = TinyImageEncoder.load(path)
    x = _images(3)
    assert torch.equal(enc.eval().encode(x), loaded.encode(x))
    assert loaded.arch == SMALL and loaded.extra == {"note": "x"}
    assert torch.equal(loaded.mean, torch.tensor([0.9, 0.8, 0.7]))
    # weights-only readable (no code in the file), and a lego checkpoint like every network's
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "lego-checkpoint-v1" and raw["kind"] == "tiny_encoder" and raw["base_id"] is None
    assert raw["net_config"] == {**SMALL.to_dict(), "normalize": True}
    assert not list(tmp_path.glob(".enc.*"))  # atomic write leaves no temp file


def test_tiny_load_rejects_garbage_and_mismatch(tmp_path) -> None:
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file at all")
    with pytest.raises(ValueError, match="not a tiny-encoder file"):
        TinyImageEncoder.load(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(ValueError, match="not a tiny-encoder file"):
        TinyImageEncoder.load(foreign)
    path = TinyImageEncoder(SMALL).save(tmp_path / "enc.pt")
    with pytest.raises(ValueError, match="arch differs"):
        TinyImageEncoder.load(path, expect_arch=TinyEncoderArch())
    # a stored arch that does not fit the stored weights
    payload = torch.load(path, weights_only=True)
    payload["net_config"]["dim"] = 32
    torch.save(payload, tmp_path / "lie.pt")
    with pytest.raises(ValueError, match=r"'head\.weight' has shape \(16, 64\), but the file's net_config implies "
                                         r"\(32, 64\)"):
        TinyImageEncoder.load(tmp_path / "lie.pt")
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["head.bias"] += 1
    torch.save(payload, tmp_path / "tampered.pt")
    with pytest.raises(ValueError, match="stored id"):
        TinyImageEncoder.load(tmp_path / "tampered.pt")
    with pytest.raises(FileNotFoundError):
        TinyImageEncoder.load(tmp_path / "missing.pt")


@pytest.mark.parametrize("arch", [SMALL, TinyEncoderArch(), TinyEncoderArch(channels=(8,), groups=2, stem_kernel=1,
                                                                             pool_grid=3, dim=5)])
def test_tiny_arch_state_shapes_match_real_encoders(arch) -> None:
    enc = TinyImageEncoder(arch)
    assert arch.state_shapes() == {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert arch.parameter_count() == sum(p.numel() for p in enc.parameters())


@pytest.mark.parametrize("overrides, match", [
    ({"channels": (8192,) * 5, "groups": 8}, r"channels\[0\] must be an integer from 1 to 2048"),
    ({"channels": (2048,) * 8, "groups": 8}, "more than the 50,000,000"),
    ({"channels": (16,) * 9, "groups": 8}, "1 to 8 layer widths"),
    ({"channels": ()}, "1 to 8 layer widths"),
    ({"channels": (12, 16)}, "multiples of groups=8"),
    ({"image_size": 4}, "image_size must be an integer from 8"),
    ({"image_size": 128.0}, "image_size must be an integer"),
    ({"dim": True}, "dim must be an integer"),
    ({"stem_kernel": 4}, "stem_kernel must be odd"),
    ({"pool_grid": 0}, "pool_grid"),
])
def test_tiny_arch_is_bounded(overrides, match) -> None:
    with pytest.raises(ValueError, match=match):
        TinyEncoderArch(**overrides)


def test_load_tiny_encoder_missing_says_how_to_make_it(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="lego train-encoder"):
        load_tiny_encoder(tmp_path / "nope.pt")


def test_resize_images_matches_center_crop_geometry() -> None:
    x = torch.arange(2 * 3 * 40 * 60, dtype=torch.float32).reshape(2, 3, 40, 60)
    assert resize_images(x, (20, 20)).shape == (2, 3, 20, 20)
    assert resize_images(x, (20, 20), resize_mode="longest").shape == (2, 3, 20, 20)
    assert resize_images(x, (20, 30), resize_mode="squash").shape == (2, 3, 20, 30)
    assert resize_images(x, (40, 60)) is x
    with pytest.raises(ValueError, match="resize_mode"):
        resize_images(x, (20, 20), resize_mode="crop")


# -- warps, loss and the training loop (on a cheap stand-in rig) ----------------------------------


class SplatRig:
    """A cheap stand-in for the hierarchical rig: orthographic vertex splats of two views,
    shifted by a random jitter; images ``(B, V, 32, 32, 3)`` in [0, 1]."""

    n_views = 2
    view_names = ["front", "side"]

    def render(self, verts: torch.Tensor, faces: torch.Tensor, generator: torch.Generator | None = None):
        b, n, _ = verts.shape
        shift = (torch.rand(2, generator=generator) - 0.5) * 0.01
        out = []
        for cols in ((0, 1), (2, 1)):
            uv = verts[..., list(cols)] + shift
            ij = ((uv + 0.2) / 0.4 * 31).round().long().clamp(0, 31)
            flat = ij[..., 1] * 32 + ij[..., 0]
            img = torch.zeros(b, 32 * 32).scatter_add_(1, flat, torch.ones(b, n))
            out.append((img / img.amax(1, keepdim=True)).reshape(b, 32, 32, 1).expand(-1, -1, -1, 3))
        return torch.stack(out, 1)


def test_random_style_warp_is_smooth_local_and_seeded(head) -> None:
    verts = head.v_template[None].repeat(4, 1, 1)
    w1 = random_style_warp(head, verts, torch.Generator().manual_seed(5))
    w2 = random_style_warp(head, verts, torch.Generator().manual_seed(5))
    assert torch.equal(w1, w2)
    disp = (w1 - verts).norm(dim=-1)  # (4, N) meters
    assert (disp.amax(1) > 0.003).all(), "every mesh should get a visible warp"
    assert disp.amax() < 0.06
    assert not torch.allclose(w1[0], w1[1]), "each mesh gets its own warp"
    neck = head.regions["neck"]
    low = neck[head.v_template[neck, 1] < head.v_template[:, 1].min() + 0.03]
    assert disp[:, low].amax() < 0.005, "the bottom of the neck stays put"


def test_sample_meshes_layout(head) -> None:
    verts, ident = sample_meshes(head, 3, 2, torch.Generator().manual_seed(0))
    assert verts.shape == (9, head.n_verts, 3)
    assert ident.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert not torch.allclose(verts[0], verts[1]) and not torch.allclose(verts[0], verts[3])


def test_view_info_nce_is_low_for_perfect_embeddings() -> None:
    m, v, d = 6, 2, 8
    base = torch.nn.functional.normalize(torch.eye(d)[:m], dim=-1)
    emb = base[:, None, None].expand(m, 2, v, d)
    loss, acc = view_info_nce(emb, 0.05)
    assert acc == 1.0 and loss < 1e-3
    shuffled = emb.clone()
    shuffled[:, 1] = base.roll(1, 0)[:, None]
    loss2, acc2 = view_info_nce(shuffled, 0.05)
    assert acc2 == 0.0 and loss2 > 5


def test_train_tiny_encoder_smoke_is_reproducible(head, tmp_path) -> None:
    cfg = TinyEncoderConfig.preset("smoke", steps=4, arch=SMALL)
    h1 = train_tiny_encoder(head, SplatRig(), cfg, tmp_path / "a.pt", progress=False)
    h2 = train_tiny_encoder(head, SplatRig(), cfg, tmp_path / "b.pt", progress=False)
    assert set(h1) >= {"step", "loss", "acc", "lr", "render_seconds", "train_seconds"}
    assert h1["step"] == [0, 1, 2, 3] and all(np.isfinite(h1["loss"]))
    assert h1["loss"] == h2["loss"]
    a, b = TinyImageEncoder.load(tmp_path / "a.pt"), TinyImageEncoder.load(tmp_path / "b.pt")
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert TinyEncoderConfig.from_dict(a.extra["train_config"]) == cfg
    assert a.extra["views"] == ["front", "side"]
    assert not torch.equal(a.mean, torch.full((3,), 0.5)), "normalization comes from the renders"


def test_train_config_round_trip_and_validation() -> None:
    cfg = TinyEncoderConfig.preset("tiny")
    assert cfg == TinyEncoderConfig()
    assert TinyEncoderConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert WarpConfig.from_dict(cfg.bank.warp.to_dict()) == cfg.bank.warp
    with pytest.raises(ValueError):
        TinyEncoderConfig(batch_identities=1, bank=BankConfig(warps=0))
    with pytest.raises(ValueError, match="gain"):
        WarpConfig(gain=(-1.5, 0.5))
    with pytest.raises(ValueError, match="radius"):
        WarpConfig(radius=(0.0, 0.01))
    with pytest.raises(ValueError, match="jitters"):
        BankConfig(jitters=1)
    with pytest.raises(ValueError, match="unknown preset"):
        TinyEncoderConfig.preset("huge")


# -- the shipped tiny encoder --------------------------------------------------------------------


@pytest.fixture(scope="module")
def shipped_report(head) -> dict[str, float]:
    from lego.render import HierarchicalRig

    if not head_files("tiny").encoder_path.is_file():
        pytest.fail(f"{head_files('tiny').encoder_path} is missing: run `lego train-encoder` (it ships with the repo)")
    enc = load_encoder()
    rig = HierarchicalRig.default(head, image_size=enc.arch.image_size)
    # Faces, warps and jitters drawn from seeds the training never used.
    return separation_report(enc, head, rig, identities=6, seed=2024,
                             styles=("cartoon", "goblin", "ogre", "alien", "elf"))


def test_shipped_encoder_loads_small_and_frozen() -> None:
    enc = load_encoder()
    assert enc.frozen and not enc.training and enc.dim == 128
    assert head_files("tiny").encoder_path.stat().st_size < 5 * 2**20
    assert enc.encode(_images(2, 128, 128)).shape == (2, 128)
    assert enc.extra["train_config"] == TinyEncoderConfig.preset("tiny").to_dict()


def test_shipped_encoder_backpropagates_through_the_rig_into_vertices(head) -> None:
    from lego.render import HierarchicalRig

    enc = load_encoder()
    rig = HierarchicalRig.default(head, image_size=enc.arch.image_size)
    verts = head.v_template[None].clone().requires_grad_()
    images = rig.render(verts, head.faces, generator=torch.Generator().manual_seed(0))  # (1, V, H, W, 3)
    target = enc.encode(rig.render(head.v_template[None] * 1.05, head.faces)[0]).detach()
    loss = (enc.encode(images[0]) - target).square().sum()
    loss.backward()
    assert verts.grad is not None and torch.isfinite(verts.grad).all() and verts.grad.abs().sum() > 0


# The shipped file gives same_mesh 0.93, other_identity 0.25, warp_vs_own 0.77, style_vs_own
# 0.70, retrieval 0.79 (per view) and 1.0 (all views) here; the margins leave room for a retrain.


def test_shipped_encoder_separates_identities(shipped_report) -> None:
    r = shipped_report
    # Same face under two rig jitters (camera and light) vs two different faces.
    assert r["same_mesh"] > 0.88, r
    assert r["same_mesh"] - r["other_identity"] > 0.5, r


def test_shipped_encoder_notices_style_warps(shipped_report) -> None:
    r = shipped_report
    # A warped head against its own unwarped identity is further than that identity re-rendered,
    # for the random training-style warps and for the named styles it never saw.
    assert r["same_mesh"] - r["warp_vs_own"] > 0.1, r
    assert r["same_mesh"] - r["style_vs_own"] > 0.12, r
    assert r["warp_vs_own"] > r["other_identity"], "a warp is a smaller change than another identity"
    # Nearest-neighbour retrieval of the same mesh under the other jitter (among the other faces
    # and their warped and stylized siblings); per view a local warp can be out of sight.
    assert r["retrieval"] > 0.6, r
    assert r["retrieval_all_views"] > 0.9, r


# -- open_clip ------------------------------------------------------------------------------------

def test_open_clip_local_checkpoint_round_trip(tiny_clip) -> None:
    name, ckpt, _ = tiny_clip
    a = OpenCLIPEncoder(name, pretrained=ckpt, device="cpu")
    b = OpenCLIPEncoder(name, pretrained=str(ckpt), device="cpu")
    assert isinstance(a, ImageEncoder) and a.dim == 16 and a.image_size == (64, 64) and a.frozen
    x = _images(3, 100, 80)
    ea, eb = a.encode(x), b.encode(x)
    assert ea.shape == (3, 16) and torch.equal(ea, eb)
    assert torch.allclose(ea.norm(dim=-1), torch.ones(3), atol=1e-5)
    raw = OpenCLIPEncoder(name, pretrained=ckpt, device="cpu", normalize=False).encode(x)
    assert torch.allclose(torch.nn.functional.normalize(raw, dim=-1), ea, atol=1e-5)
    # different weights give different embeddings: the checkpoint was really loaded
    rand = OpenCLIPEncoder(name, pretrained=None, device="cpu").encode(x)
    assert not torch.allclose(rand, ea, atol=1e-3)


def test_open_clip_gradient_reaches_images(tiny_clip) -> None:
    name, ckpt, _ = tiny_clip
    enc = OpenCLIPEncoder(name, pretrained=ckpt, device="cpu")
    x = _images(2, 48, 48).requires_grad_()
    enc.encode(x).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is None for p in enc.parameters())


@pytest.mark.parametrize("h, w", [(100, 80), (64, 64), (40, 50), (224, 224)])
def test_open_clip_preprocess_matches_open_clip_transform(tiny_clip, open_clip, h, w) -> None:
    from PIL import Image

    name, ckpt, _ = tiny_clip
    enc = OpenCLIPEncoder(name, pretrained=ckpt, device="cpu")
    assert tuple(enc.mean.tolist()) == pytest.approx(open_clip.OPENAI_DATASET_MEAN)
    assert tuple(enc.std.tolist()) == pytest.approx(open_clip.OPENAI_DATASET_STD)
    _, _, transform = open_clip.create_model_and_transforms(name, pretrained=str(ckpt))  # its inference preprocess
    rng = np.random.default_rng(h * w)
    # Smooth content: PIL rounds and clips to uint8 between its two separable passes, which
    # only matters where the filters ring (noise); on band-limited images the two agree to
    # about one uint8 step (1/255/std = 0.015 in normalized units).
    small = rng.integers(0, 256, (h // 8 + 2, w // 8 + 2, 3), dtype=np.uint8)
    img = Image.fromarray(small).resize((w, h), Image.BILINEAR)
    ref = transform(img)  # (3, 64, 64)
    ours = enc.preprocess(torch.from_numpy(np.array(img)).float()[None] / 255)[0]
    assert ours.shape == ref.shape == (3, 64, 64)
    err = (ours - ref).abs()
    assert err.mean() < 0.006 and err.max() < 0.03, (float(err.mean()), float(err.max()))
    # and the embeddings of the two inputs agree
    with torch.no_grad():
        e_ref = torch.nn.functional.normalize(enc.clip.encode_image(ref[None]), dim=-1)
    assert float((e_ref * enc.encode(torch.from_numpy(np.array(img)).float()[None] / 255)).sum()) > 0.999


def test_open_clip_mean_std_override(tiny_clip) -> None:
    name, ckpt, _ = tiny_clip
    enc = OpenCLIPEncoder(name, pretrained=ckpt, device="cpu", image_mean=(0.5, 0.5, 0.5), image_std=0.5)
    x = torch.full((1, 64, 64, 3), 0.75)
    assert torch.allclose(enc.preprocess(x), torch.full((1, 3, 64, 64), 0.5))


def test_open_clip_model_config_argument(open_clip, tmp_path) -> None:
    cfg_path = tmp_path / "lego-test-tiny-vit-arg.json"
    cfg_path.write_text(json.dumps({**TINY_CLIP, "embed_dim": 8}))
    enc = OpenCLIPEncoder("lego-test-tiny-vit-arg", model_config=cfg_path, device="cpu")
    assert enc.dim == 8 and enc.encode(_images(1)).shape == (1, 8)


def test_open_clip_encode_text(tiny_clip) -> None:
    name, ckpt, _ = tiny_clip
    enc = OpenCLIPEncoder(name, pretrained=ckpt, device="cpu")
    t = enc.encode_text(["a goblin", "an elf"])
    assert t.shape == (2, 16) and not torch.allclose(t[0], t[1])


def test_open_clip_refuses_downloads_without_permission(open_clip, tmp_path) -> None:
    with pytest.raises(ValueError, match="allow_network=True"):
        OpenCLIPEncoder("ViT-B-32", pretrained="openai")
    with pytest.raises(ValueError, match="allow_network=True"):
        OpenCLIPEncoder("ViT-B-32", pretrained="laion2b_s34b_b79k")
    with pytest.raises(ValueError, match="allow_network=True"):
        OpenCLIPEncoder("hf-hub:laion/CLIP-ViT-B-32-laion2B-s34B-b79K")
    with pytest.raises(ValueError, match="neither a file nor a known open_clip tag"):
        OpenCLIPEncoder("ViT-B-32", pretrained="no-such-tag")
    with pytest.raises(FileNotFoundError):
        OpenCLIPEncoder("ViT-B-32", pretrained=tmp_path / "missing.pt")


def test_open_clip_missing_gives_install_hint(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "open_clip", None)  # makes `import open_clip` raise ImportError
    with pytest.raises(ImportError, match="torchvision==0.29.1"):
        OpenCLIPEncoder("ViT-B-32")
