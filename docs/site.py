"""The course as a static site: one HTML page per executed notebook, and an index (``make site``).

The notebooks are stored executed (``make test`` compares every text output with a fresh run), so
the site is their stored outputs, converted by nbconvert; nothing is run. An instructor can read
the course, figures included, without installing it.

    python docs/site.py [--out site] [--notebooks notebooks]
"""

from __future__ import annotations

import argparse
import html
import json
import shutil
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def notebook_title(path: Path) -> str:
    """The notebook's first Markdown heading, without the ``#``."""
    cells = json.loads(path.read_text())["cells"]
    for cell in cells:
        if cell["cell_type"] == "markdown":
            for line in "".join(cell["source"]).splitlines():
                if line.startswith("#"):
                    return line.lstrip("#").strip()
    return path.stem


def notebook_errors(path: Path) -> list[int]:
    """The code cells whose stored output is an error, or that were never run."""
    cells = json.loads(path.read_text())["cells"]
    return [i for i, c in enumerate(cells) if c["cell_type"] == "code" and "".join(c["source"]).strip()
            and (c.get("execution_count") is None or any(o.get("output_type") == "error" for o in c["outputs"]))]


def build_site(notebooks: Path, out: Path) -> list[Path]:
    """Write ``out/index.html`` and one page per notebook of ``notebooks`` and ``notebooks/solutions``.

    Raises:
        ValueError: no notebooks, or a notebook with a cell that never ran or stored an error (the site
            shows stored outputs, so it would show a broken course).
    """
    from nbconvert import HTMLExporter

    sources = sorted(notebooks.glob("*.ipynb")) + sorted((notebooks / "solutions").glob("*.ipynb"))
    if not sources:
        raise ValueError(f"no notebooks in {notebooks}")
    broken = {p.name: bad for p in sources if (bad := notebook_errors(p))}
    if broken:
        raise ValueError(f"notebooks with cells that never ran or stored an error (re-execute them): {broken}")
    exporter = HTMLExporter(template_name="lab")
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))  # renamed into place when complete
    pages, rows = [], {"notebooks": [], "solutions": []}
    try:
        for src in sources:
            solution = src.parent.name == "solutions"
            name = ("solutions-" if solution else "") + src.stem + ".html"
            body, _ = exporter.from_filename(str(src))
            (stage / name).write_text(body)
            pages.append(out / name)
            rows["solutions" if solution else "notebooks"].append((name, notebook_title(src)))
        (stage / "index.html").write_text(_index(rows))
        if out.exists():
            shutil.rmtree(out)
        stage.rename(out)
    finally:
        if stage.exists():
            shutil.rmtree(stage)
    return [out / "index.html", *pages]


def _index(rows: dict[str, list[tuple[str, str]]]) -> str:
    items = {k: "\n".join(f'<li><a href="{n}">{html.escape(t)}</a></li>' for n, t in v) for k, v in rows.items()}
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>lego: the course</title>
<style>body{{font-family:sans-serif;max-width:48em;margin:2em auto;line-height:1.5}}</style></head>
<body><h1>lego: one-shot, animatable, stylized 3D faces</h1>
<p>The notebooks of the course, with their stored outputs (each was executed top to bottom, and
<code>make test</code> checks that a fresh run prints the same). To run them: <code>make lab</code>.</p>
<h2>Notebooks</h2><ol>
{items["notebooks"]}
</ol><h2>Solutions to the exercises</h2><ul>
{items["solutions"]}
</ul></body></html>
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "site")
    p.add_argument("--notebooks", type=Path, default=ROOT / "notebooks")
    args = p.parse_args()
    pages = build_site(args.notebooks, args.out)
    print(f"wrote {len(pages)} pages to {args.out} (open {args.out / 'index.html'})")


if __name__ == "__main__":
    main()
