"""The README's result tables are the benchmarks' measurements: regenerating them from the JSON files
(``benchmarks/readme_tables.py``) changes nothing."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _tables():
    spec = importlib.util.spec_from_file_location("readme_tables", REPO / "benchmarks" / "readme_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_tables_match_the_benchmarks_json():
    readme = (REPO / "README.md").read_text()
    assert _tables().render(readme) == readme, "README.md is stale: run python benchmarks/readme_tables.py"


def test_a_row_missing_from_the_json_or_markers_missing_from_the_readme_are_clear_errors(tmp_path):
    tables = _tables()
    with pytest.raises(ValueError, match="no <!-- table:fidelity -->"):
        tables.render("# a README without its tables\n")
    table1 = json.loads((REPO / "data" / "synthetic" / "table1.json").read_text())
    del table1["mean"]["copy M_T - M_S"]
    with pytest.raises(KeyError, match="copy M_T - M_S"):
        tables.fidelity_table(table1)
