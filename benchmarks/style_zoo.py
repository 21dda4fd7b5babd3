"""The style zoo's families (``lego.style_zoo``): how far each moves a face, on both heads, and a picture.

For each head, 8 held-out faces with expressions, strength 1, seeds 0-2: the RMS displacement over
all vertices and over the face region, in mm, and the largest single move; then ``--out DIR/zoo.png``
draws one ICT face under each family (front and three-quarter view).

    python benchmarks/style_zoo.py [--out DIR]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from lego.assets import load_model  # noqa: E402
from lego.metrics import held_out_coefficients  # noqa: E402
from lego.style_zoo import FAMILIES, zoo_style  # noqa: E402
from lego.viz import render_mesh  # noqa: E402


def sizes(head: str, faces: int = 8, seeds: tuple[int, ...] = (0, 1, 2)) -> dict:
    model = load_model(head)
    beta, psi = held_out_coefficients(model, faces, seed=55_000, expression_std=1.0)
    with torch.no_grad():
        v = model(beta, psi)
    face = model.regions["face"]
    out = {}
    for name in FAMILIES:
        d = torch.stack([(zoo_style(name, model, v, seed=s) - v).norm(dim=-1) for s in seeds])  # (S, B, N)
        out[name] = {"rms_mm": round(float(d.square().mean().sqrt()) * 1000, 2),
                     "face_rms_mm": round(float(d[..., face].square().mean().sqrt()) * 1000, 2),
                     "max_mm": round(float(d.max()) * 1000, 1)}
    return out


def picture(path: Path) -> None:
    model = load_model("ict")
    beta, psi = held_out_coefficients(model, 1, seed=55_000, expression_std=0.0)
    with torch.no_grad():
        v = model(beta, psi)[0]
    f = model.faces.numpy()
    names = ["(the face)"] + list(FAMILIES)
    fig, axes = plt.subplots(2, len(names), figsize=(2.0 * len(names), 4.2))
    for j, name in enumerate(names):
        styled = v if j == 0 else zoo_style(name, model, v, seed=1)
        for i, azimuth in enumerate((0.0, 40.0)):
            axes[i, j].imshow(render_mesh(styled.numpy(), f, size=256, azimuth=azimuth))
            axes[i, j].set_axis_off()
        axes[0, j].set_title(name, fontsize=10)
    fig.suptitle("lego.style_zoo on a held-out ICT face, strength 1, seed 1", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="also write zoo.png and zoo.json here")
    args = parser.parse_args()
    result = {head: sizes(head) for head in ("tiny", "ict")}
    print(f"{'family':10s} " + "  ".join(f"{h + ' RMS / face / max (mm)':>30s}" for h in result))
    for name in FAMILIES:
        print(f"{name:10s} " + "  ".join(f"{r[name]['rms_mm']:>12.1f} {r[name]['face_rms_mm']:>7.1f} "
                                         f"{r[name]['max_mm']:>8.1f}" for r in result.values()))
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "zoo.json").write_text(json.dumps(result, indent=1) + "\n")
        picture(args.out / "zoo.png")
        print(f"wrote {args.out / 'zoo.png'} and zoo.json")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
