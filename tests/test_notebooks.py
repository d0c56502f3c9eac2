"""The notebooks run top to bottom at the small sizes of COFFEE_NB_FAST=1, and are stored without outputs."""

from __future__ import annotations

import shutil
from pathlib import Path

import nbclient
import nbformat
import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ["01_detector.ipynb", "02_dataset.ipynb", "03_matching_pose.ipynb"]


def _read(name: str):
    return nbformat.read(NOTEBOOKS / name, as_version=4)


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_stored_clean(name):
    nb = _read(name)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and any(c.cell_type == "markdown" for c in nb.cells)
    dirty = [i for i, c in enumerate(code) if c.get("outputs") or c.get("execution_count") is not None]
    assert not dirty, f"{name}: code cells {dirty} carry outputs; clear them before committing"
    # The first code cell holds the sizes, which the fast switch shrinks.
    assert "parameters" in code[0].metadata.get("tags", []) and "COFFEE_NB_FAST" in code[0].source


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes(name, tmp_path, monkeypatch):
    # A temporary copy, so that nothing the notebook writes lands in the checkout; the kernel inherits
    # the environment of this process.
    shutil.copy(NOTEBOOKS / name, tmp_path / name)
    monkeypatch.setenv("COFFEE_NB_FAST", "1")
    monkeypatch.setenv("COFFEE_NB_DATA", str(tmp_path / "data"))
    monkeypatch.delenv("COFFEE_CHECKPOINT", raising=False)
    nb = nbformat.read(tmp_path / name, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    figures = sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert figures >= 3, f"{name} drew only {figures} figures"
