"""MAGE, the mesh-agnostic encoder: a face in any topology (mesh or point cloud) to D_S's latent.

Its core is DiffusionNet (Sharp et al., "DiffusionNet: Discretization Agnostic
Learning on Surfaces", ACM TOG 2022), written here from the paper:

* :mod:`lego.mage.operators`: per-surface geometry (mass, cotangent Laplacian,
  its first ``k`` eigenpairs, tangent frames and gradient matrices), cached in
  memory and on disk by content;
* :mod:`lego.mage.layers`: learned-time diffusion, gradient features, the
  DiffusionNet block and network, area-weighted pooling, xyz and HKS inputs;
* :mod:`lego.mage.model`: :class:`MAGE` itself (identity and expression
  DiffusionNets, ID2ID / exp2exp, the latent mapper, the template-offset inputs);
* :mod:`lego.mage.train`: ``L_enc`` training over random topologies;
* :mod:`lego.mage.files`: :func:`load_mage` (the shipped tiny one) and :func:`save_mage`;
* :mod:`lego.mage.align`: :func:`align_to_template`, for faces in another frame or unit;
* :mod:`lego.mage.fit`: :func:`refine_latent`, a polish of MAGE's latent on the input (beyond the paper);
* :mod:`lego.mage.quality`: the per-input-kind errors of ``benchmarks/mage_quality.py``.

The front door, for a face in any topology::

    mage = load_mage()                      # bound to the shipped D_S
    z = mage.encode(verts, faces)           # (1, Z); faces=None for a point cloud
    verts_out = ds.deform_template(model, z)

Typical use, one surface at a time::

    ops = surface_operators(verts, faces, k=cfg.k).to_torch(device)
    net = DiffusionNet(DiffusionNetConfig.tiny(out_channels=64)).to(device)
    x = xyz_features(torch.as_tensor(verts), ops.mass)
    z = area_weighted_mean(net(x, ops), ops.mass)  # (64,)
"""

from __future__ import annotations

from lego.mage.align import Alignment, align_to_template
from lego.mage.files import (
    MAGE_FILE,
    MAGE_KIND,
    load_mage,
    mage_path,
    read_mage,
    save_mage,
)
from lego.mage.fit import DEFAULT_REFINE_STEPS, refine_latent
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
    lumped_mass,
    operator_key,
    surface_operators,
    tangent_frames,
)
from lego.mage.train import (
    MAGE_REMESH_KINDS,
    MAGETrainConfig,
    Topology,
    evaluate_mage,
    operator_bank,
    run_mage_training,
    topology_pool,
    train_mage,
    warm_start_projection,
)

__all__ = [
    "SurfaceOperators", "TorchOperators", "surface_operators", "operator_key", "tangent_frames",
    "default_cache_dir", "clear_operator_cache", "OPERATOR_VERSION", "CLOUD_NEIGHBORS",
    "spectral_diffusion", "implicit_diffusion", "tangent_gradients", "LearnedTimeDiffusion",
    "SpatialGradientFeatures", "MiniMLP", "DiffusionNetBlock", "DiffusionNetConfig", "DiffusionNet",
    "area_weighted_mean", "xyz_features", "heat_kernel_signature", "hks_times", "DIFFUSION_METHODS",
    "MAGEConfig", "MAGE", "MAGETrainConfig", "Topology", "topology_pool", "train_mage", "evaluate_mage",
    "MAGE_REMESH_KINDS", "operator_bank", "warm_start_projection", "run_mage_training", "lumped_mass",
    "load_mage", "save_mage", "read_mage", "mage_path", "MAGE_FILE", "MAGE_KIND",
    "Alignment", "align_to_template", "refine_latent", "DEFAULT_REFINE_STEPS",
]
