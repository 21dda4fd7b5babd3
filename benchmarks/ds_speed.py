"""Speed of D_S on this machine: a pretraining step, and inference at the template's vertices.

    python benchmarks/ds_speed.py

Prints the tiny preset's pretraining step time, then the time to deform the
template's vertices for 1 and for 64 latent codes (tiny and paper presets),
with the FLOP count of the deformation MLP at that vertex count, the achieved
GFLOP/s and a dense matmul's GFLOP/s on the same CPU as the roof to compare with.
"""

from __future__ import annotations

import time

import torch
from timing import best_of  # benchmarks/timing.py, beside this script

from lego.assets import load_model
from lego.nets import SurfaceDeformationNetwork
from lego.pretrain import PretrainConfig, pretrain


def mlp_flops(net: SurfaceDeformationNetwork, n_points: int, n_codes: int) -> tuple[float, float]:
    """(SIREN FLOPs over all points and codes, hypernetwork FLOPs over the codes): 2 per multiply-add."""
    siren = sum(o * i for o, i in net.deform.shapes) * 2 * n_points * n_codes
    hyper = 0
    for m in net.deform.modules():
        if isinstance(m, torch.nn.Linear):
            hyper += 2 * m.in_features * m.out_features
    return float(siren), float(hyper * n_codes)


def main() -> None:
    model = load_model("tiny")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, template {model.n_verts} vertices")
    a = torch.randn(2048, 2048)
    t = best_of(lambda: a @ a)
    roof = 2 * 2048**3 / t / 1e9
    print(f"dense 2048^2 matmul: {roof:.1f} GFLOP/s (the roof)")

    cfg = PretrainConfig.preset("tiny", steps=60, log_every=1000, warmup_steps=1)
    net = SurfaceDeformationNetwork.for_model(model, preset="tiny")
    t0 = time.perf_counter()
    pretrain(model, net, cfg, progress=False)
    step = (time.perf_counter() - t0) / cfg.steps
    print(f"tiny pretraining step (batch {cfg.batch_size} x {cfg.points_per_face} points): {step * 1000:.1f} ms")

    for preset in ("tiny", "paper"):
        net = SurfaceDeformationNetwork.for_model(model, preset=preset).eval()
        for n_codes in (1, 64):
            beta, psi = model.sample_coefficients(n_codes)
            with torch.no_grad():
                z = net.encode(beta, psi)
                t = best_of(lambda: net.deform_template(model, z), repeats=3 if preset == "paper" else 5)
            siren, hyper = mlp_flops(net, model.n_verts, n_codes)
            print(f"{preset:5s} deform template x{n_codes:2d}: {t * 1000:8.2f} ms  "
                  f"SIREN {siren / 1e9:6.3f} GFLOP + hypernet {hyper / 1e9:6.3f} GFLOP -> "
                  f"{(siren + hyper) / t / 1e9:6.1f} GFLOP/s ({(siren + hyper) / t / 1e9 / roof:.0%} of the roof)")


if __name__ == "__main__":
    main()
