"""Hydra-style ``_target_`` nodes turned into the plain values that a checkpoint stores.

``CoffeeModule`` takes its layers, optimiser and scheduler as Hydra hands them over (``_partial_: true``
targets, i.e. ``functools.partial`` objects) or as plain dicts, and keeps only plain containers in its
hyper-parameters, so that ``CoffeeModule.load_from_checkpoint(path)`` (and ``torch.load(...,
weights_only=True)``) rebuild it without Hydra. This module is the one place where that conversion
happens:

- a layer (detector, descriptor, matcher) becomes its keyword arguments: the class is fixed by
  ``coffee.model.CoffeeModel``, a checkpoint stores only what to pass it (:func:`layer_kwargs`);
- an optimiser or scheduler becomes ``{"_target_": "dotted.path", "_partial_": True, **kwargs}``, which
  reads like the config it came from, and :func:`call_target` calls it with the parameters / the optimiser.

Nothing here imports Hydra.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable, Mapping
from typing import Any

from coffee.model import to_plain

__all__ = ["TargetSpec", "call_target", "layer_kwargs", "locate", "target_spec"]

# ``{"_target_": "torch.optim.AdamW", "_partial_": True, "lr": 1e-3}``: a callable by name and its keywords.
TargetSpec = dict[str, Any]
_META = ("_target_", "_partial_", "_convert_", "_recursive_", "_args_")


def _qualified_name(obj: Any) -> str:
    return f"{obj.__module__}.{obj.__qualname__}"


def _public_name(obj: Any) -> str | None:
    """The shortest dotted path to ``obj`` (``torch.optim.AdamW``, not ``torch.optim.adamw.AdamW``)."""
    module = str(getattr(obj, "__module__", "")).split(".")
    for cut in range(1, len(module) + 1):
        path = ".".join([*module[:cut], obj.__qualname__])
        try:
            if locate(path) is obj:
                return path
        except ValueError:
            continue
    return None


def locate(path: str) -> Any:
    """The object at a dotted path (``torch.optim.lr_scheduler.ExponentialLR``), importing its module."""
    parts = path.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for name in parts[cut:]:
                obj = getattr(obj, name)
        except AttributeError:
            break
        return obj
    raise ValueError(f"cannot import {path!r}: give the full dotted path of a class or function")


def _check_meta(node: Mapping[str, Any], what: str) -> None:
    unknown = [k for k in node if str(k).startswith("_") and str(k).endswith("_") and k not in _META]
    if node.get("_args_") or unknown:
        raise ValueError(f"{what}: only keyword arguments can be stored, got {sorted(node)}")
    if node.get("_partial_") is False:
        raise ValueError(f"{what}: a `_target_` node here must be `_partial_: true`")


def layer_kwargs(value: Any, cls: type, what: str) -> dict[str, Any]:
    """The keyword arguments of one of ``CoffeeModel``'s layers.

    Args:
        value: None (the defaults), a dict of keyword arguments, a ``functools.partial`` of ``cls`` (what
            Hydra makes of a ``_partial_: true`` node), or a dict with ``_target_`` naming ``cls``.
        cls: the class ``CoffeeModel`` builds for this layer.
        what: the argument's name, for messages.

    Returns:
        A plain dict of keyword arguments.

    Raises:
        ValueError: another class, positional arguments, or an already built layer.
    """
    if value is None:
        return {}
    if isinstance(value, functools.partial):
        if value.func is not cls or value.args:
            raise ValueError(
                f"{what}: CoffeeModel builds a {_qualified_name(cls)} from keyword arguments; got a partial "
                f"of {getattr(value.func, '__qualname__', value.func)} with {len(value.args)} positional ones"
            )
        return to_plain(value.keywords)
    if isinstance(value, Mapping):
        kwargs = to_plain(value)
        if "_target_" in kwargs:
            _check_meta(kwargs, what)
            if locate(str(kwargs["_target_"])) is not cls:
                raise ValueError(
                    f"{what}: CoffeeModel builds a {_qualified_name(cls)}, not {kwargs['_target_']}"
                )
        return {k: v for k, v in kwargs.items() if k not in _META}
    raise ValueError(
        f"{what} must be the keyword arguments of {cls.__name__} (a dict, or a `_partial_: true` target), "
        f"got {type(value).__name__}"
    )


def target_spec(value: Any, what: str) -> TargetSpec | None:
    """A callable with bound keywords (an optimiser, a scheduler) as a plain, storable dict.

    Args:
        value: None, a ``functools.partial`` of an importable class or function (Hydra's ``_partial_: true``),
            an importable class itself, or a dict with ``_target_`` and keyword arguments.
        what: the argument's name, for messages.

    Returns:
        ``{"_target_": dotted path, "_partial_": True, **keywords}``, or None.

    Raises:
        ValueError: a callable that cannot be found again by its name (a lambda, a local class), or
            positional arguments.
    """
    if value is None:
        return None
    if isinstance(value, Mapping):
        node = to_plain(value)
        if "_target_" not in node:
            raise ValueError(f"{what}: a dict needs `_target_` (e.g. torch.optim.AdamW), got {sorted(node)}")
        _check_meta(node, what)
        locate(str(node["_target_"]))  # fail at construction, not when training starts
        keywords = {k: v for k, v in node.items() if k not in _META}
        return {"_target_": str(node["_target_"]), "_partial_": True, **keywords}
    func, keywords = value, {}
    if isinstance(value, functools.partial):
        if value.args:
            raise ValueError(
                f"{what}: only keyword arguments can be stored, got {len(value.args)} positional"
            )
        func, keywords = value.func, dict(value.keywords)
    if not callable(func):
        raise ValueError(f"{what} must be a `_partial_: true` target, a partial or a class, got {value!r}")
    path = _public_name(func)
    if path is None:
        raise ValueError(
            f"{what}: {_qualified_name(func)} cannot be imported by its name, so a checkpoint cannot store it"
        )
    return {"_target_": path, "_partial_": True, **to_plain(keywords)}


def call_target(spec: Mapping[str, Any], *args: Any) -> Any:
    """Call a :func:`target_spec` dict with positional arguments (the parameters, the optimiser)."""
    keywords = {k: v for k, v in spec.items() if k not in _META}
    factory: Callable[..., Any] = locate(str(spec["_target_"]))
    return factory(*args, **keywords)
