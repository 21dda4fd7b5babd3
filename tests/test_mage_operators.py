"""lego.mage operators and DiffusionNet layers: the maths they must hold, on the shipped head.

Tolerances, and why:

* heat flow against an exact matrix exponential / dense solve: 1e-8 relative
  (float64; only the eigen-solver's and the truncated top mode's error remain);
* the same head at three resolutions: the first 8 non-zero eigenvalues within
  5%, a fixed random DiffusionNet's area-weighted mean output within 2% of
  its spread over the surface (measured: 3.1% and 0.3%); a 3,000-point cloud
  within 8% and 5% (measured 3.7% and 2.1%): the cloud Laplacian is a
  coarser approximation;
* rigid motion: 1e-7 relative, float64 round-off of the rotated coordinates.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.transform import Rotation

from lego.mage import layers as Y
from lego.mage import operators as O
from lego.mage.operator_store import DEFAULT_DISK_CACHE_MB, disk_cache_limit
from lego.remesh import decimate, remesh_template
from lego.sampling import sample_point_cloud

F64 = torch.float64


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Every test gets an empty memory cache and a disk cache under its tmp_path."""
    monkeypatch.setenv("LEGO_CACHE", str(tmp_path / "lego-cache"))
    O.clear_operator_cache()
    yield
    O.clear_operator_cache()


@pytest.fixture(scope="module")
def small(surface) -> tuple[np.ndarray, np.ndarray]:
    """The head decimated to about 200 vertices: small enough for dense exact maths."""
    return decimate(*surface, vertex_count=200)


@pytest.fixture(scope="module")
def tiny(surface) -> tuple[np.ndarray, np.ndarray]:
    """About 80 vertices, for finite-difference gradient checks."""
    return decimate(*surface, vertex_count=80)


def _torch_ops(verts, faces=None, k=16, **kw) -> O.TorchOperators:
    return O.surface_operators(verts, faces, k=k, cache=False, **kw).to_torch(dtype=F64)


def _dense_heat(ops: O.SurfaceOperators, x: np.ndarray, t: float) -> np.ndarray:
    """Exact heat flow exp(-t M^-1 L) x, by a dense matrix exponential."""
    return scipy.linalg.expm(-t * (ops.L.toarray() / ops.mass[:, None])) @ x


# -- operators ----------------------------------------------------------------


def test_eigenpairs_solve_the_generalized_problem(surface):
    ops = O.surface_operators(*surface, k=48, cache=False)
    assert ops.evals.shape == (48,) and ops.evecs.shape == (len(surface[0]), 48)
    assert np.all(np.diff(ops.evals) >= 0) and ops.evals.min() >= 0
    assert ops.evals[0] == pytest.approx(0.0, abs=1e-8 * ops.evals[-1])  # one component: one zero
    gram = ops.evecs.T @ (ops.mass[:, None] * ops.evecs)
    assert np.abs(gram - np.eye(48)).max() < 1e-10
    residual = ops.L @ ops.evecs - (ops.mass[:, None] * ops.evecs) * ops.evals
    assert np.abs(residual).max() < 1e-9 * ops.evals[-1] * np.abs(ops.evecs).max() * ops.mass.max()
    assert ops.mass.sum() == pytest.approx(0.1533, rel=1e-3)  # the head's area, m^2


def test_dense_and_shift_invert_solvers_agree(small, monkeypatch):
    dense = O.surface_operators(*small, k=24, cache=False)
    monkeypatch.setattr(O, "_DENSE_EIG_MAX", 0)
    arpack = O.surface_operators(*small, k=24, cache=False)
    assert np.allclose(dense.evals, arpack.evals, rtol=1e-9, atol=1e-9)
    # Up to sign (fixed the same way by both), the eigenvectors agree too.
    assert np.abs(dense.evecs - arpack.evecs).max() < 1e-6 * np.abs(dense.evecs).max()


def test_frames_orthonormal_right_handed_and_normals_outward(surface):
    v, f = surface
    ops = O.surface_operators(v, f, k=8, cache=False)
    fr = ops.frames
    assert np.abs(np.einsum("nij,nkj->nik", fr, fr) - np.eye(3)).max() < 1e-12
    assert np.allclose(np.linalg.det(fr), 1.0)
    outward = np.einsum("ij,ij->i", fr[:, 2], v - v.mean(axis=0)) > 0
    assert outward.mean() > 0.9


def test_gradient_exact_for_linear_fields_on_a_plane():
    # A jittered planar grid (mesh) and its points (cloud): least squares is exact there.
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.linspace(0, 0.2, 15), np.linspace(0, 0.1, 12), indexing="ij"), -1).reshape(-1, 2)
    g = g + rng.uniform(-0.002, 0.002, g.shape)
    verts = np.column_stack([g, np.zeros(len(g))])
    import scipy.spatial

    faces = scipy.spatial.Delaunay(g).simplices.astype(np.int64)
    a = np.array([0.7, -1.3, 5.0])  # the z part is normal to the plane: no tangent gradient
    for fc in (faces, None):
        ops = O.surface_operators(verts, fc, k=8, cache=False)
        fx, fy = ops.grad_x @ (verts @ a), ops.grad_y @ (verts @ a)
        want_x, want_y = ops.frames[:, 0] @ a, ops.frames[:, 1] @ a
        # Exact but for the 1e-6 Tikhonov term of the 2x2 systems (a bias of ~1e-5 relative).
        assert np.abs(fx - want_x).max() < 1e-4 * 0.7 and np.abs(fy - want_y).max() < 1e-4 * 1.3


def test_gradient_of_linear_fields_on_the_head(surface):
    # Curvature makes the 1-ring non-planar, so not exact; most vertices are close.
    v, f = surface
    ops = O.surface_operators(v, f, k=8, cache=False)
    a = np.array([0.3, -1.0, 2.0])
    err = np.hypot(ops.grad_x @ (v @ a) - ops.frames[:, 0] @ a, ops.grad_y @ (v @ a) - ops.frames[:, 1] @ a)
    err /= np.linalg.norm(a)
    assert np.median(err) < 0.01 and np.percentile(err, 95) < 0.1


def test_disconnected_mesh_has_one_zero_eigenvalue_per_component(surface):
    v, f = surface
    v2, f2 = decimate(v, f, vertex_count=len(v) // 2)
    v2 = 0.8 * v2 + np.array([1.0, 0.0, 0.0])  # another size: the two spectra interleave
    both = O.surface_operators(np.vstack([v, v2]), np.vstack([f, f2 + len(v)]), k=12, cache=False)
    a = O.surface_operators(v, f, k=12, cache=False).evals
    b = O.surface_operators(v2, f2, k=12, cache=False).evals
    assert both.evals[:2] == pytest.approx([0, 0], abs=1e-8 * both.evals[-1])
    assert np.allclose(both.evals, np.sort(np.concatenate([a, b]))[:12], rtol=1e-7, atol=1e-6)
    # Heat started on one component stays there.
    t = torch.as_tensor(both.evals[-1] ** -1)
    tops = both.to_torch(dtype=F64)
    delta = torch.zeros(len(tops.mass), 1, dtype=F64)
    delta[0] = 1.0 / tops.mass[0]
    out = Y.spectral_diffusion(delta, t.reshape(1), tops.evals, tops.evecs, tops.mass)
    heat = tops.mass * out[:, 0]
    assert heat[len(v):].abs().sum() < 1e-6 * heat[: len(v)].sum()


# -- diffusion ------------------------------------------------------------------


def test_spectral_diffusion_of_a_delta_is_the_heat_kernel(small):
    ops = O.surface_operators(*small, k=len(small[0]) - 1, cache=False)
    tops = ops.to_torch(dtype=F64)
    n = ops.n_verts
    delta = np.zeros((n, 2))
    delta[[3, 100], [0, 1]] = 1.0 / ops.mass[[3, 100]]
    times = torch.tensor([2e-4, 3e-3], dtype=F64)  # lambda_1 t = 0.02 and 0.3
    got = Y.spectral_diffusion(torch.from_numpy(delta), times, tops.evals, tops.evecs, tops.mass).numpy()
    for c, t in enumerate(times.tolist()):
        want = _dense_heat(ops, delta[:, c], t)
        # Only the one dropped top mode (exp(-lambda_max t) ~ 1e-6 or less) is missing.
        assert np.abs(got[:, c] - want).max() < 1e-8 * np.abs(want).max()


def test_implicit_diffusion_is_the_dense_euler_step(small):
    ops = O.surface_operators(*small, k=16, cache=False)
    tops = ops.to_torch(dtype=F64)
    x = np.random.default_rng(1).standard_normal((ops.n_verts, 3))
    times = np.array([0.0, 1e-4, 1e-2])
    got = Y.implicit_diffusion(torch.from_numpy(x), torch.from_numpy(times), tops.L, tops.mass).numpy()
    M, L = np.diag(ops.mass), ops.L.toarray()
    for c, t in enumerate(times):
        want = np.linalg.solve(M + t * L, M @ x[:, c])
        assert np.abs(got[:, c] - want).max() < 1e-10 * np.abs(want).max()
    # On eigenvectors the Euler step scales by 1 / (1 + lambda t): spectral's first-order twin.
    phi = tops.evecs[:, 1:4]
    t = torch.full((3,), 2e-3, dtype=F64)
    step = Y.implicit_diffusion(phi, t, tops.L, tops.mass)
    assert torch.allclose(step, phi / (1 + tops.evals[1:4] * t), rtol=0, atol=1e-9 * phi.abs().max())


def test_diffusion_keeps_total_heat_and_t0_is_identity(surface, small):
    tops = _torch_ops(*surface, k=48)
    x = torch.randn(tops.n_verts, 4, dtype=F64, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([0.0, 1e-4, 1e-3, 1e-1], dtype=F64)
    out = Y.spectral_diffusion(x, t, tops.evals, tops.evecs, tops.mass)
    assert torch.allclose((tops.mass[:, None] * out).sum(0), (tops.mass[:, None] * x).sum(0), rtol=1e-9)
    in_span = tops.evecs @ torch.randn(48, 2, dtype=F64, generator=torch.Generator().manual_seed(1))
    same = Y.spectral_diffusion(in_span, torch.zeros(2, dtype=F64), tops.evals, tops.evecs, tops.mass)
    assert torch.allclose(same, in_span, rtol=0, atol=1e-10 * in_span.abs().max())
    sops = _torch_ops(*small, k=16)
    y = torch.randn(sops.n_verts, 2, dtype=F64)
    z = Y.implicit_diffusion(y, torch.tensor([1e-3, 1.0], dtype=F64), sops.L, sops.mass)
    assert torch.allclose((sops.mass[:, None] * z).sum(0), (sops.mass[:, None] * y).sum(0), rtol=1e-9)


def test_learned_time_diffusion_methods_and_projection(tiny, surface):
    small_ops, big_ops = _torch_ops(*tiny, k=16), _torch_ops(*surface, k=16)
    layer = Y.LearnedTimeDiffusion(3, k=16, init_time=1e-3, dense_max=100).double()
    assert layer.resolved_method(small_ops) == "implicit_dense"
    assert layer.resolved_method(big_ops) == "spectral"
    with pytest.raises(ValueError, match="8 eigenpairs, the layer uses k=16"):  # never dense when large
        layer(torch.ones(big_ops.n_verts, 3, dtype=F64), _torch_ops(*surface, k=8))
    with torch.no_grad():
        layer.time[0] = -5.0
    layer(torch.ones(big_ops.n_verts, 3, dtype=F64), big_ops)
    assert layer.time[0].item() == 0.0  # projected back onto t >= 0
    spectral = Y.LearnedTimeDiffusion(3, method="spectral", k=32).double()
    with pytest.raises(ValueError, match="16 eigenpairs, the layer uses k=32"):
        spectral(torch.ones(big_ops.n_verts, 3, dtype=F64), big_ops)
    with pytest.raises(ValueError, match=r"features must be \(N, C\)"):
        spectral(torch.ones(5, 3, dtype=F64), big_ops)
    with pytest.raises(ValueError, match="features are torch.float32 on cpu but the operators torch.float64"):
        spectral(torch.ones(big_ops.n_verts, 3), big_ops)
    with pytest.raises(ValueError, match="unknown diffusion method"):
        Y.LearnedTimeDiffusion(3, method="explicit")


# -- discretization agnosticism -------------------------------------------------


@pytest.fixture(scope="module")
def resolutions(surface) -> dict:
    """The head as given, Loop-subdivided (on the surface), decimated to ~50%, and as a cloud."""
    v, f = surface
    points = sample_point_cloud(v, f, 3000, seed=0)[0].astype(np.float64)
    return {"original": (v, f), "loop1": remesh_template(v, f, "loop1")[:2],
            "simplified": decimate(v, f, vertex_count=len(v) // 2), "cloud": (points, None)}


def test_same_surface_same_operators_and_features(resolutions):
    torch.manual_seed(0)
    net = Y.DiffusionNet(Y.DiffusionNetConfig.tiny(k=16)).double().eval()
    with torch.no_grad():  # random times up to lambda_16 t ~ 4: diffusion matters
        for block in net.blocks:
            block.diffusion.time.uniform_(0.0, 3e-3)
    evals, pooled = {}, {}
    for name, (v, f) in resolutions.items():
        ops = O.surface_operators(v, f, k=16, cache=False)
        tops = ops.to_torch(dtype=F64)
        with torch.no_grad():
            y = net(Y.xyz_features(torch.from_numpy(v), tops.mass), tops)
        mean = Y.area_weighted_mean(y, tops.mass)
        spread = Y.area_weighted_mean((y - mean) ** 2, tops.mass).sqrt()
        evals[name], pooled[name] = ops.evals[1:9], (mean, spread)
    ref_mean, ref_spread = pooled["original"]
    for name, (eig_bound, feat_bound) in {"loop1": (0.05, 0.02), "simplified": (0.05, 0.02),
                                          "cloud": (0.08, 0.05)}.items():
        rel = np.abs(evals[name] / evals["original"] - 1).max()
        assert rel < eig_bound, f"{name}: eigenvalues differ by {rel:.1%}"
        diff = ((pooled[name][0] - ref_mean).abs() / ref_spread).max().item()
        assert diff < feat_bound, f"{name}: pooled features differ by {diff:.3f} of their spread"


def test_rigid_motion_leaves_gradient_features_unchanged(surface):
    v, f = surface
    rot = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    moved = v @ rot.T + np.array([0.5, -2.0, 1.0])
    a, b = _torch_ops(v, f, k=32), _torch_ops(moved, f, k=32)
    assert torch.allclose(a.evals, b.evals, rtol=1e-7, atol=1e-6)
    field = torch.randn(len(v), 5, dtype=F64, generator=torch.Generator().manual_seed(0))
    (ax, ay), (bx, by) = Y.tangent_gradients(field, a), Y.tangent_gradients(field, b)
    mag_a, mag_b = torch.hypot(ax, ay), torch.hypot(bx, by)
    assert torch.allclose(mag_a, mag_b, rtol=1e-7, atol=1e-9 * mag_a.max())
    torch.manual_seed(1)
    feats = Y.SpatialGradientFeatures(5, with_rotations=True).double()
    assert torch.allclose(feats(ax, ay), feats(bx, by), rtol=0, atol=1e-7)
    # The whole network on intrinsic inputs (HKS) is invariant too.
    net = Y.DiffusionNet(Y.DiffusionNetConfig.tiny(in_channels=8, init_time=1e-3)).double().eval()
    times = Y.hks_times(a.evals, 8)
    with torch.no_grad():
        ya = net(Y.heat_kernel_signature(a.evals, a.evecs, times), a)
        yb = net(Y.heat_kernel_signature(b.evals, b.evecs, times), b)
    assert (ya - yb).abs().max() < 1e-6 * ya.std()


# -- layers -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_ops(tiny) -> O.TorchOperators:
    return _torch_ops(*tiny, k=16)


def _x_and_t(ops: O.TorchOperators) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(ops.n_verts, 3, dtype=F64, generator=gen, requires_grad=True)
    return x, torch.tensor([1e-4, 1e-3, 5e-3], dtype=F64, requires_grad=True)


def test_diffusion_gradcheck_in_features_and_time(tiny_ops):
    ops = tiny_ops
    x, t = _x_and_t(ops)
    assert torch.autograd.gradcheck(lambda x, t: Y.spectral_diffusion(x, t, ops.evals, ops.evecs, ops.mass),
                                    (x, t))
    # fast_mode (random directions, still finite differences): the full Jacobian
    # through 240 dense solves takes 6 s on 2 cores.
    assert torch.autograd.gradcheck(lambda x, t: Y.implicit_diffusion(x, t, ops.L, ops.mass), (x, t),
                                    fast_mode=True)


def test_modules_gradcheck(tiny_ops):
    ops = tiny_ops
    x, t = _x_and_t(ops)
    torch.manual_seed(0)
    block = Y.DiffusionNetBlock(3, (4,), method="spectral", k=16).double()
    params = {name: p.detach() for name, p in block.named_parameters()}

    def run(x, t):  # the block as a function of its input and of its learned times
        return torch.func.functional_call(block, {**params, "diffusion.time": t}, (x, ops))

    # Full Jacobians cost one backward per output entry (8 s for the whole block
    # on 2 busy cores): fast_mode (random directions, still finite differences)
    # for (x, t), and the full Jacobian of a fixed projection for the times.
    assert torch.autograd.gradcheck(run, (x, t), fast_mode=True)
    proj = torch.randn(ops.n_verts, 3, dtype=F64, generator=torch.Generator().manual_seed(2))
    assert torch.autograd.gradcheck(lambda t: (run(x.detach(), t) * proj).sum(0), (t,))
    grads = Y.SpatialGradientFeatures(3).double()
    gx, gy = (g.detach().requires_grad_() for g in Y.tangent_gradients(x.detach(), ops))
    assert torch.autograd.gradcheck(grads, (gx, gy))
    assert torch.autograd.gradgradcheck(lambda x: grads(*Y.tangent_gradients(x, ops)), (x,), fast_mode=True)
    for method in ("spectral", "implicit_dense"):
        cfg = Y.DiffusionNetConfig(width=4, blocks=1, k=16, out_channels=2, method=method, init_time=1e-3)
        net = Y.DiffusionNet(cfg).double()
        assert torch.autograd.gradcheck(lambda x, net=net: Y.area_weighted_mean(net(x, ops), ops.mass), (x,),
                                        fast_mode=True)


def test_network_shapes_presets_and_pooling(surface):
    v, f = surface
    tiny_cfg, paper_cfg = Y.DiffusionNetConfig.tiny(), Y.DiffusionNetConfig.paper()
    assert (tiny_cfg.width, tiny_cfg.blocks, tiny_cfg.k) == (32, 2, 32)
    assert (paper_cfg.width, paper_cfg.blocks, paper_cfg.k) == (128, 4, 128)
    ops = O.surface_operators(v, f, k=32, cache=False).to_torch()
    net = Y.DiffusionNet(Y.DiffusionNetConfig.tiny(out_channels=7))
    y = net(Y.xyz_features(torch.from_numpy(v), ops.mass), ops)
    assert y.shape == (len(v), 7) and y.dtype == torch.float32 and torch.isfinite(y).all()
    assert Y.area_weighted_mean(y, ops.mass).shape == (7,)
    const = torch.full((len(v), 2), 3.0)
    assert torch.allclose(Y.area_weighted_mean(const, ops.mass), torch.tensor([3.0, 3.0]))
    xyz = Y.xyz_features(torch.from_numpy(v), ops.mass)
    assert Y.area_weighted_mean(xyz, ops.mass).abs().max() < 1e-6  # centred
    with pytest.raises(ValueError, match="width must be an integer >= 1"):
        Y.DiffusionNetConfig(width=0)
    with pytest.raises(ValueError, match="method must be one of"):
        Y.DiffusionNetConfig(method="fast")


def test_heat_kernel_signature_integrates_to_the_heat_trace(surface):
    tops = _torch_ops(*surface, k=32)
    times = Y.hks_times(tops.evals, 6)
    assert times.shape == (6,) and torch.all(times[1:] > times[:-1])
    hks = Y.heat_kernel_signature(tops.evals, tops.evecs, times)
    trace = torch.exp(-tops.evals[:, None] * times[None]).sum(0)  # sum_j exp(-lambda_j t)
    assert hks.shape == (tops.n_verts, 6) and (hks > 0).all()
    assert torch.allclose((tops.mass[:, None] * hks).sum(0), trace, rtol=1e-10)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(surface):
    v, f = surface
    cpu = O.surface_operators(v, f, k=32, cache=False).to_torch()
    torch.manual_seed(0)
    net = Y.DiffusionNet(Y.DiffusionNetConfig.tiny(init_time=1e-3)).eval()
    x = Y.xyz_features(torch.from_numpy(v), cpu.mass)
    with torch.no_grad():
        want = net(x, cpu)
        got = net.cuda()(x.cuda(), cpu.to("cuda")).cpu()
    assert torch.allclose(got, want, rtol=1e-4, atol=1e-4 * want.abs().max())


# -- cache ---------------------------------------------------------------------------


def test_cache_memory_disk_corrupt_and_keys(surface, tmp_path, monkeypatch):
    v, f = surface
    calls = []
    real = O.sla.eigsh
    monkeypatch.setattr(O.sla, "eigsh", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    folder = tmp_path / "ops"
    first = O.surface_operators(v, f, k=32, cache_dir=folder)
    path = folder / f"{first.key}.npz"
    assert len(calls) == 1 and path.is_file()
    assert O.surface_operators(v, f, k=32, cache_dir=folder) is first  # memory
    assert O.surface_operators(v.astype(np.float32).astype(np.float64), f, k=32, cache_dir=folder) is first
    O.clear_operator_cache()
    disk = O.surface_operators(v, f, k=32, cache_dir=folder)
    assert len(calls) == 1 and disk is not first
    for name in ("mass", "evals", "evecs", "frames"):
        assert np.array_equal(getattr(disk, name), getattr(first, name))
    assert (disk.grad_x != first.grad_x).nnz == 0 and (disk.L != first.L).nnz == 0
    assert not disk.evecs.flags.writeable  # shared: read-only
    for garbage in (b"not a zip file", path.read_bytes()[:5000]):
        path.write_bytes(garbage)
        O.clear_operator_cache()
        again = O.surface_operators(v, f, k=32, cache_dir=folder)
        assert np.array_equal(again.evals, first.evals)
    assert len(calls) == 3  # each corrupt file recomputed, and rewritten whole:
    O.clear_operator_cache()
    O.surface_operators(v, f, k=32, cache_dir=folder)
    assert len(calls) == 3
    other = O.surface_operators(v, f, k=33, cache_dir=folder)
    assert other.key != first.key and (folder / f"{other.key}.npz").is_file() and len(calls) == 4
    assert O.operator_key(v, None, 32) != first.key
    O.surface_operators(v, f, k=32, cache=False)
    assert len(calls) == 5  # cache=False always computes


def test_default_cache_dir_follows_lego_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("LEGO_CACHE", str(tmp_path / "c"))
    assert O.default_cache_dir() == tmp_path / "c" / "operators"
    monkeypatch.delenv("LEGO_CACHE")
    assert O.default_cache_dir().parts[-3:] == (".cache", "lego", "operators")


def test_the_disk_cache_keeps_within_lego_cache_mb_evicting_the_least_recently_used(small, tmp_path, monkeypatch):
    v, f = small
    folder = tmp_path / "bounded"
    meshes = [(v * (1 + 0.01 * i), f) for i in range(5)]  # five surfaces, five keys, files of one size
    first = O.surface_operators(*meshes[0], k=16, cache_dir=folder)
    size = (folder / f"{first.key}.npz").stat().st_size
    # Room for four files (a file may take at most a quarter of the limit).
    monkeypatch.setenv("LEGO_CACHE_MB", str(4.5 * max(size, first.nbytes) / 2**20))
    keys = [first.key] + [O.surface_operators(*m, k=16, cache_dir=folder).key for m in meshes[1:4]]
    assert {p.stem for p in folder.glob("*.npz")} == set(keys)
    O.clear_operator_cache()
    O.surface_operators(*meshes[0], k=16, cache_dir=folder)  # read from disk: now the most recently used
    os.utime(folder / f"{keys[1]}.npz", (1, 1))  # and the second the least (mtime resolution varies)
    keys.append(O.surface_operators(*meshes[4], k=16, cache_dir=folder).key)
    on_disk = {p.stem for p in folder.glob("*.npz")}
    assert on_disk == {keys[0], keys[2], keys[3], keys[4]}  # the least recently used went
    assert sum(p.stat().st_size for p in folder.glob("*.npz")) <= disk_cache_limit()


def test_a_surface_too_big_for_the_disk_cache_is_not_written(small, tmp_path, monkeypatch):
    v, f = small
    folder = tmp_path / "tiny-cache"
    ops = O.surface_operators(v, f, k=16, cache=False)
    monkeypatch.setenv("LEGO_CACHE_MB", str(3.9 * ops.nbytes / 2**20))  # its file would take over a quarter
    O.surface_operators(v, f, k=16, cache_dir=folder)
    assert not list(folder.glob("*.npz"))
    monkeypatch.setenv("LEGO_CACHE_MB", "0")  # no disk cache: nothing read, nothing written
    O.clear_operator_cache()
    O.surface_operators(v * 1.01, f, k=16, cache_dir=folder)
    assert not list(folder.glob("*.npz"))
    for bad in ("-1", "lots", "inf"):
        monkeypatch.setenv("LEGO_CACHE_MB", bad)
        with pytest.raises(ValueError, match="LEGO_CACHE_MB must be a number of megabytes"):
            disk_cache_limit()
    monkeypatch.delenv("LEGO_CACHE_MB")
    assert disk_cache_limit() == DEFAULT_DISK_CACHE_MB * 2**20


# -- bad input --------------------------------------------------------------------------


def _bad_inputs(v, f):
    nan = v.copy()
    nan[7, 1] = np.nan
    out = f.copy()
    out[0, 0] = len(v)
    return [
        ((np.zeros((0, 3)), None, 8), "empty mesh"),
        ((nan, f, 8), "non-finite"),
        ((v, out, 8), "out of range"),
        ((v[:, :2], None, 8), r"shape \(N, 3\)"),
        ((v, f, 0), r"k \(the number of eigenpairs\) must be an integer >= 1"),
        ((v, f, 2.5), "must be an integer"),
        ((v, f, True), "must be an integer"),
        ((v[:10], None, 10), r"10 vertices cannot give k=10 eigenpairs; need at least k \+ 1 = 11"),
        ((np.vstack([v, [[1.0, 1.0, 1.0]]]), f, 8), "1 vertices are used by no face"),
        ((np.zeros((50, 3)), None, 8), "degenerate point cloud"),
        ((v, np.zeros((0, 3), dtype=np.int64), 8), "no faces"),
    ]


def test_bad_inputs_rejected_with_clear_messages(surface):
    v, f = surface
    for (verts, faces, k), message in _bad_inputs(v, f):
        with pytest.raises(ValueError, match=message):
            O.surface_operators(verts, faces, k=k, cache=False)
    with pytest.raises(ValueError, match="normals must be finite"):
        O.surface_operators(v, f, k=8, cache=False, normals=np.ones((3, 3)))
