"""``lego demo``: the main job on the shipped models (see :mod:`lego.demo`)."""

from __future__ import annotations

import argparse

from lego.demo import write_demo
from lego.utils import check_number


def main(args: argparse.Namespace) -> None:
    check_number(args.size, "--size", 64, 2048, integer=True)
    summary = write_demo(args.out, seed=args.seed, size=args.size, head=args.model)
    print(f"wrote {len(summary['files'])} files, summary.json and index.html to {args.out} in "
          f"{summary['seconds']['total']} s (renderer {summary['renderer']}); stylized faces leave "
          f"{summary['mean_fraction_of_style']:.0%} of the style's displacement against the ground truth")
