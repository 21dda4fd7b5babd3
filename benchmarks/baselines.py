"""The baselines against the procedural ground truth: D_S, the copy, Deformation Transfer, the shipped D_Ts.

For each style, on the 10 held-out identities of ``lego.metrics.stylization_errors``
(neutral, and with random expressions), the vertex RMSE against
style(FLAME(beta, psi)) as a fraction of the style's own displacement RMS
(1.0 is what doing nothing costs), for:

- D_S (no style): the untouched D_S(z);
- copy M_T - M_S: ``TransferNetwork(ds, CopyTransfer.of(exemplar))``, D_S(z) + (M_T - M_S);
- Deformation Transfer: ``TransferNetwork(ds, DeformationTransfer.of(...))``, the
  exemplar's per-triangle deformation gradients transferred onto D_S(z)
  (Sumner & Popovic 2004; ``--area`` adds the area-weighted variant);
- landmark field: ``TransferNetwork(ds, LandmarkField.of(...))`` (beyond the paper), the
  exemplar's displacement refitted as a field anchored to the face's landmarks;
- field + DT hybrid: ``TransferNetwork(ds, HybridTransfer.of(...))`` (beyond the paper), the field
  where it fits the exemplar, Deformation Transfer where the field would only copy;
- D_T tiny preset: ``data/synthetic/styles/dt_STYLE_tiny.pt`` (LeGO's losses at CPU size);
- D_T copy preset: ``data/synthetic/styles/dt_STYLE_copy.pt`` (the copy as a network);
- D_T hybrid preset: ``data/synthetic/styles/dt_STYLE_hybrid.pt`` (the hybrid as a network);
- D_T auto preset: ``data/synthetic/styles/dt_STYLE_auto.pt`` (the hybrid at the field settings
  three validation pairs chose, as a network: what ``lego stylize`` loads).

With ``--inside``, also the neutral error at 5,000 random points *inside* the template's
triangles (what a desired topology asks for), against the true face's surface there
stylized: the two D_Ts deform the points themselves; the copy and Deformation
Transfer, defined at vertices only, interpolate their vertices' result barycentrically.

With ``--random-warps N``, also the same comparison on N warps of
``lego.styles.random_style_warp`` instead of the named styles (``lego.metrics.random_warp_errors``): each warp of the
exemplar identity is the pair, and the same warp of 10 held-out faces is the
truth. This is on the true faces, so it measures the transfer alone. The named
styles are built from Gaussians around landmarks, which is the landmark field's
prior; the random warps are mostly bumps that ride on a vertex, which is the copy's.

    python benchmarks/baselines.py [--model tiny|ict] [--styles goblin,elf] [--area] [--inside] [--random-warps 20]
                                   [--out FILE]

About 40 seconds in all on 2 shared CPU cores (no training; Deformation Transfer
factorizes one sparse 2289 x 2289 system per face, about 40 ms).
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from style_tables import print_mean_over_styles  # benchmarks/style_tables.py, beside this script

from lego.assets import dt_path, head_files, load_exemplar, load_model
from lego.checkpoints import load_dt, load_network
from lego.metrics import HELD_OUT_SEED, held_out_coefficients, random_warp_errors, stylization_errors
from lego.styles import STYLE_STRENGTHS, STYLES, Anchors, apply_style
from lego.transfers import CopyTransfer, DeformationTransfer, HybridTransfer, LandmarkField, TransferNetwork


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--styles", default=",".join(STYLES), help="comma-separated style names")
    parser.add_argument("--area", action="store_true", help="also the area-weighted Deformation Transfer")
    parser.add_argument("--inside", action="store_true", help="also the error at points inside the triangles")
    parser.add_argument("--random-warps", type=int, default=0, metavar="N",
                        help="also compare the transfers on N random warps (true faces, about 1 s a warp)")
    parser.add_argument("--out", default=None, help="also write the table as JSON here")
    parser.add_argument("--model", default="tiny", choices=("tiny", "ict"),
                        help="the shipped head (ict: its D_T rows are the presets it ships, auto)")
    args = parser.parse_args()
    model = load_model(args.model)
    ds, _ = load_network(head_files(args.model).ds_path())
    table: dict[str, dict[str, dict[str, float]]] = {}
    for style in args.styles.split(","):
        exemplar = load_exemplar(style, args.model)
        methods: dict[str, torch.nn.Module] = {
            "D_S (no style)": ds,
            "copy M_T - M_S": TransferNetwork(ds, CopyTransfer.of(exemplar)),
            "Deformation Transfer": TransferNetwork(ds, DeformationTransfer.of(exemplar, model.faces)),
            "landmark field": TransferNetwork(ds, LandmarkField.of(model, exemplar)),
            "field + DT hybrid": TransferNetwork(ds, HybridTransfer.of(model, exemplar)),
        }
        if args.area:
            methods["DT area-weighted"] = TransferNetwork(ds, DeformationTransfer.of(exemplar, model.faces, weighting="area"))
        for preset in ("tiny", "copy", "hybrid", "auto"):
            path = dt_path(style, preset, args.model)
            if path.is_file():  # the ICT head ships the auto preset's only
                methods[f"D_T {preset} preset"] = load_dt(path, ds)[0]
        rows = {}
        for name, net in methods.items():
            start = time.perf_counter()
            errors = stylization_errors(net, model, style)
            rows[name] = {**{k: round(v, 4) for k, v in errors.items()},
                          "eval_seconds": round(time.perf_counter() - start, 2)}
            if args.inside:
                rows[name]["inside_frac"] = round(inside_error(net, model, style, by_points=name.startswith("D_T")), 4)
        table[style] = rows
        print(f"\n{style}: style displacement {rows['D_S (no style)']['style_rms_mm']:.2f} mm RMS")
        print(f"  {'':22s} {'neutral mm (frac)':>18s} {'expressive mm (frac)':>21s} {'eval s':>7s}")
        for name, r in rows.items():
            inside = f"   inside the triangles {r['inside_frac']:5.3f}" if args.inside else ""
            print(f"  {name:22s} {r['neutral_mm']:8.2f} ({r['neutral_frac']:5.2f})   "
                  f"{r['expressive_mm']:8.2f} ({r['expressive_frac']:5.2f})   {r['eval_seconds']:7.2f}{inside}")
    print_mean_over_styles(table, width=22)
    if args.random_warps:
        warps = random_warp_errors(model, args.random_warps)
        print(f"\n{args.random_warps} random warps, 10 held-out true faces, neutral (fraction of each warp's displacement):")
        for name, fracs in warps.items():
            wins = sum(f < c for f, c in zip(fracs, warps["copy M_T - M_S"]))
            versus = "" if name.startswith("copy") else f"   better than the copy on {wins} of {len(fracs)}"
            print(f"  {name:22s} {sum(fracs) / len(fracs):5.3f}{versus}")
        table["random warps"] = {name: {"neutral_frac_per_warp": [round(f, 4) for f in fracs]}
                                 for name, fracs in warps.items()}
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(table, fh, indent=2)


@torch.no_grad()
def inside_error(net, model, style: str, *, by_points: bool, n_points: int = 5000, seed: int = 0) -> float:
    """Neutral RMS error at random points inside the template's triangles, as a fraction of the
    style's displacement at the vertices: the true face there (its mesh is exact between
    vertices) stylized with its own landmarks, against ``net.deform_mesh(points)`` when
    ``by_points`` (a D_T), else the barycentric interpolation of ``net``'s vertices."""
    beta, psi = held_out_coefficients(model, 10, seed=HELD_OUT_SEED + 1)  # the faces of stylization_errors
    psi = torch.zeros_like(psi)
    g = torch.Generator().manual_seed(seed)
    tri = model.faces[torch.randint(len(model.faces), (n_points,), generator=g)]  # (P, 3)
    w = -torch.log(torch.rand(n_points, 3, generator=g))  # uniform barycentric weights (Dirichlet(1, 1, 1))
    w = (w / w.sum(1, keepdim=True))[None, :, :, None]

    def inside(verts: torch.Tensor) -> torch.Tensor:  # (B, N, 3) -> (B, P, 3)
        return (verts[:, tri] * w).sum(2)

    true = model(beta, psi)
    at = inside(true)
    strengths = STYLE_STRENGTHS.get(model.name, {}).get(style, {})
    truth = at + STYLES[style].displacement(at, Anchors.of(model, true), **strengths)
    z = net.encode(beta, psi)
    pred = net.deform_mesh(inside(model.v_template[None])[0], z) if by_points else inside(net.deform_template(model, z))
    style_rms = (apply_style(style, model, true) - true).square().sum(-1).mean().sqrt()
    return float((pred - truth).square().sum(-1).mean().sqrt() / style_rms)


if __name__ == "__main__":
    main()
