"""``make site``: the course's stored notebooks as HTML pages with an index (docs/site.py)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("site_builder", ROOT / "docs" / "site.py")
site = importlib.util.module_from_spec(spec)
spec.loader.exec_module(site)


def test_the_site_has_a_page_per_notebook_and_an_index_linking_them(tmp_path):
    pages = site.build_site(ROOT / "notebooks", tmp_path / "site")
    notebooks = sorted((ROOT / "notebooks").glob("*.ipynb")) + sorted((ROOT / "notebooks" / "solutions").glob("*.ipynb"))
    assert len(pages) == len(notebooks) + 1
    index = (tmp_path / "site" / "index.html").read_text()
    for page, nb in zip(pages[1:], notebooks):
        assert page.is_file() and page.name in index
        text = page.read_text()
        assert site.notebook_title(nb).split(":")[0].split("·")[-1].strip() in text
        assert "data:image/png;base64" in text or "solutions" in page.name  # the figures are in the page


def test_a_notebook_with_an_error_or_an_unrun_cell_is_refused(tmp_path):
    folder = tmp_path / "nbs"
    folder.mkdir()
    cell = {"cell_type": "code", "metadata": {}, "source": ["1 / 0"], "execution_count": 1,
            "outputs": [{"output_type": "error", "ename": "ZeroDivisionError", "evalue": "", "traceback": []}]}
    nb = {"cells": [{"cell_type": "markdown", "metadata": {}, "source": ["# Broken"]}, cell],
          "metadata": {}, "nbformat": 4, "nbformat_minor": 5}
    (folder / "01_broken.ipynb").write_text(json.dumps(nb))
    with pytest.raises(ValueError, match="01_broken.ipynb"):
        site.build_site(folder, tmp_path / "site")
    assert not (tmp_path / "site").exists()
    with pytest.raises(ValueError, match="no notebooks"):
        site.build_site(tmp_path / "empty", tmp_path / "site")
