"""Speed of the image encoders on this machine: forward, and forward + backward to the images.

    python benchmarks/encoder_speed.py [--batch 40] [--repeats 7] [--clip MODEL_NAME]

Times the tiny encoder (the architecture of the shipped file) on ``batch``
images of 128x128 (the rig's renders: 4 meshes x 10 views is 40), in eval mode
and frozen as during fine-tuning: forward under ``no_grad``, and forward +
backward of a scalar loss to the *images* (the gradient fine-tuning sends into
the mesh). Also prints the convolution FLOP count, the achieved GFLOP/s and a
dense matmul's GFLOP/s on the same CPU as the roof. ``--clip NAME`` adds an
``OpenCLIPEncoder`` with random weights of that open_clip architecture (needs
open_clip; nothing is downloaded). Each figure is the best of ``repeats`` runs:
on a shared machine raise it so that one run falls in a quiet moment.
"""

from __future__ import annotations

import argparse

import torch
from timing import best_of  # benchmarks/timing.py, beside this script
from torch import nn

from lego.assets import head_files
from lego.encoders import TinyImageEncoder

REPEATS = 7


def conv_flops(enc: nn.Module, image_size: int, batch: int) -> float:
    """Forward FLOPs (2 per multiply-add) of the convolutions and linear layers."""
    total, size = 0.0, image_size
    for m in enc.modules():
        if isinstance(m, nn.Conv2d):
            size = (size + 2 * m.padding[0] - m.kernel_size[0]) // m.stride[0] + 1
            total += 2 * m.in_channels * m.out_channels * m.kernel_size[0] * m.kernel_size[1] * size * size
        elif isinstance(m, nn.Linear):
            total += 2 * m.in_features * m.out_features
    return total * batch


def time_encoder(enc, images: torch.Tensor) -> tuple[float, float]:
    with torch.no_grad():
        fwd = best_of(lambda: enc.encode(images), REPEATS)

    def fwd_bwd() -> None:
        x = images.detach().requires_grad_()
        enc.encode(x).square().sum().backward()

    return fwd, best_of(fwd_bwd, REPEATS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=7, help="best of this many runs per figure")
    ap.add_argument("--clip", default=None, help="also time this open_clip architecture (random weights)")
    args = ap.parse_args()
    global REPEATS
    REPEATS = max(1, args.repeats)

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    a = torch.randn(2048, 2048)
    t = best_of(lambda: a @ a, REPEATS)
    roof = 2 * 2048**3 / t / 1e9
    print(f"dense 2048^2 matmul: {roof:.1f} GFLOP/s (the roof)")

    if head_files("tiny").encoder_path.is_file():
        enc = TinyImageEncoder.load(head_files("tiny").encoder_path).freeze()
        label = f"shipped {head_files('tiny').encoder_path.name}"
    else:
        enc = TinyImageEncoder().freeze()
        label = "untrained (no shipped file)"
    n = sum(p.numel() for p in enc.parameters())
    images = torch.rand(args.batch, 128, 128, 3, generator=torch.Generator().manual_seed(0))
    fwd, fb = time_encoder(enc, images)
    flops = conv_flops(enc, enc.arch.image_size, args.batch)
    print(f"tiny encoder ({label}, {n / 1e6:.2f} M params, {flops / 1e9:.2f} GFLOP forward for {args.batch} images):")
    print(f"  forward         {args.batch} x 128x128: {fwd * 1000:7.1f} ms  ({flops / fwd / 1e9:5.1f} GFLOP/s, "
          f"{flops / fwd / 1e9 / roof:.0%} of the roof)")
    print(f"  forward+backward {args.batch} x 128x128: {fb * 1000:7.1f} ms  (gradient to the images, weights frozen)")
    for size in (64, 256):
        other = torch.rand(args.batch, size, size, 3)
        f2, _ = time_encoder(enc, other)
        print(f"  forward         {args.batch} x {size}x{size} (resized to 128): {f2 * 1000:7.1f} ms")

    if args.clip:
        from lego.encoders import OpenCLIPEncoder

        clip = OpenCLIPEncoder(args.clip, pretrained=None, device="cpu")
        fwd, fb = time_encoder(clip, images)
        print(f"open_clip {args.clip} (random weights, input {clip.image_size}):")
        print(f"  forward          {args.batch} x 128x128: {fwd * 1000:7.1f} ms")
        print(f"  forward+backward {args.batch} x 128x128: {fb * 1000:7.1f} ms")


if __name__ == "__main__":
    main()
