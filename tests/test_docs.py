"""The documentation site builds in mkdocs' strict mode: no broken links, no missing pages, docstrings that
mkdocstrings can read (every ``::: module`` in docs/api.md imports and renders)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _nav_pages() -> list[str]:
    return re.findall(r"^\s*-\s*[^:]+:\s*(\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), flags=re.M)


def test_every_nav_page_exists():
    pages = _nav_pages()
    assert "getting-started.md" in pages and "api.md" in pages, pages
    missing = [p for p in pages if not (ROOT / "docs" / p).is_file()]
    assert not missing, f"mkdocs.yml lists pages that do not exist: {missing}"


def test_api_page_names_importable_modules():
    modules = re.findall(r"^::: ([\w.]+)\s*$", (ROOT / "docs" / "api.md").read_text(), flags=re.M)
    assert len(modules) >= 10, modules
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    assert not missing, f"docs/api.md documents modules that do not exist: {missing}"


@pytest.mark.slow
def test_site_builds_strict(tmp_path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{log[-6000:]}"
    site = tmp_path / "site"
    for page in ("getting-started", "configuration", "api", "results", "concepts"):
        assert (site / page / "index.html").is_file(), f"{page} was not built"
    api = (site / "api" / "index.html").read_text()
    # The API is pulled from the docstrings, not just listed: the classes and their shapes appear.
    for name in (
        "coffee.pipeline.Coffee",
        "coffee.feature.shadow.detect_shadow_keypoints",
        "coffee.sparse.SparseTensor",
    ):
        assert f'id="{name}"' in api, f"{name} is missing from the API page"
    assert "(B,N,2)" in api
