"""The documentation site builds in mkdocs' strict mode: no broken links, no missing pages, docstrings that
mkdocstrings can read (every ``::: module`` in docs/api.md imports and renders). The README is a front page,
the user docs say what is, and the history lives in dated notes under docs/notes."""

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


def _user_docs() -> list[Path]:
    """README.md and every page under docs/ outside docs/notes."""
    docs = ROOT / "docs"
    pages = sorted(p for p in docs.rglob("*.md") if "notes" not in p.relative_to(docs).parts)
    return [ROOT / "README.md", *pages]


README_COMMANDS = (
    "pip install torch==2.13.0 && pip install . && python -m coffee.train +experiment=quickstart",
    'pip install torch==2.13.0 && pip install ".[dev,baselines,mission]"'
    " && python -m coffee.eval.install_baselines && python -m pytest -q",
)


def test_readme_is_a_front_page():
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines; a front page has at most 150"
    for command in README_COMMANDS:  # the second is what .ci/run runs
        assert command in lines, f"README.md lacks the command line {command!r}"
    assert "Coffee.from_pretrained()" in text and "python -m coffee.pose" in text


def test_user_docs_have_no_git_show():
    offenders = [str(p.relative_to(ROOT)) for p in _user_docs() if "git show" in p.read_text()]
    assert not offenders, f"'git show' belongs in docs/notes only, found in {offenders}"


REMOVED = (
    "position_frame",
    "--position-frame",
    "coffee-reference-v1",
    "finetune_pose",
    "lightglue_continue",
    "lightglue_working_scale",
    "lightglue_cameras",
    "--add-patches",
    "--matcher-layers",
    "match_pair",
    "pose_from_matches",
    "refine_matches",
)


def test_user_docs_do_not_document_removed_things():
    found = {
        str(p.relative_to(ROOT)): [name for name in REMOVED if name in p.read_text()] for p in _user_docs()
    }
    found = {k: v for k, v in found.items() if v}
    assert not found, (
        f"user docs mention removed options, experiments or methods (history goes to notes): {found}"
    )


def test_notes_are_dated_and_in_the_nav():
    notes = sorted((ROOT / "docs" / "notes").glob("*.md"))
    names = [p.name for p in notes]
    assert "index.md" in names and len(notes) > 1, names
    undated = [n for n in names if n != "index.md" and not re.match(r"^\d{4}-\d{2}-\d{2}-[\w-]+\.md$", n)]
    assert not undated, f"notes are named by the date of their measurements: {undated}"
    nav = set(_nav_pages())
    missing = [f"notes/{n}" for n in names if f"notes/{n}" not in nav]
    assert not missing, f"notes missing from the mkdocs nav: {missing}"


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
    for page in ("getting-started", "configuration", "api", "results", "concepts", "training", "notes"):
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
