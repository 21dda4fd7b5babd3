"""MAGE, the mesh-agnostic encoder: a face in any topology (mesh or point cloud) to D_S's latent.

Its core is DiffusionNet (Sharp et al., "DiffusionNet: Discretization Agnostic
Learning on Surfaces", ACM TOG 2022), written here from the paper:

* :mod:`lego.mage.operators`: per-surface geometry (mass, cotangent Laplacian,
  its first ``k`` eigenpairs, tangent frames and gradient matrices), cached in
  memory and on disk by content;
* :mod:`lego.mage.layers`: learned-time diffusion, gradient features, the
  DiffusionNet block and network, area-weighted pooling, xyz and HKS inputs.

Typical use, one surface at a time::

    ops = surface_operators(verts, faces, k=cfg.k).to_torch(device)
    net = DiffusionNet(DiffusionNetConfig.tiny(out_channels=64)).to(device)
    x = xyz_features(torch.as_tensor(verts), ops.mass)
    z = area_weighted_mean(net(x, ops), ops.mass)  # (64,)
"""

from __future__ import annotations

from lego.mage.layers import (
    DIFFUSION_METHODS,
    DiffusionNet,
    DiffusionNetBlock,
    DiffusionNetConfig,
    LearnedTimeDiffusion,
    MiniMLP,
    SpatialGradientFeatures,
    area_weighted_mean,
    heat_kernel_signature,
    hks_times,
    implicit_diffusion,
    spectral_diffusion,
    tangent_gradients,
    xyz_features,
)
from lego.mage.model import MAGE, MAGEConfig
from lego.mage.operators import (
    CLOUD_NEIGHBORS,
    OPERATOR_VERSION,
    SurfaceOperators,
    TorchOperators,
    clear_operator_cache,
    default_cache_dir,
    operator_key,
    surface_operators,
    tangent_frames,
)
from lego.mage.train import MAGE_REMESH_KINDS, MAGETrainConfig, Topology, evaluate_mage, topology_pool, train_mage

__all__ = [
    "SurfaceOperators", "TorchOperators", "surface_operators", "operator_key", "tangent_frames",
    "default_cache_dir", "clear_operator_cache", "OPERATOR_VERSION", "CLOUD_NEIGHBORS",
    "spectral_diffusion", "implicit_diffusion", "tangent_gradients", "LearnedTimeDiffusion",
    "SpatialGradientFeatures", "MiniMLP", "DiffusionNetBlock", "DiffusionNetConfig", "DiffusionNet",
    "area_weighted_mean", "xyz_features", "heat_kernel_signature", "hks_times", "DIFFUSION_METHODS",
    "MAGEConfig", "MAGE", "MAGETrainConfig", "Topology", "topology_pool", "train_mage", "evaluate_mage",
    "MAGE_REMESH_KINDS",
]
