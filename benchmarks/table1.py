"""The paper's Table 1 analogue: LeGO, its ablations and the baselines, on every shipped style.

Rows, each a stylizing method measured on the 10 held-out identities of
``lego.metrics.stylization_errors`` (the same faces for every row):

- ``LeGO (tiny preset)``: ``data/synthetic/styles/dt_STYLE_tiny.pt``, the paper's losses at CPU size;
- ``copy preset D_T``: ``data/synthetic/styles/dt_STYLE_copy.pt`` (beyond the paper: fitted to
  carry the exemplar's offset to every face, no image losses);
- ``hybrid preset D_T``: ``data/synthetic/styles/dt_STYLE_hybrid.pt`` (beyond the paper: the same
  fit to the field blended with Deformation Transfer, ``lego.transfers.HybridTransfer``);
- ``auto preset D_T``: ``data/synthetic/styles/dt_STYLE_auto.pt``, the D_T ``lego stylize`` loads
  (beyond the paper: the hybrid preset's transfer at the field settings three validation pairs of the
  style chose, fitted longer, on the model's own faces: ``lego.recipes.RECIPES["auto"]``;
  ``lego finetune --style STYLE --preset auto``);
- the paper's three ablations, fine-tuned here with the tiny file's own recipe
  (its stored ``finetune_config``) and one switch changed: ``w/o L_style``,
  ``direct L_style``, ``w/o hierarchical``;
- with ``--paper``, the paper's recipe (``FinetuneConfig.preset("paper")``: the whole
  hypernetwork, the official weights), cut to ``--paper-steps`` steps on a CPU;
- ``Deformation Transfer`` (Sumner & Popovic 2004) and the ``copy M_T - M_S`` baselines
  of ``lego.transfers``, and ``D_S (no style)``;
- ``landmark field``: ``TransferNetwork(ds, LandmarkField.of(...))`` (beyond the paper), the
  exemplar's displacement refitted as a field anchored to the face's landmarks;
- ``field + DT hybrid``: ``TransferNetwork(ds, HybridTransfer.of(...))`` (beyond the paper), the field
  where its Gaussians fit the exemplar, Deformation Transfer where the field would only copy;
  ``validated hybrid``: the same at the auto preset's field settings (the transfer it is fitted to);
- ``auto preset D_T via MAGE (KIND)``: what ``lego stylize`` does, the default preset's D_T on the
  latent read from the face given as a simplified mesh or a 3k noisy point cloud (no 3DMM
  coefficients, foreign topology): MAGE, then ``lego.mage.refine_latent``; ``auto preset D_T
  via MAGE alone (KIND)``: MAGE's latent unrefined, the paper's feed-forward path.

Columns: ``clip_sp``, ``clip_ip`` and their mean (``lego.metrics.stylization_scores``,
the tiny encoder, neutral faces; higher is better), and the ground truth
(``stylization_errors``): neutral / expressive vertex error as a fraction of the
style's own displacement against style(true face) (``neutral_frac``) and against
style(D_S(z)) (``neutral_vs_ds_frac``: the transfer alone), and the expression
displacement's error as a fraction of its size (``expression_frac``; lower is better).

    python benchmarks/table1.py [--styles goblin,elf] [--paper] [--no-ablations] [--out FILE | --no-write] [--resume]
    python benchmarks/table1.py --only 'copy preset*'   # re-measure some rows of OUT, keep the rest

Writes ``data/synthetic/table1.json`` by default. About 2 minutes per fine-tuning run
on 2 CPU cores, so about 35 minutes for all five styles with the ablations.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import platform
import time
from pathlib import Path

import torch

from lego.assets import DEFAULT_STYLE_PRESET, dt_path, head_files, load_encoder, load_exemplar, load_mage, load_model
from lego.checkpoints import load_dt, load_network
from lego.distill import DistillConfig
from lego.finetune import ABLATIONS, FinetuneConfig, finetune
from lego.mage import DEFAULT_REFINE_STEPS
from lego.mage.quality import evaluation_inputs
from lego.metrics import stylization_errors
from lego.render import HierarchicalRig
from lego.scores import stylization_scores
from lego.styles import STYLES
from lego.stylize import Stylizer
from lego.transfers import CopyTransfer, DeformationTransfer, HybridTransfer, LandmarkField, TransferNetwork
from lego.utils import seed_everything

MAGE_KINDS = ("simplified", "cloud")


class ThroughMAGE(torch.nn.Module):
    """A stylizing network fed by MAGE: ``encode(beta, psi)`` builds each true face, gives it as one
    input kind of ``lego.mage.quality`` (foreign topology or a cloud) to ``stylizer.encode`` (MAGE,
    then ``refine_steps`` of refinement: what ``lego stylize`` does) and returns that latent;
    ``deform_template`` is the network's. The coefficients never reach D_T.

    ``latents`` is a cache shared between instances: the latent of a face does not
    depend on the style, so every style after the first reuses it."""

    def __init__(self, net: torch.nn.Module, stylizer: Stylizer, kind: str, latents: dict, seed: int = 0) -> None:
        super().__init__()
        self.net, self.stylizer, self.kind, self.latents, self.seed = net, stylizer, kind, latents, seed
        self.input = evaluation_inputs(stylizer.model, (kind,), seed=seed)[kind]

    def encode(self, shape: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        import numpy as np

        key = (self.kind, self.stylizer.refine_steps, shape.cpu().numpy().tobytes(), expression.cpu().numpy().tobytes())
        if key not in self.latents:
            rng = np.random.default_rng(self.seed)
            model = self.stylizer.model
            truth = model(shape, expression).detach().double().cpu().numpy()
            self.latents[key] = torch.cat([self.stylizer.encode(self.input.verts_on(model.faces.cpu().numpy(), v, rng),
                                                                self.input.faces) for v in truth])
        return self.latents[key]

    def deform_template(self, model, z: torch.Tensor) -> torch.Tensor:
        return self.net.deform_template(model, z)


def measure(net, model, style, exemplar, encoder, rig, ds) -> dict[str, float]:
    start = time.perf_counter()
    e = stylization_errors(net, model, style, ds=ds)
    row = {**stylization_scores(net, model, exemplar, encoder, rig),
           **{k: e[k] for k in ("neutral_frac", "expressive_frac", "neutral_vs_ds_frac", "expressive_vs_ds_frac",
                                "floor_neutral_frac", "floor_expressive_frac", "neutral_mm", "expressive_mm",
                                "style_rms_mm")},
           "expression_frac": e["expression_mm"] / e["expression_rms_mm"]}
    row = {k: round(float(v), 4) for k, v in row.items()}
    row["eval_seconds"] = round(time.perf_counter() - start, 1)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--styles", default=",".join(STYLES), help="comma-separated style names")
    parser.add_argument("--no-ablations", action="store_true", help="skip the fine-tuned ablation rows")
    parser.add_argument("--paper", action="store_true", help="add the paper's recipe (fine-tuned here)")
    parser.add_argument("--paper-steps", type=int, default=300, help="steps of the --paper row (preset: 2000)")
    parser.add_argument("--no-mage", action="store_true", help="skip the rows through MAGE")
    parser.add_argument("--out", type=Path, default=head_files("tiny").folder() / "table1.json")
    parser.add_argument("--no-write", action="store_true", help="print only")
    parser.add_argument("--resume", action="store_true",
                        help="keep the styles already measured in OUT.partial.json (written after each style)")
    parser.add_argument("--only", default=None, metavar="PATTERN",
                        help="measure only the rows whose name matches this shell pattern, keep OUT's other rows")
    args = parser.parse_args()
    if args.only is not None and not args.out.is_file():
        parser.error(f"--only updates rows of an existing table, and {args.out} does not exist")
    partial = args.out.with_suffix(".partial.json")
    seed_everything(0)
    model = load_model("tiny")
    ds, _ = load_network(head_files("tiny").ds_path())
    encoder = load_encoder()
    mage = None if args.no_mage else load_mage(ds=ds)
    table: dict[str, dict[str, dict[str, float]]] = {}
    recipes: dict[str, dict] = {}
    kept: dict[str, dict[str, dict[str, float]]] = {}
    if args.only is not None:
        previous = json.loads(args.out.read_text())
        kept, recipes = previous["styles"], previous.get("recipes", {})
    latents: dict = {}
    if args.resume and partial.exists():
        done = json.loads(partial.read_text())
        table, recipes = done["styles"], done["recipes"]
        print(f"resuming: {sorted(table)} already measured", flush=True)
    for style in args.styles.split(","):
        if style in table:
            continue
        exemplar = load_exemplar(style)
        dt, payload = load_dt(dt_path(style, "tiny"), ds)
        shipped = FinetuneConfig.from_dict(payload["extra"]["finetune_config"])
        dt_copy, payload_copy = load_dt(dt_path(style, "copy"), ds)
        rig = HierarchicalRig.default(model, image_size=64)
        eval_rig = HierarchicalRig.default(model, image_size=64, jitter=None)
        dt_hybrid, payload_hybrid = load_dt(dt_path(style, "hybrid"), ds)
        dt_auto, payload_auto = load_dt(dt_path(style, "auto"), ds)
        auto = DistillConfig.from_dict(payload_auto["extra"]["distill_config"])
        recipes[style] = {"tiny": shipped.to_dict(), "copy": payload_copy["extra"]["distill_config"],
                          "hybrid": payload_hybrid["extra"]["distill_config"], "auto": auto.to_dict()}
        methods: dict[str, torch.nn.Module] = {"LeGO (tiny preset)": dt, "copy preset D_T": dt_copy,
                                               "hybrid preset D_T": dt_hybrid, "auto preset D_T": dt_auto}
        runs: dict[str, FinetuneConfig] = {}
        if not args.no_ablations:  # (the names are filtered by --only below)
            runs.update({name: dataclasses.replace(shipped, **change) for name, change in ABLATIONS.items()})
        if args.paper:
            runs[f"paper recipe ({args.paper_steps} steps)"] = FinetuneConfig.preset("paper", steps=args.paper_steps,
                                                                                     seed=shipped.seed)
        if args.only is not None:
            runs = {name: config for name, config in runs.items() if fnmatch.fnmatchcase(name, args.only)}
        fit_seconds = {}
        for name, config in runs.items():
            start = time.perf_counter()
            methods[name] = finetune(ds, exemplar, rig, encoder, config, model=model, progress=False)[0]
            fit_seconds[name] = round(time.perf_counter() - start, 1)
        methods["Deformation Transfer"] = TransferNetwork(ds, DeformationTransfer.of(exemplar, model.faces))
        methods["copy M_T - M_S"] = TransferNetwork(ds, CopyTransfer.of(exemplar))
        methods["landmark field"] = TransferNetwork(ds, LandmarkField.of(model, exemplar))
        methods["field + DT hybrid"] = TransferNetwork(ds, HybridTransfer.of(model, exemplar))
        # The transfer the auto D_T was fitted to: the hybrid at its settings, or the copy if that was chosen
        # (every style needs every row for the mean).
        methods["validated hybrid (no network)"] = (
            TransferNetwork(ds, HybridTransfer.of(model, exemplar, **auto.field.kwargs()))
            if auto.transfer == "hybrid" else TransferNetwork(ds, CopyTransfer.of(exemplar)))
        methods["D_S (no style)"] = ds
        if mage is not None:
            for kind in MAGE_KINDS:
                for name, steps in ((f"{DEFAULT_STYLE_PRESET} preset D_T via MAGE ({kind})", DEFAULT_REFINE_STEPS),
                                    (f"{DEFAULT_STYLE_PRESET} preset D_T via MAGE alone ({kind})", 0)):
                    methods[name] = ThroughMAGE(methods[f"{DEFAULT_STYLE_PRESET} preset D_T"],
                                                Stylizer(model, ds, mage, refine_steps=steps), kind, latents)
        rows = dict(kept.get(style, {}))
        for name, net in methods.items():
            if args.only is not None and not fnmatch.fnmatchcase(name, args.only):
                continue
            rows[name] = measure(net, model, style, exemplar, encoder, eval_rig, ds)
            if name in fit_seconds:
                rows[name]["fit_seconds"] = fit_seconds[name]
        table[style] = rows
        if not args.no_write:
            partial.write_text(json.dumps({"styles": table, "recipes": recipes}, indent=1))
        print(f"\n{style}: style displacement {rows['D_S (no style)']['style_rms_mm']:.2f} mm RMS", flush=True)
        print_rows(rows)
    for style, rows in kept.items():  # --only: the styles not measured now stay as they were
        table.setdefault(style, rows)
    mean = {name: {k: round(sum(table[s][name][k] for s in table) / len(table), 4)
                   for k in next(iter(table.values()))[name] if k not in ("eval_seconds", "fit_seconds")}
            for name in next(iter(table.values()))}
    print("\nmean over styles:")
    print_rows(mean)
    if not args.no_write:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"styles": table, "mean": mean, "recipes": recipes, "faces": 10,
                                   "encoder": "tiny",
                                   # summed over rows, so a resumed run reports the whole table's cost
                                   "seconds": round(sum(r.get("eval_seconds", 0) + r.get("fit_seconds", 0)
                                                        for rows in table.values() for r in rows.values()), 1),
                                   "torch": torch.__version__, "machine": platform.machine()}, indent=1))
        tmp.replace(args.out)
        partial.unlink(missing_ok=True)
        print(f"\nwrote {args.out}")


def print_rows(rows: dict[str, dict[str, float]]) -> None:
    print(f"  {'':44s} {'SP':>6s} {'IP':>6s} {'mean':>6s} | {'neutral':>7s} {'expr':>6s} | "
          f"{'vs D_S n':>8s} {'e':>6s} | {'expr.':>6s}")
    for name, r in rows.items():
        print(f"  {name:44s} {r['clip_sp']:6.3f} {r['clip_ip']:6.3f} {r['clip_mean']:6.3f} | "
              f"{r['neutral_frac']:7.3f} {r['expressive_frac']:6.3f} | {r['neutral_vs_ds_frac']:8.3f} "
              f"{r['expressive_vs_ds_frac']:6.3f} | {r['expression_frac']:6.3f}")


if __name__ == "__main__":
    main()
