"""Speed of MAGE's DiffusionNet core: surface operators against vertex count, and a forward pass.

    python benchmarks/mage_speed.py [--k 32 64 128] [--repeats 1] [--max-verts 40000]

Remeshes the shipped head (decimation below its 2,289 vertices, Loop
subdivision and decimation above) to about 1k, 2.3k, 5k, 9k, 20k and 36k
vertices, and times :func:`lego.mage.surface_operators` on each, uncached
(``cache=False``, i.e. what a mesh seen for the first time costs), with its
parts timed on their own: the Laplacian, the eigen-solve, and the rest
(normals, frames, gradient matrices). Then a tiny
:class:`~lego.mage.DiffusionNet` (width 32, 2 blocks, k 32) forward on 5k and
20k vertices, the shipped MAGE's whole ``encode`` (operators, template
offsets, both DiffusionNets) on 5k and 20k vertices, first and cached call,
and the budget MAGE aims for: encoding a 5k-vertex mesh,
operators included, in at most 1 s on 2 cores.

Each figure is the best of ``repeats`` runs (forward passes: of 5 after a
warm-up). On a shared machine raise ``--repeats`` so that one run falls in a
quiet moment. ``LEGO_THREADS`` sets torch's threads; on a busy 2-core machine
``LEGO_THREADS=1`` made the forward pass 10-18x faster (contention, not
work). The eigen-solve runs OpenBLAS single-threaded whatever it says.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
from timing import best_of  # benchmarks/timing.py, beside this script

from lego.assets import load_mage, load_model
from lego.mage import DiffusionNet, DiffusionNetConfig, clear_operator_cache, surface_operators
from lego.mage import operators as O
from lego.mage.layers import xyz_features
from lego.remesh import decimate, loop_subdivide

BUDGET_S = 1.0  # MAGE's goal for one 5k-vertex mesh, operators included


def head_meshes(max_verts: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The head at about 1k, 2.3k, 5k, 9k, 20k and 36k vertices (up to ``max_verts``)."""
    head = load_model("tiny")
    v, f = head.v_template.numpy().astype(np.float64), head.faces.numpy().astype(np.int64)
    v1, f1 = loop_subdivide(v, f, 1)
    meshes = [decimate(v, f, vertex_count=1000), (v, f), decimate(v1, f1, vertex_count=5000), (v1, f1)]
    if max_verts >= 20000:
        v2, f2 = loop_subdivide(v, f, 2)
        meshes += [decimate(v2, f2, vertex_count=20000), (v2, f2)]
    return [m for m in meshes if len(m[0]) <= max_verts]


def _once(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def operator_times(v: np.ndarray, f: np.ndarray, k: int, repeats: int) -> dict[str, float]:
    """Seconds, best of ``repeats``: the whole uncached call, and its three parts timed on their own."""
    def best(fn) -> float:
        return min(_once(fn) for _ in range(repeats))

    L, mass = O._laplacian(v, f)

    def frames_and_gradients() -> None:
        src, dst = O._mesh_edges(f, len(v))
        O._gradient_operators(v, O.tangent_frames(O._normals(v, f, src, dst, None)), src, dst)

    return {"total": best(lambda: surface_operators(v, f, k=k, cache=False)),
            "laplacian": best(lambda: O._laplacian(v, f)), "eigen": best(lambda: O._eigenpairs(L, mass, k)),
            "rest": best(frames_and_gradients)}


def forward_times(v: np.ndarray, f: np.ndarray, net: DiffusionNet) -> tuple[float, float]:
    """Seconds of a tiny DiffusionNet forward (no grad) and forward + backward, best of 5."""
    ops = surface_operators(v, f, k=net.config.k, cache=False).to_torch()
    x = xyz_features(torch.from_numpy(v), ops.mass)
    with torch.no_grad():
        fwd = best_of(lambda: net(x, ops), 5)

    def fwd_bwd() -> None:
        net.zero_grad()
        net(x, ops).square().mean().backward()

    return fwd, best_of(fwd_bwd, 5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, nargs="+", default=[32, 64, 128], help="eigenpair counts to time")
    ap.add_argument("--repeats", type=int, default=1, help="best of this many uncached operator runs")
    ap.add_argument("--max-verts", type=int, default=40000, help="skip remeshes larger than this")
    args = ap.parse_args()
    repeats = max(1, args.repeats)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} torch threads; "
          f"OpenBLAS single-thread switch for eigsh: {'yes' if O._SET_LOCAL_THREADS else 'not found'}")
    meshes = head_meshes(args.max_verts)

    print("\nsurface_operators, uncached (seconds)")
    print(f"{'verts':>7} {'k':>4} {'total':>7} {'laplacian':>10} {'eigen':>7} {'rest':>6}")
    at_5k: dict[int, float] = {}
    for v, f in meshes:
        for k in args.k:
            t = operator_times(v, f, k, repeats)
            if abs(len(v) - 5000) < 500:
                at_5k[k] = t["total"]
            print(f"{len(v):7d} {k:4d} {t['total']:7.3f} {t['laplacian']:10.3f} {t['eigen']:7.3f} {t['rest']:6.3f}",
                  flush=True)

    torch.manual_seed(0)
    net = DiffusionNet(DiffusionNetConfig.tiny(init_time=1e-3)).eval()
    print(f"\nDiffusionNet tiny (width 32, 2 blocks, k 32, {sum(p.numel() for p in net.parameters()):,} "
          "parameters), seconds")
    print(f"{'verts':>7} {'forward':>8} {'fwd+bwd':>8}")
    fwd_5k = None
    for v, f in meshes:
        if abs(len(v) - 5000) < 500 or abs(len(v) - 20000) < 2000:
            fwd, both = forward_times(v, f, net)
            fwd_5k = fwd if abs(len(v) - 5000) < 500 else fwd_5k
            print(f"{len(v):7d} {fwd:8.4f} {both:8.4f}", flush=True)

    print("\nthe shipped MAGE (lego.mage.load_mage), encode(verts, faces) end to end, seconds")
    print(f"{'verts':>7} {'first call':>11} {'cached':>7}   (first: operators computed; cached: from the in-memory cache)")
    mage = load_mage()
    for v, f in meshes:
        if abs(len(v) - 5000) < 500 or abs(len(v) - 20000) < 2000:
            with tempfile.TemporaryDirectory() as cache:
                clear_operator_cache()
                first = _once(lambda: mage.encode(v, f, cache_dir=cache))
                cached = best_of(lambda: mage.encode(v, f, cache_dir=cache), 3)
            print(f"{len(v):7d} {first:11.3f} {cached:7.3f}", flush=True)

    if fwd_5k is not None:
        print(f"\nbudget: encode a 5k-vertex mesh in <= {BUDGET_S:.1f} s, operators included")
        for k, ops_s in sorted(at_5k.items()):
            verdict = "fits" if ops_s <= BUDGET_S else "does NOT fit"
            total = ops_s + fwd_5k
            print(f"  k={k:3d}: operators {ops_s:.3f} s ({verdict} alone); with the tiny forward "
                  f"{total:.3f} s ({'fits' if total <= BUDGET_S else 'does NOT fit'})")


if __name__ == "__main__":
    main()
