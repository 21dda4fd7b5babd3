"""Which prior transfers one exemplar best: the copy, Deformation Transfer, the landmark field and its variants.

Every transfer here fits the exemplar pair exactly, so one exemplar cannot tell
them apart; what differs is how each carries the displacement to a face it has
not seen. This compares them on the true faces (no D_S: the transfer alone),
against the procedural truth, as a fraction of the style's displacement:

- on the five named styles, 10 held-out faces (those of
  ``lego.metrics.stylization_errors``), neutral and with expressions;
- on ``--warps N`` random warps (``lego.metrics.random_warp``: the pairs and
  faces of ``lego.metrics.random_warp_errors``), neutral.

The transfers:

- ``copy``: M_T - M_S added vertex by vertex;
- ``DT``: ``lego.transfers.DeformationTransfer``;
- ``field``: ``lego.transfers.LandmarkField`` as shipped (width 0.3, grid 0.5, ridge 1e-2),
  and with one of its settings changed (``field ridge=...`` and so on);
- ``field, DT residual``: the field, with what it leaves on the exemplar carried by
  Deformation Transfer instead of the copy;
- ``field + DT hybrid``: ``lego.transfers.HybridTransfer``, the field where its Gaussians
  fit the exemplar's displacement, Deformation Transfer where the field would only copy
  (the ``hybrid`` preset's prior);
- ``mean of P + Q``: the average of the transfers named (an equal-weight average of
  priors that all fit the exemplar exactly).

The last columns: on how many of the five styles the transfer beats both the copy
and Deformation Transfer, neutral and with expressions; and on how many warps it
beats the copy.

Then what a second exemplar would decide: the same style (or warp) made on one more
identity (``lego.exemplar.second_exemplar``'s, in no other face set) is a validation
pair, and for each style and warp the transfer with the lowest error on it is chosen. Its error on the
held-out faces is set beside the copy's and the best single transfer's.

Last, ``lego.transfers.choose_prior`` as ``lego finetune --preset auto`` runs it: on the three
validation pairs of ``lego.exemplar.validation_exemplars`` it chooses the copy or the hybrid
at one of ``HYBRID_SETTINGS`` (the field's ridge, width and grid of centres), for each style and
warp; the chosen transfer's error on the held-out faces, neutral and with expressions.

    python benchmarks/priors.py [--warps 20] [--out FILE]

About 10 minutes on one core, measured with the test suite on the second (Deformation Transfer
factorizes a sparse system per face, and ``choose_prior`` tries 5x5x5 fields for each style and warp).
"""

from __future__ import annotations

import argparse
import json
from typing import Callable

import numpy as np
import torch

from lego.assets import load_model
from lego.exemplar import exemplar_coefficients, make_exemplar, second_exemplar_coefficients, validation_exemplars
from lego.metrics import HELD_OUT_SEED, held_out_coefficients, random_warp
from lego.morphable import MorphableModel
from lego.styles import STYLES, apply_style
from lego.transfers import DeformationTransfer, HybridTransfer, LandmarkField, choose_prior

Transfer = Callable[[np.ndarray], np.ndarray]  # (N, 3) face -> (N, 3) stylized face, meters

FIELD_VARIANTS = {"field": {}, "field ridge=1e-3": {"ridge": 1e-3}, "field ridge=1e-1": {"ridge": 1e-1},
                  "field width=0.25": {"width": 0.25}, "field width=0.4": {"width": 0.4}}
MEANS = {"mean of DT + field": ("DT", "field"), "mean of copy + field": ("copy", "field"),
         "mean of copy + DT + field": ("copy", "DT", "field")}


def transfers(model: MorphableModel, source: np.ndarray, target: np.ndarray) -> dict[str, Transfer]:
    """Every transfer of the pair M_S -> M_T compared here, by name."""
    offset = target - source
    dt = DeformationTransfer(source, target, model.faces)
    out: dict[str, Transfer] = {"copy": lambda x: x + offset, "DT": dt.transfer}
    fields = {name: LandmarkField(model, source, target, **kwargs) for name, kwargs in FIELD_VARIANTS.items()}
    for name, field in fields.items():
        out[name] = (lambda f: lambda x: x + f.displacement(x))(field)
    shipped = fields["field"]
    # The field's part alone moves M_S to M_T less the residual; DT carries the rest from there.
    rest = DeformationTransfer(target - shipped.residual, target, model.faces)
    out["field, DT residual"] = lambda x: rest.transfer(x + shipped.displacement(x) - shipped.residual)
    out["field + DT hybrid"] = HybridTransfer(model, source, target).transfer
    for name, parts in MEANS.items():
        out[name] = (lambda ps: lambda x: sum(out[p](x) for p in ps) / len(ps))(parts)
    return out


def fractions(by_name: dict[str, Transfer], faces: np.ndarray, truths: np.ndarray) -> dict[str, list[float]]:
    """Per face, each transfer's RMS error as a fraction of the truth's own displacement."""
    rms = lambda d: float(np.sqrt(np.square(d).sum(-1).mean()))  # noqa: E731
    return {name: [rms(transfer(x) - t) / rms(t - x) for x, t in zip(faces, truths)]
            for name, transfer in by_name.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--warps", type=int, default=20, help="random warps (0: the named styles only)")
    parser.add_argument("--out", default=None, help="also write the per-face fractions as JSON here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model("tiny")
    f64 = lambda t: t.detach().double().numpy()  # noqa: E731
    second = model(*second_exemplar_coefficients(model)).detach()  # (1, N, 3): the validation identity
    held_out = {column: model(*held_out_coefficients(model, 10, seed=HELD_OUT_SEED + 1, expression_std=std)).detach()
                for column, std in (("neutral", 0.0), ("expressive", 1.0))}
    named: dict[str, dict[str, dict[str, list[float]]]] = {}
    validation: dict[str, dict[str, list[float]]] = {}
    for style in STYLES:
        pair = make_exemplar(model, style)
        by_name = transfers(model, f64(pair.source), f64(pair.target))
        validation[style] = fractions(by_name, f64(second), f64(apply_style(style, model, second)))
        named[style] = {column: fractions(by_name, f64(faces), f64(apply_style(style, model, faces)))
                        for column, faces in held_out.items()}
    warps: list[dict[str, list[float]]] = []
    warp_validation: list[dict[str, list[float]]] = []
    if args.warps:
        source = model(*exemplar_coefficients(model))[0].detach()
        faces = model(*held_out_coefficients(model, 10, seed=HELD_OUT_SEED + 2, expression_std=0.0)).detach()
        for k in range(args.warps):
            warp = random_warp(model, k)
            by_name = transfers(model, f64(source), f64(warp(source)))
            warps.append(fractions(by_name, f64(faces), np.stack([f64(warp(x)) for x in faces])))
            warp_validation.append(fractions(by_name, f64(second), np.stack([f64(warp(x)) for x in second])))

    mean = lambda v: float(np.mean(v))  # noqa: E731
    names = list(next(iter(named.values()))["neutral"])
    print("The transfer alone (true faces), fraction of the style's displacement; named styles neutral,")
    print("their mean neutral / expressive, styles where it beats both copy and DT (both columns), random warps.")
    print(f"{'':26s} " + " ".join(f"{s:>7s}" for s in STYLES) + "   mean n / e   beats both   warps  beats copy")
    for name in names:
        per_style = [mean(named[s]["neutral"][name]) for s in STYLES]
        expr = mean([mean(named[s]["expressive"][name]) for s in STYLES])
        both = sum(all(mean(named[s][c][name]) < min(mean(named[s][c]["copy"]), mean(named[s][c]["DT"]))
                       for c in ("neutral", "expressive")) for s in STYLES)
        line = f"{name:26s} " + " ".join(f"{v:7.3f}" for v in per_style) + f"   {mean(per_style):.3f} / {expr:.3f}"
        line += f"   {both} of {len(STYLES)}"
        if warps:
            per_warp = [mean(w[name]) for w in warps]
            wins = sum(mean(w[name]) < mean(w["copy"]) for w in warps)
            line += f"    {mean(per_warp):.3f}  {wins:2d} of {len(warps)}"
        print(line)

    def chosen(val: dict[str, list[float]], among: list[str]) -> str:
        return min(among, key=lambda name: mean(val[name]))

    for label, among in (("the three priors (copy, DT, field)", ["copy", "DT", "field"]),
                         ("the copy and the hybrid", ["copy", "field + DT hybrid"]),
                         ("every transfer above", names)):
        print(f"\nChosen among {label} on a second exemplar (the lowest error on it), then on the held-out faces:")
        picks = {s: chosen(validation[s], among) for s in STYLES}
        for style in STYLES:
            n = {name: mean(v) for name, v in named[style]["neutral"].items()}
            print(f"  {style:8s} chose {picks[style]:26s} {n[picks[style]]:.3f}   (copy {n['copy']:.3f}, "
                  f"DT {n['DT']:.3f}, best {min(n, key=n.get)} {min(n.values()):.3f})")
        summary = {c: mean([mean(named[s][c][picks[s]]) for s in STYLES]) for c in ("neutral", "expressive")}
        print(f"  named styles, mean neutral / expressive: chosen {summary['neutral']:.3f} / "
              f"{summary['expressive']:.3f}")
        if warps:
            warp_picks = [chosen(v, among) for v in warp_validation]
            per_warp = [mean(w[p]) for w, p in zip(warps, warp_picks)]
            counts = {p: warp_picks.count(p) for p in dict.fromkeys(warp_picks)}
            best_fixed = min(among, key=lambda name: mean([mean(w[name]) for w in warps]))
            print(f"  random warps: chosen {mean(per_warp):.3f}, copy {mean([mean(w['copy']) for w in warps]):.3f}, "
                  f"best single transfer ({best_fixed}) {mean([mean(w[best_fixed]) for w in warps]):.3f}; "
                  f"choices: {', '.join(f'{p} {k}' for p, k in counts.items())}")
    validated = validated_choices(model, held_out, args.warps)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"named styles": named, "random warps": warps, "second exemplar": validation,
                       "second exemplar, random warps": warp_validation, "choose_prior": validated}, fh, indent=1)


def validated_choices(model: MorphableModel, held_out: dict[str, torch.Tensor], n_warps: int) -> dict:
    """``choose_prior`` on the three validation pairs for each style and warp, then the chosen
    transfer on the held-out faces; printed, and returned per style and warp."""
    f64 = lambda t: t.detach().double().numpy()  # noqa: E731
    rms = lambda d: np.sqrt(np.square(d).sum(-1).mean(-1))  # noqa: E731  per face

    def chosen_error(choice, source, target, faces, truths) -> float:
        out = (faces + (target - source) if choice.preset == "copy"
               else HybridTransfer(model, source, target, **choice.settings).transfer(faces))
        return float(np.mean(rms(out - truths) / rms(truths - faces)))

    print("\nChosen by lego.transfers.choose_prior on three validation pairs (the copy, or the hybrid at one of "
          "HYBRID_SETTINGS), then on the held-out faces (neutral / expressive):")
    out: dict = {"styles": {}, "warps": []}
    for style in STYLES:
        pair, pairs = make_exemplar(model, style), validation_exemplars(model, style)
        choice = choose_prior(model, pair.source, pair.target, torch.stack([p.source for p in pairs]),
                              torch.stack([p.target for p in pairs]))
        errors = {c: chosen_error(choice, f64(pair.source), f64(pair.target), f64(faces),
                                  f64(apply_style(style, model, faces))) for c, faces in held_out.items()}
        out["styles"][style] = {"choice": choice.label, **errors}
        print(f"  {style:8s} chose {choice.label:30s} {errors['neutral']:.3f} / {errors['expressive']:.3f}")
    mean = {c: float(np.mean([r[c] for r in out["styles"].values()])) for c in held_out}
    print(f"  named styles, mean neutral / expressive: {mean['neutral']:.3f} / {mean['expressive']:.3f}")
    if n_warps:
        source = model(*exemplar_coefficients(model))[0].detach()
        sources = torch.stack([p.source for p in validation_exemplars(model, "goblin")])  # the identities only
        faces = model(*held_out_coefficients(model, 10, seed=HELD_OUT_SEED + 2, expression_std=0.0)).detach()
        for k in range(n_warps):
            warp = random_warp(model, k)
            choice = choose_prior(model, source, warp(source), sources, torch.stack([warp(v) for v in sources]))
            truths = torch.stack([warp(x) for x in faces])
            copy = float(np.mean(rms(f64(faces + (warp(source) - source)) - f64(truths)) / rms(f64(truths - faces))))
            out["warps"].append({"choice": choice.label, "chosen": chosen_error(
                choice, f64(source), f64(warp(source)), f64(faces), f64(truths)), "copy": copy})
        labels = [w["choice"] for w in out["warps"]]
        print(f"  random warps: chosen {np.mean([w['chosen'] for w in out['warps']]):.3f}, copy "
              f"{np.mean([w['copy'] for w in out['warps']]):.3f}; the copy chosen for {labels.count('copy')} of "
              f"{len(labels)}")
    return out


if __name__ == "__main__":
    main()
