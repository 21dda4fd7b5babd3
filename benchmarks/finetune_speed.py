"""Speed of one fine-tuning step on this machine, and where its time goes.

    python benchmarks/finetune_speed.py [--image-size 64] [--samples 2] [--repeats 5] [--train hyper_bias]

One step of ``lego.finetune`` renders ``3 + 2K`` meshes (M_S, M_T, D_T(z_ref),
K x D_S(z_samp), K x D_T(z_samp)) from every rig view, encodes every render,
adds L_style's extra D_T pass and back-propagates the total. Printed: the whole
step (``compute_losses`` + backward + Adam), and its parts measured alone:
the D_T/D_S forward passes, the rig's rasterization, the encoder. Each figure is
the best of ``repeats`` runs; on a shared machine raise it.
"""

from __future__ import annotations

import argparse
import copy

import torch
from timing import best_of  # benchmarks/timing.py, beside this script

from lego.assets import head_files, load_encoder, load_exemplar, load_model
from lego.checkpoints import load_network
from lego.finetune import compute_losses, trainable_parameters
from lego.losses import LossWeights
from lego.render import HierarchicalRig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--samples", type=int, default=2, help="K, sampled latents per step")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--train", default="hyper_bias")
    args = parser.parse_args()
    model = load_model("tiny")
    ds, _ = load_network(head_files("tiny").ds_path())
    for p in ds.parameters():
        p.requires_grad_(False)
    encoder = load_encoder()
    rig = HierarchicalRig.default(model, image_size=args.image_size)
    ex = load_exemplar("goblin")
    dt = copy.deepcopy(ds)
    params = trainable_parameters(dt, args.train)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=1e-5)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        z_ref = ds.encode(ex.shape, ex.expression)
        z_samp = ds.encode(*model.sample_coefficients(args.samples, generator=g))
    weights = LossWeights.tiny()

    def step() -> None:
        losses = compute_losses(ds, dt, z_ref, z_samp, ex.source, ex.target, model, rig, encoder, weights,
                                generator=torch.Generator().manual_seed(1))
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        opt.step()

    meshes = torch.stack([ex.source] + [ex.target] * (2 + 2 * args.samples))  # as many as a step renders

    def nets() -> None:
        with torch.no_grad():
            dt.deform_template(model, torch.cat([z_ref, z_samp, z_samp]))

    def rasterize() -> None:
        with torch.no_grad():
            rig.render(meshes, model.faces, generator=torch.Generator().manual_seed(1), shared_jitter=True)

    with torch.no_grad():
        images = rig.render(meshes, model.faces)
    flat = images.reshape(-1, *images.shape[2:])

    def encode() -> None:
        with torch.no_grad():
            encoder.encode(flat)

    n_img = flat.shape[0]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {len(meshes)} meshes x {rig.n_views} views "
          f"= {n_img} renders of {args.image_size} px; training {sum(p.numel() for p in params)} parameters ({args.train})")
    total = best_of(step, args.repeats)
    print(f"full step (losses + backward + Adam): {total * 1000:7.1f} ms  -> 300 steps in about {300 * total:.0f} s")
    print(f"  D_T forward, {1 + 2 * args.samples} latents:      {best_of(nets, args.repeats) * 1000:7.1f} ms (no grad)")
    print(f"  rig rasterization, {n_img} renders: {best_of(rasterize, args.repeats) * 1000:7.1f} ms (no grad)")
    print(f"  encoder, {n_img} images:            {best_of(encode, args.repeats) * 1000:7.1f} ms (no grad)")


if __name__ == "__main__":
    main()
