"""The style zoo's protocol: transfers scored on families of styles they were not chosen on.

A method that is tuned on the styles it is scored on flatters itself (the five named styles are the
landmark field's own prior). Here every choice is made on some of :mod:`lego.style_zoo`'s families and
scored on the one left out:

* :func:`zoo_errors` carries each family's style (strength 1, seeds :data:`ZOO_SEEDS`) from the
  exemplar identity onto held-out faces, neutral and with expressions, with every transfer asked for,
  and returns per face the fraction of the style left, ``RMS(prediction - truth) / RMS(truth - face)``;
* :func:`family_scores` averages it per (transfer, family), neutral and with expressions alike;
* :func:`leave_one_family_out` chooses, for each family, the candidate with the best mean score on the
  *other* families, and reports what it scores on the one held out; :func:`better_baseline` is the
  better of the copy and Deformation Transfer per family, the oracle a method must beat.

``benchmarks/zoo_table.py`` runs it on both heads and writes ``data/synthetic/style_zoo.json``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from lego.exemplar import exemplar_coefficients
from lego.metrics import HELD_OUT_SEED, held_out_coefficients
from lego.morphable import MorphableModel
from lego.style_zoo import FAMILIES, zoo_style
from lego.transfers import Transfer

__all__ = ["ZOO_SEEDS", "HeldOutChoice", "zoo_faces", "style_left", "zoo_errors", "family_scores",
           "leave_one_family_out", "better_baseline"]

#: The styles drawn per family (``zoo_style``'s seeds).
ZOO_SEEDS = (0, 1, 2)

#: A transfer of the pair ``(source, target)``, both ``(N, 3)`` meters, in the model's topology.
TransferFactory = Callable[[MorphableModel, torch.Tensor, torch.Tensor], Transfer]


@dataclass(frozen=True)
class HeldOutChoice:
    """What the protocol chose with a family held out, and what it scores there.

    Attributes:
        family: the family held out.
        chosen: the candidate with the best mean score on the other families.
        score: the chosen candidate's score on the held-out family (fraction of the style left).
    """

    family: str
    chosen: str
    score: float


@torch.no_grad()
def zoo_faces(model: MorphableModel, n: int = 10, seed: int = HELD_OUT_SEED + 1) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` held-out identities neutral and with random expressions: two ``(n, N, 3)`` tensors, meters
    (the identities of ``lego.metrics.stylization_errors``)."""
    beta, psi = held_out_coefficients(model, n, seed=seed)
    return model(beta, torch.zeros_like(psi)), model(beta, psi)


def style_left(prediction: np.ndarray, truth: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(B,)`` per face of ``(B, N, 3)`` arrays, the fraction of the style left:
    ``RMS(prediction - truth) / RMS(truth - face)`` over its vertices."""
    rms = lambda d: np.sqrt(np.square(d).sum(-1).mean(-1))  # noqa: E731
    return rms(prediction - truth) / rms(truth - faces)


@torch.no_grad()
def zoo_errors(model: MorphableModel, transfers: Mapping[str, TransferFactory], *,
               families: Sequence[str] = tuple(FAMILIES), seeds: Sequence[int] = ZOO_SEEDS,
               faces: tuple[torch.Tensor, torch.Tensor] | None = None,
               ) -> dict[str, dict[str, dict[str, list[float]]]]:
    """Every transfer on every family's styles, on the true faces (no D_S: the transfer alone).

    Args:
        transfers: name -> a function making the transfer of a pair (``lego.transfers.make_transfer``'s).
        families, seeds: the zoo styles (each seed of each family one style).
        faces: ``(neutral, expressive)`` faces, each ``(B, N, 3)`` meters; default :func:`zoo_faces`.
    Returns:
        ``errors[transfer][family]["neutral" | "expressive"]``: per face and seed (seed-major), the
        fraction of the style left.
    Raises:
        ValueError: no transfers, or an unknown family.
    """
    if not transfers:
        raise ValueError("give at least one transfer to score")
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"unknown zoo families {unknown}; choose from {', '.join(FAMILIES)}")
    source = model(*exemplar_coefficients(model))[0]
    neutral, expressive = faces if faces is not None else zoo_faces(model)
    kinds = {"neutral": neutral, "expressive": expressive}
    out: dict[str, dict[str, dict[str, list[float]]]] = {name: {} for name in transfers}
    for family in families:
        for seed in seeds:
            target = zoo_style(family, model, source, seed=seed)
            truths = {k: zoo_style(family, model, v, seed=seed).double().numpy() for k, v in kinds.items()}
            for name, make in transfers.items():
                transfer = make(model, source, target)
                row = out[name].setdefault(family, {"neutral": [], "expressive": []})
                for kind, v in kinds.items():
                    x = v.double().numpy()
                    prediction = np.asarray(transfer.transfer(x), dtype=np.float64)
                    row[kind].extend(style_left(prediction, truths[kind], x).tolist())
    return out


def family_scores(errors: Mapping[str, Mapping[str, Mapping[str, Sequence[float]]]]) -> dict[str, dict[str, float]]:
    """``scores[transfer][family]``: the mean of the neutral and the expressive mean fraction."""
    return {name: {family: 0.5 * (float(np.mean(e["neutral"])) + float(np.mean(e["expressive"])))
                   for family, e in by_family.items()} for name, by_family in errors.items()}


def leave_one_family_out(scores: Mapping[str, Mapping[str, float]], candidates: Sequence[str]) -> list[HeldOutChoice]:
    """For each family, the candidate with the lowest mean score over the other families, scored on it.

    Args:
        scores: ``scores[candidate][family]`` (:func:`family_scores`, or its mean over heads).
        candidates: the names the protocol may choose among (each in ``scores``).
    Raises:
        ValueError: no candidates, one without scores, candidates scored on different families, or
            fewer than two families (nothing would be left to choose on).
    """
    if not candidates:
        raise ValueError("give at least one candidate")
    missing = [c for c in candidates if c not in scores]
    if missing:
        raise ValueError(f"candidates without scores: {missing}")
    families = list(scores[candidates[0]])
    if any(set(scores[c]) != set(families) for c in candidates):
        raise ValueError("every candidate must be scored on the same families")
    if len(families) < 2:
        raise ValueError(f"leaving one family out needs at least two families, got {families}")
    out = []
    for held in families:
        train = [f for f in families if f != held]
        chosen = min(candidates, key=lambda c: (float(np.mean([scores[c][f] for f in train])), c))
        out.append(HeldOutChoice(held, chosen, float(scores[chosen][held])))
    return out


def better_baseline(scores: Mapping[str, Mapping[str, float]], baselines: Sequence[str] = ("copy", "dt"),
                    ) -> dict[str, float]:
    """Per family, the lowest score among ``baselines``: what a method must match on every family."""
    return {family: min(float(scores[b][family]) for b in baselines) for family in scores[baselines[0]]}
