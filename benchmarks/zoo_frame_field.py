"""Why one pair cannot choose between a style that rides on the surface and one fixed in the face's frame.

A *frame field* carries the exemplar's displacement as a function of where a point sits in the face's
frame (origin between the eyes, the eye distance as unit): a Gaussian process with a squared-exponential
kernel plus a linear one, whose length scale and noise are chosen by the exemplar's own marginal
likelihood, the residual copied. It is exact on the style zoo's ``affine`` family and far ahead on the
``waves``, which are built that way, and far behind on region rescaling, landmark bumps and smoothing,
which are not. The exemplar's own statistics (the share of its displacement the field explains) are
printed beside: they are as high for the families it loses as for those it wins, so they cannot tell
which kind a style is. This is why the one-shot default (``lego.transfers.SplitTransfer``) is not
a frame field; ``benchmarks/zoo_table.py`` measures the candidates the protocol chooses among.

    python benchmarks/zoo_frame_field.py [--model tiny|ict]

About 2 minutes on the tiny head (2 cores): one Cholesky factorization per candidate and style.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy.linalg import cho_factor, cho_solve

from lego.assets import load_model
from lego.morphable import MorphableModel
from lego.protocol import family_scores, zoo_errors
from lego.style_zoo import FAMILIES
from lego.styles import Anchors
from lego.transfers import Transfer, make_transfer

LENGTHS, NOISES = (0.5, 1.0, 2.0), (1e-4, 1e-3, 1e-2, 1e-1, 1.0)


def _frame(model: MorphableModel, verts: np.ndarray) -> tuple[np.ndarray, float]:
    a = Anchors.of(model, torch.as_tensor(verts, dtype=torch.float32))
    return ((a.left_eye + a.right_eye) / 2).reshape(3).double().numpy(), float(a.unit.reshape(-1)[0])


def _kernel(a: np.ndarray, b: np.ndarray, length: float) -> np.ndarray:
    d2 = np.square(a).sum(1)[:, None] + np.square(b).sum(1)[None] - 2 * a @ b.T
    return np.exp(-np.maximum(d2, 0) / (2 * length ** 2)) + a @ b.T + 1.0


class FrameField(Transfer):
    """The exemplar's displacement as a Gaussian process over the face frame, residual copied."""

    def __init__(self, model: MorphableModel, source: torch.Tensor, target: torch.Tensor) -> None:
        src, tgt = source.double().numpy(), target.double().numpy()
        origin, unit = _frame(model, src)
        self.model, self.q = model, (src - origin) / unit
        d = (tgt - src) / unit
        best = None
        for length in LENGTHS:
            k = _kernel(self.q, self.q, length)
            for noise in NOISES:
                factor = cho_factor(k + noise * np.eye(len(d)))
                alpha = cho_solve(factor, d)
                scale = float((d * alpha).sum()) / d.size  # the signal variance, profiled out
                nll = 0.5 * 3 * (len(d) * np.log(scale) + 2 * np.log(np.diag(factor[0])).sum())
                if best is None or nll < best[0]:
                    best = (nll, length, alpha, k)
        _, self.length, self.alpha, k = best
        fitted = k @ self.alpha
        self.residual = (d - fitted) * unit
        self.explained = 1 - float(np.sqrt(np.square(d - fitted).sum() / np.square(d).sum()))

    def transfer(self, verts: np.ndarray) -> np.ndarray:
        out = []
        for v in np.asarray(verts, dtype=np.float64).reshape(-1, *self.residual.shape):
            origin, unit = _frame(self.model, v)
            out.append(v + _kernel((v - origin) / unit, self.q, self.length) @ self.alpha * unit + self.residual)
        return np.stack(out).reshape(np.shape(verts))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="tiny", choices=("tiny", "ict"))
    args = parser.parse_args()
    model = load_model(args.model)
    explained: dict[str, list[float]] = {}

    def frame_field(m, s, t):
        field = FrameField(m, s, t)
        explained.setdefault(current[0], []).append(field.explained)
        return field

    current = [""]
    rows = {"copy": {}, "dt": {}, "frame field": {}}
    for family in FAMILIES:
        current[0] = family
        part = zoo_errors(model, {"copy": lambda m, s, t: make_transfer("copy", m, s, t),
                                  "dt": lambda m, s, t: make_transfer("dt", m, s, t),
                                  "frame field": frame_field}, families=(family,))
        for name in rows:
            rows[name].update(family_scores(part)[name])
        print(f"{family:10s} copy {rows['copy'][family]:.3f}  dt {rows['dt'][family]:.3f}  frame field "
              f"{rows['frame field'][family]:.3f}   explained by the field on the exemplar "
              f"{min(explained[family]):.2f}-{max(explained[family]):.2f}", flush=True)


if __name__ == "__main__":
    main()
