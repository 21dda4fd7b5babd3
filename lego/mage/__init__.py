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
* :mod:`lego.mage.files`: :func:`load_mage` and :func:`save_mage` (the shipped one: ``lego.assets.load_mage()``);
* :mod:`lego.mage.align`: :func:`align_to_template`, for faces in another frame or unit;
* :mod:`lego.mage.fit`: :func:`refine_latent`, a polish of MAGE's latent on the input (beyond the paper);
* :mod:`lego.mage.quality`: the per-input-kind errors of ``benchmarks/mage_quality.py``.

The front door, for a face in any topology::

    mage = lego.assets.load_mage()          # bound to the shipped D_S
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
from lego.mage.files import load_mage, save_mage
from lego.mage.fit import DEFAULT_REFINE_STEPS, refine_latent
from lego.mage.layers import DiffusionNet, DiffusionNetConfig
from lego.mage.model import MAGE, MAGEConfig
from lego.mage.operators import clear_operator_cache, surface_operators
from lego.mage.train import MAGETrainConfig, PoolConfig, evaluate_mage, topology_pool, train_mage

__all__ = [
    "Alignment", "align_to_template", "load_mage", "save_mage", "DEFAULT_REFINE_STEPS", "refine_latent", "DiffusionNet", "DiffusionNetConfig", "MAGE", "MAGEConfig", "clear_operator_cache", "surface_operators", "MAGETrainConfig", "PoolConfig", "evaluate_mage", "topology_pool", "train_mage",
]
