"""The synthetic asteroid dataset engine: procedural shapes, tumbling, mitsuba renders, splits, loading.

Names are imported lazily (PEP 562) so that ``python -m coffee.data.generate`` runs its module once and
importing ``coffee.data`` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "AsteroidPairs": "coffee.data.dataset",
    "ConcatPairs": "coffee.data.dataset",
    "FrameSizeBatchSampler": "coffee.data.sampler",
    "ResumableDataLoader": "coffee.data.loader",
    "make_tiny_split": "coffee.data.dataset",
    "DatasetError": "coffee.data.io",
    "GenerateOptions": "coffee.data.options",
    "generate_split": "coffee.data.generate",
    "reprojection_agreement": "coffee.data.verify",
    "parse_change": "coffee.data.photometric",
    "srgb_to_linear": "coffee.data.photometric",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'coffee.data' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
