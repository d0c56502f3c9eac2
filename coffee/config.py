"""Where the Hydra configuration lives, for every entry point (train, generate, evaluate).

The top-level ``conf/`` of the checkout ships inside the wheel as ``coffee/conf`` (the package
``coffee.conf``). A checkout used without installing it (``python -m pytest`` from the repository root
imports ``coffee`` from the checkout) finds ``conf/`` beside the package instead.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["config_dir"]


def config_dir() -> str:
    """The absolute path of the configuration directory, as a string for ``hydra.main``."""
    package = Path(__file__).resolve().parent
    for candidate in (package / "conf", package.parent / "conf"):
        if (candidate / "__init__.py").is_file():
            return str(candidate)
    raise FileNotFoundError(
        "coffee's Hydra configuration was not found: reinstall the package (pip install .)"
    )
