"""Speed of lego.render on this machine, against pyrender for the same views.

    python benchmarks/render_speed.py [--repeats 10] [--threads N]

Prints, for the tiny head at 128 x 128:

* one view (``wide_front``): forward (no autograd) and forward + backward,
  with the faces' ``MeshTopology`` kept across calls (as a training loop or
  ``HierarchicalRig`` does), and the forward once more without it (``render``
  then recomputes the face adjacency every call); at torch's default thread
  count and, if that is more than one, single-threaded;
* the 40-view training step: 4 meshes x 10 rig views, rendered as ONE batched
  rasterization (``HierarchicalRig.render``), forward and forward + backward
  (loss = image sum);
* pyrender for the same 40 views, with one cached ``OffscreenRenderer`` and
  colour + depth read back: per-view render time and with the per-step mesh
  upload (in training the vertices change every step) included.

Times are the best of ``--repeats`` runs (the median in brackets); the CPU
pressure line from ``/proc/pressure/cpu`` says whether other processes were
competing for the cores while it ran (``some avg10`` near 0 means a quiet
machine). ``--threads`` overrides torch's default thread count.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

import lego  # noqa: F401  (selects EGL for pyrender on headless machines)
from lego.assets import load_model
from lego.render import Cameras, HierarchicalRig, MeshTopology, render


def timeit(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(best, median) wall time in seconds after one warm-up call."""
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), statistics.median(ts)


def fmt(t: tuple[float, float], per: int = 1) -> str:
    return f"{t[0] / per * 1e3:8.2f} ms  (median {t[1] / per * 1e3:.2f})"


def cpu_pressure() -> str:
    p = Path("/proc/pressure/cpu")
    return p.read_text().splitlines()[0] if p.exists() else "n/a"


def pyrender_views(verts: torch.Tensor, faces: np.ndarray, cams: Cameras, repeats: int) -> tuple[tuple, tuple] | None:
    """(render-only, upload+render) times for all B x V views, or None without GL."""
    try:
        import pyrender
        import trimesh

        renderer = pyrender.OffscreenRenderer(cams.image_size, cams.image_size)
    except Exception as exc:  # no EGL/OSMesa
        print(f"pyrender unavailable: {type(exc).__name__}: {exc}")
        return None
    bsz, n_views = cams.batch_shape
    poses = cams.camera_to_world().double().cpu().numpy()
    fov = cams.fov.double().cpu().numpy()

    def build(b: int) -> tuple:
        scene = pyrender.Scene(bg_color=(1.0, 1.0, 1.0, 1.0), ambient_light=(0.3, 0.3, 0.3))
        mesh = pyrender.Mesh.from_trimesh(
            trimesh.Trimesh(verts[b].detach().cpu().numpy(), faces, process=False), smooth=True
        )
        scene.add(mesh)
        cam = scene.add(pyrender.PerspectiveCamera(yfov=np.radians(fov[b, 0]), aspectRatio=1.0,
                                                   znear=cams.near, zfar=cams.far), pose=poses[b, 0])
        light = scene.add(pyrender.DirectionalLight(intensity=3.0), pose=poses[b, 0])
        return scene, cam, light

    scenes = [build(b) for b in range(bsz)]
    flags = pyrender.RenderFlags.SKIP_CULL_FACES  # the head is open: no culling, like lego.render

    def draw(all_scenes: list) -> None:
        for b, (scene, cam, light) in enumerate(all_scenes):
            for v in range(n_views):
                scene.set_pose(cam, poses[b, v])
                scene.set_pose(light, poses[b, v])
                renderer.render(scene, flags=flags)  # colour + depth read back

    only = timeit(lambda: draw(scenes), repeats)
    upload = timeit(lambda: draw([build(b) for b in range(bsz)]), repeats)
    renderer.delete()
    return only, upload


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--no-pyrender", action="store_true")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    head = load_model("tiny")
    faces = head.faces
    g = torch.Generator().manual_seed(0)
    beta, psi = head.sample_coefficients(4, generator=g)
    verts4 = head(beta, psi).detach()
    rig = HierarchicalRig.default(head, image_size=128)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; tiny head N={head.n_verts}, "
          f"F={faces.shape[0]}; 128 x 128; rig views: {rig.n_views}")
    print(f"cpu pressure before: {cpu_pressure()}")

    v1 = verts4[:1]
    cam1 = rig.cameras(v1)[:, :1]  # wide_front, canonical
    topo = MeshTopology(faces)  # computed once, as a caller that renders these faces repeatedly keeps it

    def one_fwd() -> None:
        with torch.no_grad():
            render(v1, faces, cam1, topology=topo)

    def one_fwd_bwd() -> None:
        v = v1.clone().requires_grad_(True)
        render(v, faces, cam1, topology=topo).image.sum().backward()

    def one_fwd_no_topology() -> None:
        with torch.no_grad():
            render(v1, faces, cam1)

    def step_fwd() -> None:
        with torch.no_grad():
            rig.render(verts4, faces, generator=g)

    def step_fwd_bwd() -> None:
        v = verts4.clone().requires_grad_(True)
        rig.render(v, faces, generator=g).sum().backward()

    r = args.repeats
    threads = [torch.get_num_threads()]
    if threads[0] > 1 and not args.threads:
        threads.append(1)  # single-threaded too: on shared cores OpenMP barriers can dominate
    results = {}
    for n in threads:
        torch.set_num_threads(n)
        results[n] = (timeit(one_fwd, r * 3), timeit(one_fwd_bwd, r * 3), timeit(step_fwd, r), timeit(step_fwd_bwd, r))
        t_one_f, t_one_fb, t40_f, t40_fb = results[n]
        t_one_f_fresh = timeit(one_fwd_no_topology, r * 3)
        print()
        print(f"lego.render (pure PyTorch, CPU, {n} thread{'s' if n > 1 else ''})")
        print(f"  1 view   forward            {fmt(t_one_f)}")
        print(f"  1 view   forward+backward   {fmt(t_one_fb)}")
        print(f"  {'1 view   fwd, new topology':<28}{fmt(t_one_f_fresh)}   (no MeshTopology kept: adjacency per call)")
        print(f"  40 views forward            {fmt(t40_f)}   = {t40_f[0] / 40 * 1e3:.2f} ms/view")
        print(f"  40 views forward+backward   {fmt(t40_fb)}   = {t40_fb[0] / 40 * 1e3:.2f} ms/view"
              "   (4 meshes x 10 views, one batched rasterization)")
    torch.set_num_threads(threads[0])
    # For the ratios, each figure at its faster thread count.
    t_one_f, t_one_fb, t40_f, t40_fb = (min((res[i] for res in results.values()), key=lambda t: t[0]) for i in range(4))

    if not args.no_pyrender:
        res = pyrender_views(verts4, faces.numpy(), rig.cameras(verts4, generator=g), r)
        if res is not None:
            only, upload = res
            print()
            print("pyrender (OpenGL, cached OffscreenRenderer, colour + depth read back)")
            print(f"  40 views render only        {fmt(only)}   = {only[0] / 40 * 1e3:.2f} ms/view")
            print(f"  40 views with mesh upload   {fmt(upload)}   = {upload[0] / 40 * 1e3:.2f} ms/view")
            print()
            print("ratios (lego / pyrender, best times; lego at the faster thread count)")
            print(f"  per-view forward, 1 view call : {t_one_f[0] / (only[0] / 40):.2f}x")
            print(f"  40-view forward               : {t40_f[0] / only[0]:.2f}x (render only), "
                  f"{t40_f[0] / upload[0]:.2f}x (with upload)")
            print(f"  40-view forward+backward      : {t40_fb[0] / only[0]:.2f}x (render only)")
    after = cpu_pressure()
    print(f"\ncpu pressure after: {after}")
    if "avg10=" in after and float(after.split("avg10=")[1].split()[0]) > 20:
        print("note: other processes competed for the CPU during this run; the figures are pessimistic")


if __name__ == "__main__":
    main()
