"""The course's run times: measured by benchmarks/notebook_times.py, within their limits, quoted alike.

No notebook is timed here (a timed test flakes on a loaded machine): this checks the stored
measurement, ``notebooks/times.json``, against the course's limits (3 minutes a notebook,
5 a solution) and against what the README's table and each notebook's header say.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import nbformat
import pytest

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("notebook_times", REPO / "benchmarks" / "notebook_times.py")
notebook_times = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(notebook_times)
TIMES = json.loads(notebook_times.TIMES.read_text())["seconds"]
NAMES = notebook_times.course_notebooks()


def test_every_notebook_was_measured() -> None:
    assert sorted(TIMES) == sorted(NAMES), "run python benchmarks/notebook_times.py --write-docs"


@pytest.mark.parametrize("name", NAMES)
def test_within_its_limit(name: str) -> None:
    limit = notebook_times.SOLUTION_LIMIT_S if name.startswith("solutions/") else notebook_times.NOTEBOOK_LIMIT_S
    assert TIMES[name] <= limit, f"{name}: {TIMES[name]:.0f} s measured, the limit is {limit} s"


@pytest.mark.parametrize("name", NAMES)
def test_header_quotes_the_measurement(name: str) -> None:
    head = nbformat.read(REPO / "notebooks" / name, as_version=4).cells[0].source
    assert notebook_times.time_sentence(TIMES[name]) in head, \
        f"{name}'s **Time** line is not the measured {TIMES[name]:.0f} s: python benchmarks/notebook_times.py --write-docs"


def test_readme_table_quotes_the_measurements() -> None:
    readme = (REPO / "README.md").read_text()
    for number in sorted({n.split("/")[-1][:2] for n in NAMES}):
        cell = notebook_times.readme_cell(TIMES, number)
        rows = [line for line in readme.splitlines() if line.startswith(f"| {number} · ")]
        assert len(rows) == 1 and rows[0].endswith(f"| {cell} |"), f"the README's row {number} should end with {cell}"


def test_time_sentence_is_found_again_after_it_is_written() -> None:
    sentence = notebook_times.time_sentence(12.3)
    assert notebook_times._TIME_SENTENCE.fullmatch(sentence), "write_docs could not replace its own sentence"
