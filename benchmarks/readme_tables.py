"""The README's result tables, generated from the JSON files the benchmarks write.

Each table sits in README.md between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``
and is made from its measurements only, so a re-measured benchmark and the README cannot
disagree (``tests/test_readme_tables.py`` checks it):

- ``fidelity``: ``data/synthetic/table1.json`` (``benchmarks/table1.py``), the mean over the styles;
- ``mage``: ``data/synthetic/mage_quality.json`` (``benchmarks/mage_quality.py``);
- ``zoo``: ``data/synthetic/style_zoo.json`` (``benchmarks/zoo_table.py``), every transfer on every style family.

    python benchmarks/readme_tables.py           # rewrite the tables in README.md
    python benchmarks/readme_tables.py --check   # exit 1, naming the tables, if README.md is stale
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic"

#: The fidelity table's rows: (label in the README, row of table1.json's "mean", bold numbers).
FIDELITY_ROWS: tuple[tuple[str, str, bool], ...] = (
    ("LeGO (`tiny` preset: the paper's losses at CPU size)", "LeGO (tiny preset)", False),
    ("w/o L_style", "w/o L_style", False),
    ("direct L_style", "direct L_style", False),
    ("w/o hierarchical", "w/o hierarchical", False),
    ("$D_T$, `copy` preset (beyond the paper: fitted to the copy)", "copy preset D_T", False),
    ("Deformation Transfer (Sumner & Popović 2004)", "Deformation Transfer", False),
    ("landmark field (beyond the paper: the displacement anchored to the landmarks)", "landmark field", False),
    ("$D_T$, `hybrid` preset (beyond the paper)", "hybrid preset D_T", False),
    ("field + DT hybrid (beyond the paper: the field where it fits, Deformation Transfer elsewhere)",
     "field + DT hybrid", False),
    ("**$D_T$, `auto` preset** (beyond the paper and one shot: the hybrid at field settings chosen on three more "
     "pairs, fitted longer on the model's faces; what `lego stylize` loads)", "auto preset D_T", True),
    ("validated hybrid (the `auto` preset's transfer, no network)", "validated hybrid (no network)", False),
    ("copy M_T - M_S", "copy M_T - M_S", False),
    ("D_S (no style)", "D_S (no style)", False),
    ("`auto` $D_T$ via MAGE + refine, simplified mesh in", "auto preset D_T via MAGE (simplified)", False),
    ("`auto` $D_T$ via MAGE + refine, 3k cloud in", "auto preset D_T via MAGE (cloud)", False),
    ("`auto` $D_T$ via MAGE alone, simplified mesh in", "auto preset D_T via MAGE alone (simplified)", False),
    ("`auto` $D_T$ via MAGE alone, 3k cloud in", "auto preset D_T via MAGE alone (cloud)", False),
)

#: The MAGE table's rows: (label, input kind of mage_quality.json).
MAGE_ROWS: tuple[tuple[str, str], ...] = (
    ("template mesh", "template"), ("Loop-2", "loop2"), ("simplified 25 %", "simplified"),
    ("face-mask crop", "crop"), ("3k-point cloud, 0.3 mm noise", "cloud"),
    ("midpoint remesh (never trained on)", "midpoint"),
)


def fidelity_table(table1: dict) -> str:
    """The Table 1 analogue: mean over the styles of every method's scores and errors."""
    mean = table1["mean"]
    lines = ["| method | CLIP-SP | CLIP-IP | neutral | with expressions | transfer alone, neutral / expr. "
             "| expression error |", "|---|---|---|---|---|---|---|"]
    for label, key, bold in FIDELITY_ROWS:
        r = mean[key]
        neutral, expressive = f"{r['neutral_frac']:.3f}", f"{r['expressive_frac']:.3f}"
        if bold:
            neutral, expressive = f"**{neutral}**", f"**{expressive}**"
        lines.append(f"| {label} | {r['clip_sp']:.3f} | {r['clip_ip']:.3f} | {neutral} | {expressive} | "
                     f"{r['neutral_vs_ds_frac']:.3f} / {r['expressive_vs_ds_frac']:.3f} | {r['expression_frac']:.3f} |")
    return "\n".join(lines)


def mage_table(quality: dict) -> str:
    """MAGE and its refinement per input kind, neutral and with expressions, mm."""
    neutral, expressive = quality["conditions"]["neutral"], quality["conditions"]["expressive"]
    lines = ["| input | vertices | MAGE, neutral | + refine | MAGE, with expressions | + refine | refine time |",
             "|---|---|---|---|---|---|---|"]
    for label, kind in MAGE_ROWS:
        n, e = neutral["kinds"][kind], expressive["kinds"][kind]
        lines.append(f"| {label} | {n['vertices']:,} | {n['mage_mm']:.2f} | {n['refined_mm']:.2f} | "
                     f"{e['mage_mm']:.2f} | {e['refined_mm']:.2f} | {n['refine_seconds']:.1f} s |")
    lines.append(f"| `fit_latent` (template, correspondence known) | {neutral['kinds']['template']['vertices']:,} | "
                 f"{neutral['fit_latent_mm']:.2f} | | {expressive['fit_latent_mm']:.2f} | | |")
    return "\n".join(lines)


#: The zoo table's rows: (label, row of style_zoo.json's scores).
ZOO_ROWS: tuple[tuple[str, str], ...] = (
    ("copy M_T - M_S", "copy"), ("Deformation Transfer", "dt"), ("landmark field", "field"),
    ("field + DT hybrid", "hybrid"), ("**split** (`oneshot`'s transfer, detail length 0.25)", "split 0.25"),
)


def _score(errors: dict) -> float:
    """The mean of the neutral and the expressive mean fraction (``lego.protocol.family_scores``)."""
    return 0.5 * (sum(errors["neutral"]) / len(errors["neutral"]) + sum(errors["expressive"]) / len(errors["expressive"]))


def zoo_table(zoo: dict) -> str:
    """Every transfer on every family of the style zoo, per head, and what the protocol chose held out."""
    heads, families = zoo["heads"], zoo["families"]
    best = {h: {f: min(zoo["scores"][h]["copy"][f], zoo["scores"][h]["dt"][f]) for f in families} for h in heads}
    lines = ["| method | " + " | ".join(families) + " | worse than the better baseline by > 0.01 |",
             "|---" * (len(families) + 2) + "|"]

    def row(label: str, scores: dict) -> str:
        lost = [f"{f} ({h})" for f in families for h in scores if scores[h][f] > best[h][f] + 0.01]
        cells = " | ".join(" · ".join(f"{scores[h][f]:.3f}" for h in scores) for f in families)
        return f"| {label} | {cells} | {', '.join(lost) or 'none'} |"

    for label, key in ZOO_ROWS:
        lines.append(row(label, {h: zoo["scores"][h][key] for h in heads}))
    for head, nets in zoo.get("networks", {}).items():  # seed 0, on D_S's faces: against the same faces' baselines
        base = {f: min(_score(nets["copy on D_S(z)"][f]), _score(nets["dt on D_S(z)"][f])) for f in families}
        for label, key in (("the split of D_S(z)", "split on D_S(z)"),
                           ("$D_T$, `oneshot` preset (the network fitted to it)", "oneshot D_T")):
            score = {f: _score(nets[key][f]) for f in families}
            lost = [f for f in families if score[f] > base[f] + 0.01]
            cells = " | ".join(f"{score[f]:.3f}" for f in families)
            lines.append(f"| {head} head, seed 0, on $D_S(z)$: {label} | {cells} | {', '.join(lost) or 'none'} |")
        cells = " | ".join(f"{base[f]:.3f}" for f in families)
        lines.append(f"| {head} head, seed 0, on $D_S(z)$: the better of the copy and DT | {cells} | |")
    held = {c["family"]: c for c in zoo["held_out"]}
    cells = " | ".join(f"{held[f]['chosen']}: {held[f]['score']:.3f}" for f in families)
    lost = [f for f in families if held[f]["score"] > zoo["better_baseline"][f] + 0.01]
    lines.append(f"| held out: the protocol's choice on the other six, both heads averaged | {cells} | "
                 f"{', '.join(lost) or 'none'} |")
    cells = " | ".join(f"{zoo['better_baseline'][f]:.3f}" for f in families)
    lines.append(f"| the better of the copy and DT, both heads averaged | {cells} | |")
    return "\n".join(lines)


TABLES: dict[str, tuple[Path, Callable[[dict], str]]] = {
    "fidelity": (DATA / "table1.json", fidelity_table),
    "mage": (DATA / "mage_quality.json", mage_table),
    "zoo": (DATA / "style_zoo.json", zoo_table),
}


def render(readme: str) -> str:
    """``readme`` with every marked table regenerated from its JSON.

    Raises:
        ValueError: a table's markers are missing from ``readme``.
    """
    for name, (path, make) in TABLES.items():
        pattern = re.compile(rf"(<!-- table:{name} -->\n).*?(\n<!-- /table:{name} -->)", re.S)
        if not pattern.search(readme):
            raise ValueError(f"README.md has no <!-- table:{name} --> ... <!-- /table:{name} --> markers")
        table = make(json.loads(path.read_text()))
        readme = pattern.sub(lambda m: m.group(1) + table + m.group(2), readme)
    return readme


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="only say whether README.md is up to date")
    args = parser.parse_args()
    path = REPO / "README.md"
    current = path.read_text()
    fresh = render(current)
    if args.check:
        if fresh != current:
            print("README.md's tables differ from the benchmarks' JSON: run python benchmarks/readme_tables.py",
                  file=sys.stderr)
            return 1
        print("README.md's tables match the benchmarks' JSON")
        return 0
    if fresh != current:
        path.write_text(fresh)
        print(f"rewrote the tables of {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
