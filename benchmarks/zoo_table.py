"""Fidelity on styles lego did not make: every transfer on every family of the style zoo, held out by family.

For both heads, each of ``lego.style_zoo``'s seven families at strength 1 with seeds 0-2 turns the
exemplar identity into the pair; the same style of 10 held-out identities, neutral and with random
expressions, is the truth (``lego.protocol.zoo_errors``; the true faces, so the transfer alone). Rows:

- the copy and Deformation Transfer (the baselines; their better one per family is the oracle);
- the landmark field and the hybrid (beyond the paper, built around the named styles' prior);
- the split (``lego.transfers.SplitTransfer``) at each detail length of ``SPLIT_CANDIDATES``;
- ``--networks tiny,ict``: the ``oneshot`` recipe's D_T (a network fitted to the split, on D_S's faces),
  one seed per family (about 80 s a family on the tiny head, 2 cores), beside the copy, Deformation
  Transfer and the split applied to the same D_S(z) (the same D_S floor under all four).

The protocol (``lego.protocol.leave_one_family_out``) chooses among the one-shot candidates on six
families (both heads' scores averaged) and scores the choice on the seventh; the ``oneshot`` recipe is
what it chooses with every family in. One shot throughout: no method sees a second pair of a style.

    python benchmarks/zoo_table.py [--heads tiny,ict] [--networks tiny,ict] [--out data/synthetic/style_zoo.json]

About 1 minute for the tiny head and 10 for ICT on 2 cores, one thread each (Deformation Transfer's solves),
and 9 more for ``--networks tiny``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lego.assets import head_files, load_model
from lego.checkpoints import load_network
from lego.distill import distill
from lego.exemplar import Exemplar, exemplar_coefficients
from lego.metrics import HELD_OUT_SEED, held_out_coefficients
from lego.protocol import better_baseline, family_scores, leave_one_family_out, style_left, zoo_errors, zoo_faces
from lego.recipes import RECIPES
from lego.style_zoo import FAMILIES, zoo_style
from lego.transfers import SPLIT_SMOOTHING, TransferNetwork, make_transfer

#: The detail lengths of the split the protocol chooses among, eye distances.
SPLIT_CANDIDATES = (0.15, 0.25, 0.35, 0.5)
BASELINES = ("copy", "dt")


def transfers() -> dict:
    out = {name: (lambda m, s, t, n=name: make_transfer(n, m, s, t)) for name in ("copy", "dt", "field", "hybrid")}
    for s in SPLIT_CANDIDATES:
        out[f"split {s:g}"] = lambda m, a, b, s=s: make_transfer("split", m, a, b, smoothing=s)
    return out


def network_rows(head: str, *, fit: bool = True) -> dict:
    """On D_S's faces (seed 0 of each family): the oneshot recipe's D_T fitted per family (``fit``), and the
    copy, Deformation Transfer and the split of D_S(z) it is measured beside (the same D_S floor under all):
    ``rows[name][family]["neutral" | "expressive"]``, per face of ``zoo_faces``' identities."""
    model = load_model(head)
    ds, _ = load_network(head_files(head).ds_path())
    beta, psi = held_out_coefficients(model, 10, seed=HELD_OUT_SEED + 1)  # zoo_faces' identities
    coefficients = exemplar_coefficients(model)
    source = model(*coefficients)[0]
    rows: dict = {}
    for family in FAMILIES:
        target = zoo_style(family, model, source, seed=0)
        nets = {f"{name} on D_S(z)": TransferNetwork(ds, make_transfer(name, model, source, target))
                for name in ("copy", "dt", "split")}
        if fit:
            pair = Exemplar(source=source, target=target, shape=coefficients[0], expression=coefficients[1],
                            style=f"zoo-{family}")
            start = time.perf_counter()
            nets["oneshot D_T"], _ = distill(ds, pair, RECIPES["oneshot"].config, model=model, progress=False)
            print(f"  {family}: the oneshot D_T fitted in {time.perf_counter() - start:.0f} s", flush=True)
        for name, net in nets.items():
            row = rows.setdefault(name, {}).setdefault(family, {})
            for kind, p in (("neutral", torch.zeros_like(psi)), ("expressive", psi)):
                with torch.no_grad():
                    face = model(beta, p)
                    truth = zoo_style(family, model, face, seed=0)
                    pred = net.deform_template(model, net.encode(beta, p))
                row[kind] = style_left(*(t.double().numpy() for t in (pred, truth, face))).tolist()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--heads", default="tiny,ict")
    parser.add_argument("--networks", default="", metavar="HEADS",
                        help="also fit the oneshot D_T per family on these heads (comma-separated: tiny,ict)")
    parser.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    args = parser.parse_args()
    heads = args.heads.split(",")
    per_head, scores = {}, {}
    for head in heads:
        start = time.perf_counter()
        model = load_model(head)
        errors = zoo_errors(model, transfers(), faces=zoo_faces(model))
        per_head[head] = errors
        scores[head] = family_scores(errors)
        print(f"{head}: {time.perf_counter() - start:.0f} s", flush=True)
        print_table(head, errors)
    mean = {name: {f: float(np.mean([scores[h][name][f] for h in heads])) for f in FAMILIES} for name in transfers()}
    candidates = [n for n in transfers() if n not in BASELINES]
    held_out = leave_one_family_out(mean, candidates)
    best = better_baseline(mean, BASELINES)
    chosen_all = min(candidates, key=lambda c: np.mean(list(mean[c].values())))
    print("\nleave one family out (both heads' scores averaged; score = mean of neutral and expressive):")
    for c in held_out:
        print(f"  {c.family:10s} chose {c.chosen:10s} {c.score:.3f}   better baseline {best[c.family]:.3f}"
              f"   {c.score - best[c.family]:+.3f}")
    ratio = np.mean([c.score for c in held_out]) / np.mean(list(best.values()))
    worst = max(c.score - best[c.family] for c in held_out)
    print(f"  held-out mean {np.mean([c.score for c in held_out]):.3f} against the better baseline's "
          f"{np.mean(list(best.values())):.3f}: {ratio:.3f}x; worst family {worst:+.3f}")
    print(f"  with every family in it chooses {chosen_all} (the oneshot recipe uses split {SPLIT_SMOOTHING:g})")
    result = {"heads": heads, "families": list(FAMILIES), "errors": per_head, "scores": scores, "mean_scores": mean,
              "held_out": [c.__dict__ for c in held_out], "better_baseline": best, "held_out_ratio": float(ratio),
              "worst_excess": float(worst), "chosen_all": chosen_all}
    for head in filter(None, args.networks.split(",")):
        print(f"\nthe oneshot recipe's D_T on the {head} head (seed 0 per family):")
        result.setdefault("networks", {})[head] = network_rows(head)
        print_table(f"{head} (on D_S(z), seed 0)", result["networks"][head])
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.out}")


def print_table(head: str, errors: dict) -> None:
    print(f"\n{head}: fraction of the style left, neutral / with expressions")
    print(f"  {'':24s}" + "".join(f"{f:>15s}" for f in FAMILIES))
    for name, by_family in errors.items():
        cells = "".join(f"  {np.mean(by_family[f]['neutral']):5.3f} / {np.mean(by_family[f]['expressive']):5.3f}"
                        if f in by_family else f"{'':15s}" for f in FAMILIES)
        print(f"  {name:24s}{cells}")


if __name__ == "__main__":
    main()
