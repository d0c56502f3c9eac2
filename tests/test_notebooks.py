"""The notebooks are stored with the outputs of one top-to-bottom run, and still run at COFFEE_NB_FAST=1.

Their outputs are refreshed with ``python notebooks/make_figures.py --notebooks``; a notebook committed
without them, with an error in them, or after cells were added or reordered since, fails here.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ["01_detector.ipynb", "02_dataset.ipynb", "03_matching_pose.ipynb"]
REFRESH = "python notebooks/make_figures.py --notebooks"
MAX_BYTES = 1_000_000  # per stored notebook: figures at a modest resolution, no long text dumps


def _make_figures():
    spec = importlib.util.spec_from_file_location("make_figures", NOTEBOOKS / "make_figures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _kinds(cell) -> set[str]:
    """What a code cell showed: figures, printed text, a value; not warnings (they vary with versions)."""
    kinds = set()
    for out in cell.get("outputs", []):
        if out.output_type == "stream":
            if out.name == "stdout":
                kinds.add("stdout")
        elif out.output_type in ("display_data", "execute_result"):
            kinds.add("figure" if "image/png" in out.data else out.output_type)
        else:
            kinds.add(out.output_type)
    return kinds


def test_the_names_are_the_notebooks():
    assert _make_figures().notebook_names() == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_stored_with_outputs(name):
    path = NOTEBOOKS / name
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    # It opens with what it shows and how long it takes.
    head = nb.cells[0]
    assert head.cell_type == "markdown" and head.source.startswith("# "), f"{name}: no title cell"
    assert re.search(r"[Rr]uns in about \d+ s", head.source), f"{name}: the first cell gives no run time"
    code = {i: c for i, c in enumerate(nb.cells) if c.cell_type == "code"}  # by index in the notebook
    # The first code cell holds the sizes, which the fast switch shrinks.
    first = next(iter(code.values()))
    assert "parameters" in first.metadata.get("tags", []) and "COFFEE_NB_FAST" in first.source
    # One run of all cells in order, in one fresh kernel.
    counts = [c.execution_count for c in code.values()]
    assert counts == list(range(1, len(code) + 1)), f"{name}: not run top to bottom ({counts}); run {REFRESH}"
    errors = [i for i, c in code.items() if "error" in _kinds(c)]
    assert not errors, f"{name}: cells {errors} stored an error"
    # Every cell that draws stored its figure, every one that prints its text.
    for i, c in code.items():
        if re.search(r"\bplt\.(subplots|figure)\(", c.source):
            assert "figure" in _kinds(c), f"{name}: cell {i} draws but stored no figure; run {REFRESH}"
        if re.search(r"^\s*print\(", c.source, re.M):
            assert "stdout" in _kinds(c), f"{name}: cell {i} prints but stored nothing; run {REFRESH}"
    # Nothing that changes from one run to the next besides the outputs themselves.
    assert not any("execution" in c.metadata for c in code.values()), f"{name}: cell timings stored"
    assert "version" not in nb.metadata.get("language_info", {}), f"{name}: the kernel's version stored"
    assert path.stat().st_size < MAX_BYTES, f"{name}: {path.stat().st_size:,} bytes stored"


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes(name, tmp_path, monkeypatch):
    # Into a temporary copy, so that the stored outputs stay and nothing lands in the checkout; the
    # kernel inherits this process's environment (the shipped model, not a COFFEE_CHECKPOINT).
    monkeypatch.delenv("COFFEE_CHECKPOINT", raising=False)
    # Raises on the first cell error.
    nb = _make_figures().execute_notebook(
        NOTEBOOKS / name, tmp_path / name, fast=True, data_dir=tmp_path / "data", timeout=300
    )
    figures = sum("figure" in _kinds(c) for c in nb.cells)
    assert figures >= 3, f"{name} drew only {figures} figures"
    # The stored outputs come from the cells as they are: each stored what it shows now.
    stored = nbformat.read(NOTEBOOKS / name, as_version=4).cells
    stale = [i for i, (a, b) in enumerate(zip(stored, nb.cells)) if _kinds(a) != _kinds(b)]
    assert not stale, f"{name}: the stored outputs of cells {stale} are stale; run {REFRESH}"
