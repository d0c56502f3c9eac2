"""Where the Hydra configuration lives, for every entry point (train, generate, evaluate).

The top-level ``conf/`` of the checkout ships inside the wheel as ``coffee/conf`` (the package
``coffee.conf``). A checkout used without installing it (``python -m pytest`` from the repository root
imports ``coffee`` from the checkout) finds ``conf/`` beside the package instead.

The yaml files build on structured configs (dataclasses of the package, e.g. the generator's
``GenerateOptions``), which :func:`register_configs` puts into Hydra's ConfigStore; :func:`config_dir`
registers them too, so whatever composes from that directory finds them.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["config_dir", "register_configs"]


def register_configs() -> None:
    """Store the structured configs that ``conf/`` refers to in Hydra's ConfigStore (repeatable).

    ``generate_options``: :class:`coffee.data.options.GenerateOptions`, the defaults and types of every
    data-generator option (``conf/generate.yaml``'s ``options``, ``conf/data/*.yaml``'s
    ``generate_options``, ``conf/evaluate.yaml``'s ``data.generate.options``).
    """
    from hydra.core.config_store import ConfigStore

    from coffee.data.options import GenerateOptions

    ConfigStore.instance().store(name="generate_options", node=GenerateOptions)


def config_dir() -> str:
    """The absolute path of the configuration directory, as a string for ``hydra.main``.

    Registers the structured configs first (:func:`register_configs`): every entry point and test that
    composes a config finds the directory through here.
    """
    register_configs()
    package = Path(__file__).resolve().parent
    for candidate in (package / "conf", package.parent / "conf"):
        if (candidate / "__init__.py").is_file():
            return str(candidate)
    raise FileNotFoundError(
        "coffee's Hydra configuration was not found: reinstall the package (pip install .)"
    )
