"""How long each notebook and each solution takes, top to bottom, as a student runs it.

Each notebook of ``notebooks/`` and ``notebooks/solutions/`` runs on a copy in a
temporary folder (nothing tracked is rewritten) through nbclient, in a kernel with
``LEGO_THREADS=1`` (one torch thread, one BLAS thread), while another job keeps the
second core busy (``--load``, the default: a spinning process; ``--no-load`` for a quiet
machine). The wall-clock seconds go to ``notebooks/times.json``; ``--write-docs`` then
puts them into the README's table of notebooks and into each notebook's **Time** line,
so that the two never disagree (``tests/test_notebook_times.py`` checks that they agree,
and that every notebook is within 3 minutes and every solution within 5).

    python benchmarks/notebook_times.py [--only 05_mage.ipynb ...] [--no-load] [--write-docs | --docs-only]
"""

from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing
import os
import platform
import re
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
TIMES = NOTEBOOKS / "times.json"
README = REPO / "README.md"
#: The course's limits, seconds of wall clock under the measured condition.
NOTEBOOK_LIMIT_S, SOLUTION_LIMIT_S = 180, 300
CONDITION = "2 CPU cores, LEGO_THREADS=1, another job on the second core"
_TIME_SENTENCE = re.compile(r"\*\*(?:Run time|Time)\*\*:.*?\)\.", re.S)


def course_notebooks() -> list[str]:
    """Every notebook of the course, as paths relative to ``notebooks/`` (``solutions/...`` last)."""
    return ([p.name for p in sorted(NOTEBOOKS.glob("*.ipynb"))]
            + [f"solutions/{p.name}" for p in sorted((NOTEBOOKS / "solutions").glob("*.ipynb"))])


def time_sentence(seconds: float) -> str:
    """The **Time** line a notebook's header carries for ``seconds`` of wall clock."""
    return (f"**Time**: {seconds:.0f} s top to bottom, measured by `benchmarks/notebook_times.py` on {CONDITION} "
            "(the README's table of notebooks has every notebook's and solution's).")


def readme_cell(times: dict[str, float], number: str) -> str:
    """The README table's time column for notebook ``number`` (``"01"``) and its solutions."""
    (main,) = [t for name, t in times.items() if name.startswith(number + "_")]
    (solution,) = [t for name, t in times.items() if name == f"solutions/{number}_solutions.ipynb"]
    return f"{main:.0f} s (solutions {solution:.0f} s)"


def _cpu() -> str:
    """The CPU's model name (timings are only comparable on the same one)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        return next(line.split(":", 1)[1].strip() for line in lines if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def _spin() -> None:  # the other job on the second core
    while True:
        pass


def _run(name: str, folder: Path) -> float:
    import nbformat
    from nbclient import NotebookClient

    path = folder / name
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=1800, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}})
    t0 = time.perf_counter()
    client.execute()
    return time.perf_counter() - t0


def measure(names: list[str], load: bool) -> dict[str, float]:
    """Wall-clock seconds of each notebook in ``names``, each on a fresh copy of ``notebooks/``."""
    os.environ["LEGO_THREADS"] = "1"  # the kernels inherit it, and lego reads it at import
    spinner = multiprocessing.Process(target=_spin, daemon=True) if load else None
    if spinner:
        spinner.start()
    try:
        out = {}
        for name in names:
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp) / "notebooks"
                shutil.copytree(NOTEBOOKS, folder)
                out[name] = round(_run(name, folder), 1)
            print(f"{name:48s} {out[name]:6.1f} s", flush=True)
        return out
    finally:
        if spinner:
            spinner.terminate()


def write_docs(times: dict[str, float]) -> None:
    """Put ``times`` into each notebook's **Time** line and into the README's table of notebooks."""
    import nbformat

    for name, seconds in times.items():
        path = NOTEBOOKS / name
        nb = nbformat.read(path, as_version=4)
        head = nb.cells[0].source
        if not _TIME_SENTENCE.search(head):
            raise ValueError(f"{name}: its first cell has no **Time** line to replace")
        nb.cells[0].source = _TIME_SENTENCE.sub(time_sentence(seconds).replace("\\", "\\\\"), head, count=1)
        nbformat.write(nb, path)
    lines = README.read_text().splitlines()
    for i, line in enumerate(lines):
        m = re.match(r"\| (\d\d) · ", line)
        if m and any(n.startswith(m.group(1) + "_") for n in times):
            cells = line.split(" | ")
            cells[-1] = readme_cell(times, m.group(1)) + " |"
            lines[i] = " | ".join(cells)
    README.write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="*", help="these notebooks (relative to notebooks/); the rest keep their times")
    parser.add_argument("--no-load", dest="load", action="store_false", help="a quiet machine: no job on the second core")
    parser.add_argument("--write-docs", action="store_true", help="also update the README's table and the notebooks' headers")
    parser.add_argument("--docs-only", action="store_true", help="measure nothing: write the docs from notebooks/times.json")
    args = parser.parse_args()
    if args.docs_only:
        write_docs(json.loads(TIMES.read_text())["seconds"])
        print("wrote the README's table and each notebook's **Time** line from", TIMES)
        return
    names = course_notebooks()
    unknown = sorted(set(args.only or ()) - set(names))
    if unknown:
        parser.error(f"not notebooks of the course: {unknown}; they are {names}")
    stored = json.loads(TIMES.read_text()) if TIMES.exists() else {"seconds": {}}
    measured = measure(args.only or names, args.load)
    seconds = {name: {**stored["seconds"], **measured}[name] for name in names if name in {**stored["seconds"], **measured}}
    report = {"command": "python benchmarks/notebook_times.py", "condition": CONDITION if args.load else
              "2 CPU cores, LEGO_THREADS=1, a quiet machine", "date": datetime.date.today().isoformat(),
              "machine": _cpu(), "seconds": seconds}
    TIMES.write_text(json.dumps(report, indent=1) + "\n")
    over = [f"{n} {s:.0f} s" for n, s in seconds.items()
            if s > (SOLUTION_LIMIT_S if n.startswith("solutions/") else NOTEBOOK_LIMIT_S)]
    print(f"wrote {TIMES}" + (f"; over the limit: {over}" if over else "; every notebook within its limit"))
    if args.write_docs:
        missing = sorted(set(names) - set(seconds))
        if missing:
            parser.error(f"--write-docs needs a time for every notebook; missing {missing}")
        write_docs(seconds)
        print("wrote the README's table and each notebook's **Time** line")


if __name__ == "__main__":
    main()
