"""Training the tiny encoder: the render bank, InfoNCE across rig jitters, the schedule.

``train_tiny_encoder`` renders random faces of the morphable model (and random
style warps of them, ``lego.styles.random_style_warp``) through the rig of
``lego.render`` once, into a bank, then trains ``TinyImageEncoder`` on batches
drawn from it with a contrastive objective (``view_info_nce``) that makes both
identity changes and non-linear "shape style" warps move the embedding while
camera/light jitter does not. ``TinyEncoderConfig`` is the schedule (the
``tiny`` preset made the shipped file). How well a trained encoder separates
what it should is ``lego.scores.separation_report``.

Every random draw comes from the project's per-step generator
(``lego.utils.step_generator``), and the learning rate follows the shared
``lego.utils.warmup_cosine_lr``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from os import PathLike
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm.auto import tqdm

from lego.encoders.tiny import TinyEncoderArch, TinyImageEncoder
from lego.morphable import MorphableModel
from lego.styles import WarpConfig, random_style_warp
from lego.utils import config_from_dict, config_to_dict, step_generator, warmup_cosine_lr

__all__ = [
    "BankConfig",
    "TinyEncoderConfig", "sample_meshes", "render_jitters", "render_pairs", "view_info_nce", "render_bank",
    "train_tiny_encoder",
]

# Independent random streams per step: 0 the bank's meshes, 1..bank_jitters its jitters (rendering
# chunk `step`), _BATCH_STREAM the training batch of `step`.
_STREAMS, _BATCH_STREAM = 16, 9


@dataclass(frozen=True)
class BankConfig:
    """The render bank the tiny encoder trains on, rendered once (rendering costs far more than a step).

    ``identities`` random faces (beta ~ N(0, shape_std), psi ~ N(0, expression_std), expression
    zeroed with probability ``neutral_prob``), each with ``warps`` randomly warped copies
    (``warp``), every mesh rendered from every rig view under ``jitters`` independent rig
    jitters (camera and light), ``render_batch`` identities per render call.
    """

    identities: int = 128
    warps: int = 1
    jitters: int = 2
    render_batch: int = 8
    shape_std: float = 1.0
    expression_std: float = 1.0
    neutral_prob: float = 0.3
    warp: WarpConfig = field(default_factory=WarpConfig)

    def __post_init__(self) -> None:
        if min(self.identities, self.render_batch) < 1 or self.warps < 0:
            raise ValueError("the bank's identities and render_batch must be >= 1 and its warps >= 0")
        if not 2 <= self.jitters < _BATCH_STREAM:  # jitter streams 1..jitters stay off the batch's
            raise ValueError(f"the bank's jitters must be from 2 (positives are two jitters of a mesh) to "
                             f"{_BATCH_STREAM - 1}, got {self.jitters}")


@dataclass(frozen=True)
class TinyEncoderConfig:
    """Training schedule of the tiny encoder. ``preset("tiny")`` is the default (the shipped file).

    Training draws batches from a ``bank`` of renders (:class:`BankConfig`). A step takes
    ``batch_identities`` faces with all their copies, two jitters of each, and
    ``views_per_step`` random views, shifts each image by up to ``shift_px`` pixels and
    scales its brightness by up to ``brightness``, and applies InfoNCE within each view: the
    positive of a render is the same mesh under the other jitter, the negatives every other
    mesh (other identities, and the warped/unwarped siblings of the same face).
    """

    steps: int = 240
    bank: BankConfig = field(default_factory=BankConfig)
    batch_identities: int = 16
    views_per_step: int = 3
    lr: float = 3e-3
    lr_final: float = 5e-5
    warmup_steps: int = 15
    weight_decay: float = 1e-4
    temperature: float = 0.05
    shift_px: int = 4
    brightness: float = 0.1
    arch: TinyEncoderArch = field(default_factory=TinyEncoderArch)
    seed: int = 0
    log_every: int = 5

    def __post_init__(self) -> None:
        if min(self.steps, self.batch_identities, self.views_per_step) < 1:
            raise ValueError("steps, batch_identities and views_per_step must be >= 1")
        if self.shift_px < 0 or not 0 <= self.brightness < 1:
            raise ValueError("shift_px must be >= 0, brightness in [0, 1)")
        if self.batch_identities > self.bank.identities:
            raise ValueError("batch_identities cannot exceed the bank's identities")
        if self.batch_identities * (1 + self.bank.warps) < 2:
            raise ValueError("a step needs at least two meshes (batch_identities * (1 + the bank's warps) >= 2)")
        if not (self.lr > 0 and self.lr_final > 0 and self.temperature > 0):
            raise ValueError("lr, lr_final and temperature must be positive")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TinyEncoderConfig:
        """``tiny``: the shipped encoder (a few minutes on 2 CPU cores); ``smoke``: seconds, for tests."""
        presets: dict[str, dict[str, Any]] = {
            "tiny": dict(),
            "smoke": dict(steps=3, bank=BankConfig(identities=3), batch_identities=2, views_per_step=2,
                          warmup_steps=1, log_every=1, arch=TinyEncoderArch(channels=(8, 16, 16), groups=4, dim=16)),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
        return cls(**{**presets[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TinyEncoderConfig:
        return config_from_dict(cls, d)

    def lr_at(self, step: int) -> float:
        """Linear warm-up, then cosine decay from ``lr`` to ``lr_final``."""
        return warmup_cosine_lr(step, self.steps, self.warmup_steps, self.lr, self.lr_final)


def sample_meshes(model: MorphableModel, identities: int, warps: int, generator: torch.Generator, *,
                  shape_std: float = 1.0, expression_std: float = 1.0, neutral_prob: float = 0.0,
                  warp: WarpConfig = WarpConfig()) -> tuple[Tensor, Tensor]:
    """Random faces and warped copies of them: the training (and test) meshes.

    Returns:
        ``verts (identities * (1 + warps), N, 3)`` meters, ordered identity-major
        (``[id0, id0 warp1, ..., id1, ...]``), and ``identity (M,)`` the index of
        the face each mesh came from.
    """
    g = generator
    beta, psi = model.sample_coefficients(identities, shape_std=shape_std, expression_std=expression_std,
                                          generator=g)
    dev = model.v_template.device
    neutral = (torch.rand(identities, 1, generator=g) >= neutral_prob).float()
    with torch.no_grad():
        base = model(beta, psi * neutral.to(dev))  # (I, N, 3)
        if warps:
            rep = base.repeat_interleave(warps, 0)
            warped = random_style_warp(model, rep, g, warp).reshape(identities, warps, *base.shape[1:])
            verts = torch.cat([base[:, None], warped], 1).reshape(-1, *base.shape[1:])
        else:
            verts = base
    identity = torch.arange(identities).repeat_interleave(1 + warps)
    return verts, identity


def render_jitters(rig, verts: Tensor, faces: Tensor, generators: Sequence[torch.Generator]) -> Tensor:
    """Render every mesh once per generator (independent rig jitters): ``(M, R, V, H, W, 3)``."""
    with torch.no_grad():
        return torch.stack([rig.render(verts, faces, generator=g) for g in generators], 1)


def render_pairs(rig, verts: Tensor, faces: Tensor, g1: torch.Generator, g2: torch.Generator) -> Tensor:
    """Render every mesh under two independent rig jitters: ``(M, 2, V, H, W, 3)``."""
    return render_jitters(rig, verts, faces, (g1, g2))


def view_info_nce(emb: Tensor, temperature: float) -> tuple[Tensor, Tensor]:
    """InfoNCE within each view over two renders per mesh.

    Args:
        emb: ``(M, 2, V, D)`` L2-normalized embeddings of M meshes, two jitters, V views.
    Returns:
        the loss (mean over renders and views) and the top-1 accuracy (the other
        jitter of the same mesh is the nearest render of that view).
    """
    m, r, v, _ = emb.shape
    if r != 2:
        raise ValueError(f"view_info_nce needs exactly two renders per mesh, got {r}")
    z = emb.permute(2, 0, 1, 3).reshape(v, m * r, -1)  # (V, 2M, D), mesh-major
    logits = z @ z.transpose(1, 2) / temperature
    eye = torch.eye(m * r, dtype=torch.bool, device=emb.device)
    logits = logits.masked_fill(eye, float("-inf"))
    target = torch.arange(m * r, device=emb.device) ^ 1  # the other jitter: 2i <-> 2i+1
    loss = F.cross_entropy(logits.reshape(v * m * r, -1), target.repeat(v))
    acc = (logits.argmax(-1) == target).float().mean()
    return loss, acc


def _generator(seed: int, step: int, stream: int) -> torch.Generator:
    """Per-step, per-stream generators: a run is reproducible and any step can be replayed.

    ``step_generator`` over an interleaved step axis: stream ``s`` of step ``t`` is step
    ``16 t + s`` of seed ``16 seed``, whose seed value ``(seed * 1_000_003 + t) * 16 + s``
    is the one the shipped encoder was trained with.
    """
    return step_generator(_STREAMS * seed, _STREAMS * step + stream)


def render_bank(model: MorphableModel, rig, config: TinyEncoderConfig, progress: bool = False) -> tuple[Tensor, Tensor]:
    """The training bank: ``images (M, R, V, H, W, 3)`` uint8 and ``identity (M,)``.

    ``M = bank.identities * (1 + bank.warps)`` meshes, ``R = bank.jitters``. Stored as
    uint8 (a quarter of float32's memory; 1/255 is far below what the encoder resolves).
    """
    bank = config.bank
    verts, identity = sample_meshes(model, bank.identities, bank.warps, _generator(config.seed, 0, 0),
                                    shape_std=bank.shape_std, expression_std=bank.expression_std,
                                    neutral_prob=bank.neutral_prob, warp=bank.warp)
    chunks = []
    per = bank.render_batch * (1 + bank.warps)  # whole identities per chunk
    for c, i in enumerate(tqdm(range(0, len(verts), per), desc="render encoder bank", disable=not progress,
                               leave=False)):
        gens = [_generator(config.seed, c, 1 + r) for r in range(bank.jitters)]
        imgs = render_jitters(rig, verts[i:i + per], model.faces, gens)
        chunks.append((imgs.clamp(0, 1) * 255).round().to(torch.uint8))
    return torch.cat(chunks, 0), identity


def _augment(images: Tensor, shift_px: int, brightness: float, g: torch.Generator) -> Tensor:
    """Random integer shifts (edge-replicated) and brightness scaling of ``(B, H, W, 3)`` in [0, 1]."""
    b, h, w, _ = images.shape
    if shift_px:
        x = F.pad(images.permute(0, 3, 1, 2), (shift_px,) * 4, mode="replicate")
        off = torch.randint(0, 2 * shift_px + 1, (b, 2), generator=g).tolist()
        images = torch.stack([x[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(off)]).permute(0, 2, 3, 1)
    if brightness:
        scale = 1 + brightness * (2 * torch.rand(b, 1, 1, 1, generator=g) - 1)
        images = (images * scale).clamp(0, 1)
    return images


def _draw_batch(bank: Tensor, config: TinyEncoderConfig, step: int) -> Tensor:
    """Step ``step``'s augmented images ``(M, 2, K, H, W, 3)`` in [0, 1] from the uint8 bank:
    ``batch_identities`` faces with all their warps, two distinct jitters, ``K`` random views."""
    g = _generator(config.seed, step, _BATCH_STREAM)
    r_bank, n_views = bank.shape[1:3]
    per_id = 1 + config.bank.warps
    ids = torch.randperm(config.bank.identities, generator=g)[:config.batch_identities]
    meshes = (ids[:, None] * per_id + torch.arange(per_id)).reshape(-1)  # each face with its warps
    jit = torch.argsort(torch.rand(len(meshes), r_bank, generator=g), 1)[:, :2]  # two distinct jitters
    views = torch.randperm(n_views, generator=g)[:min(config.views_per_step, n_views)]
    imgs = bank[meshes[:, None, None], jit[:, :, None], views[None, None, :]]
    x = _augment(imgs.reshape(-1, *imgs.shape[3:]).float() / 255, config.shift_px, config.brightness, g)
    return x.reshape(imgs.shape)


def train_tiny_encoder(model: MorphableModel, rig, config: TinyEncoderConfig = TinyEncoderConfig(),
                       out_path: str | PathLike | None = None, progress: bool = True, *,
                       encoder: TinyImageEncoder | None = None) -> dict[str, Any]:
    """Train a ``TinyImageEncoder`` on rig renders of the morphable model; write it to ``out_path``.

    Seeded and reproducible: every random draw comes from per-step generators, so
    two runs with one config, torch build and ``lego.render`` give the same
    weights on CPU. About 5 minutes on 2 CPU cores for the ``tiny`` preset
    (bank rendering 30-60 s, 240 steps of about 1 s).

    Args:
        model: the ``MorphableModel`` whose random faces (and random warps of them) are rendered.
        rig: ``lego.render.HierarchicalRig`` (or anything with ``render(verts, faces,
            generator=) -> (B, V, H, W, 3)``, ``n_views`` and ``view_names``); its
            image size should be the encoder's ``arch.image_size``.
        config: the schedule; its ``arch`` sizes the encoder.
        out_path: where to save the trained encoder (atomic; the file carries the
            config and the history). ``None``: do not save.
        progress: show ``tqdm.auto`` bars (bank rendering, then training).
        encoder: train this encoder in place instead of a fresh one (its arch is used).
    Returns:
        ``{"step", "loss", "acc", "lr"}`` lists (``acc``: top-1 retrieval of the
        same mesh's other jitter among all renders of that view in the batch),
        ``"render_seconds"`` and ``"train_seconds"`` wall times.
    """
    enc = encoder if encoder is not None else TinyImageEncoder(config.arch, seed=config.seed)
    device = enc.device
    t0 = time.perf_counter()
    bank, _ = render_bank(model, rig, config, progress)
    render_seconds = time.perf_counter() - t0
    # Normalize with the statistics of the renders the encoder will see (mostly background).
    px = bank[:, :, :, ::4, ::4].reshape(-1, 3).float() / 255
    enc.set_normalization(px.mean(0), px.std(0).clamp_min(1e-3))
    enc.unfreeze()
    opt = torch.optim.AdamW(enc.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: dict[str, Any] = {"step": [], "loss": [], "acc": [], "lr": []}
    t1 = time.perf_counter()
    bar = tqdm(range(config.steps), desc="train tiny encoder", disable=not progress, leave=False)
    for step in bar:
        x = _draw_batch(bank, config, step)  # (M, 2, K, H, W, 3)
        m, r, v = x.shape[:3]
        emb = F.normalize(enc.embed(x.reshape(-1, *x.shape[3:]).to(device)).reshape(m, r, v, -1), dim=-1)
        loss, acc = view_info_nce(emb, config.temperature)
        for group in opt.param_groups:
            group["lr"] = config.lr_at(step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % config.log_every == 0 or step == config.steps - 1:
            history["step"].append(step)
            history["loss"].append(float(loss.detach()))
            history["acc"].append(float(acc))
            history["lr"].append(config.lr_at(step))
            bar.set_postfix(loss=f"{history['loss'][-1]:.3f}", acc=f"{history['acc'][-1]:.2f}")
    enc.eval()
    history["render_seconds"] = render_seconds
    history["train_seconds"] = time.perf_counter() - t1
    if out_path is not None:
        extra = {"train_config": config.to_dict(), "history": dict(history),
                 "model": str(getattr(model, "name", "model")), "views": [str(v) for v in getattr(rig, "view_names", [])],
                 "render_size": int(bank.shape[-2]), "bank_images": int(bank[..., 0, 0, 0].numel())}
        enc.save(out_path, extra=extra)
    return history
