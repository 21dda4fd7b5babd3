"""``lego avatar``: a photo's face fitted with the ICT head, stylized, and rigged (:mod:`lego.avatar`)."""

from __future__ import annotations

import argparse
from os import PathLike
from typing import Any

from lego.assets import DEFAULT_HEAD
from lego.avatar import make_avatar


def run_avatar(photo: str | PathLike, out: str | PathLike, *, style: str, face: int | None = None,
               amplitude: float | None = None, model: str = DEFAULT_HEAD, preset: str | None = None) -> dict[str, Any]:
    """Read the photo and write the avatar folder; the report (``report.json``) comes back. ``make_avatar``
    checks the folder, the amplitude and the photo before the networks load."""
    return make_avatar(photo, style, out, head=model, preset=preset, face=face, amplitude=amplitude)


def main(args: argparse.Namespace) -> None:
    report = run_avatar(args.photo, args.out, style=args.style, face=args.face, amplitude=args.amplitude,
                        model=args.model, preset=args.preset)
    found = report["faces_found"]
    turn = report["turn_deg"]
    print(f"{args.photo}: {len(found)} face(s) found, fitted face {report['face']} (box "
          f"{[round(v) for v in report['face_box']]}); landmarks reproject within {report['reprojection_px']:.2f} px "
          f"RMS, {report['reprojection_share']:.1%} of the face box; head turned yaw {turn['yaw']:.0f}, pitch "
          f"{turn['pitch']:.0f}, roll {turn['roll']:.0f} degrees")
    print(f"wrote {args.out}: {', '.join(report['files'])}")
