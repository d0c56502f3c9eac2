"""COFFEE's weights files in one home: the shipped ones by name, load, save, convert, and their digests.

```python
from coffee.weights import load_weights, save_weights, weights_path

model = load_weights(weights_path("reference"))   # a CoffeeModel: "reference", "fast", or a path
save_weights(model, "mine.pt")
```

Two kinds of file share one layout (:func:`save_module_file`): a model's (``{"format": "coffee-model",
"version", "config", "state_dict"}``, :func:`save_weights` / :func:`load_weights`; a Lightning checkpoint
of ``coffee.lit.CoffeeModule`` converts on load) and a match refiner's (``"coffee-refiner"``, with the
provenance that says which keypoints it fits: :func:`save_refiner` / :func:`load_refiner`). The shipped
files lie beside this module, each with a ``.json`` of its provenance.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from coffee.geometry.working_frame import WorkingScale
from coffee.matching.refine import MatchRefiner
from coffee.model import CoffeeModel, MatchRule, to_plain

__all__ = [
    "LAYER_NAMES",
    "SHIPPED_WEIGHTS",
    "convert_lightning_checkpoint",
    "default_checkpoint",
    "default_refiner",
    "fitting_refiner",
    "is_shipped",
    "keypoints_digest",
    "load_refiner",
    "load_weights",
    "read_weights",
    "refiner_metadata",
    "save_module_file",
    "save_refiner",
    "save_weights",
    "weights_digest",
    "weights_path",
]

WEIGHTS_FORMAT, WEIGHTS_VERSION = "coffee-model", 1
# A refiner file's config holds every MatchRefiner argument.
REFINER_FORMAT, REFINER_VERSION = "coffee-refiner", 2

# The weights files shipped in the package, by the names ``Coffee.from_pretrained`` takes (provenance: the
# .json beside each). "fast": the narrow LighterGlue matcher, for a tracking step faster than SIFT's.
SHIPPED_WEIGHTS: dict[str, str] = {"reference": "coffee-reference.pt", "fast": "coffee-fast.pt"}
_HERE = Path(__file__).resolve().parent


def default_checkpoint(name: str = "reference") -> Path:
    """A shipped weights file inside the package, by its name in ``SHIPPED_WEIGHTS`` (default the reference).

    Args:
        name: ``"reference"`` or ``"fast"``.

    Returns:
        The path of the weights file (its provenance: the same path with ``.json``).

    Raises:
        ValueError: a name that is not shipped.
    """
    if name not in SHIPPED_WEIGHTS:
        raise ValueError(f"no shipped weights named {name!r}: choose one of {sorted(SHIPPED_WEIGHTS)}")
    return _HERE / SHIPPED_WEIGHTS[name]


def weights_path(path: str | Path) -> Path:
    """The file a weights argument names: a name in ``SHIPPED_WEIGHTS`` (``"reference"``, ``"fast"``) is the
    shipped file (:func:`default_checkpoint`), anything else a path (``~`` expanded). What
    ``Coffee.from_pretrained`` and ``ckpt=`` take."""
    if isinstance(path, str) and path in SHIPPED_WEIGHTS:
        return default_checkpoint(path)
    return Path(path).expanduser()


def is_shipped(path: str | Path) -> bool:
    """Whether a weights argument names a weights file shipped in the package (by name or by its path)."""
    file = weights_path(path).resolve()
    return any(file == default_checkpoint(name) for name in SHIPPED_WEIGHTS)


def default_refiner() -> Path:
    """The match refiner shipped for the reference model (its provenance: the .json beside it)."""
    return _HERE / "coffee-refiner.pt"


def fitting_refiner(model: CoffeeModel) -> Path | None:
    """The shipped match refiner when it fits ``model``, else None (``Coffee.from_pretrained``'s "auto").

    It fits any model whose keypoints come out as those of the models its provenance lists by their
    :func:`keypoints_digest` (the same detector and working scale, as after a fine-tune of the descriptor
    or the matcher).
    """
    refiner = default_refiner()
    if not refiner.is_file():
        return None
    fits = refiner_metadata(refiner).get("keypoints", [])
    return refiner if keypoints_digest(model) in ([fits] if isinstance(fits, str) else fits) else None


def weights_digest(path: str | Path) -> str:
    """The first 12 hex digits of a weights file's sha256: how results and refiners name the weights."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


def keypoints_digest(model: CoffeeModel) -> str:
    """The first 12 hex digits of a sha256 of what places a model's keypoints in its working frame.

    That is the detector's settings and tensors and the working scale. A match refiner reads the working
    frames around matched keypoints, not their descriptors, so it fits every model of the same digest: a
    fine-tune of the descriptor or the matcher keeps it, one of the detector or the scale does not.
    """
    config = model.config
    h = hashlib.sha256(
        json.dumps({k: config[k] for k in ("detector", "working_scale")}, sort_keys=True).encode()
    )
    for name, tensor in sorted(model.detector.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def save_module_file(
    module: nn.Module,
    path: str | Path,
    file_format: str,
    version: int,
    config: Mapping[str, Any],
    **extra: Any,
) -> Path:
    """Write ``{"format", "version", "config", "state_dict", **extra}`` to ``path`` with ``torch.save``,
    through a temporary file (an interrupted write leaves the old file): the one layout of coffee's
    weights files (the model's, the match refiner's)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": file_format,
        "version": version,
        "config": dict(config),
        "state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()},
        **extra,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def save_weights(model: CoffeeModel, path: str | Path) -> Path:
    """Write ``{"format", "version", "config", "state_dict"}`` to ``path`` (:func:`save_module_file`)."""
    return save_module_file(model, path, WEIGHTS_FORMAT, WEIGHTS_VERSION, model.config)


# The model's three learned layers, by the names its config and state dict use.
LAYER_NAMES = ("detector", "descriptor", "matcher")


def convert_lightning_checkpoint(ckpt: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(config, state_dict) of a ``CoffeeModule`` Lightning checkpoint dict.

    The network's weights are its ``model.*`` entries; the config its hyper-parameters' layers, match rule
    and working scale (one still ``"auto"``, never measured because the run never trained, counts as none).
    """
    if not isinstance(ckpt, Mapping) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise ValueError("not a CoffeeModule checkpoint (no state_dict / hyper_parameters)")
    hp = ckpt["hyper_parameters"]
    config: dict[str, Any] = {name: to_plain(hp.get(name) or {}) for name in LAYER_NAMES}
    config["match_rule"] = MatchRule.from_config(hp.get("match_rule")).config
    scale = hp.get("working_scale")
    config["working_scale"] = None if scale in (None, "auto") else WorkingScale.from_config(scale).config
    state = {}
    for key, value in ckpt["state_dict"].items():
        name = key.removeprefix("model.")
        if name != key and name.split(".", 1)[0] in LAYER_NAMES:
            state[name] = value
    return config, state


def read_weights(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(config, state_dict) of a weights file of :func:`save_weights` or a Lightning checkpoint, read once.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is neither (or of a newer format version).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights not found: {path}")
    blob = torch.load(path, map_location=map_location, weights_only=True)
    if isinstance(blob, Mapping) and blob.get("format") == WEIGHTS_FORMAT:
        if int(blob.get("version", 0)) > WEIGHTS_VERSION:
            raise ValueError(
                f"{path} is format version {blob['version']}; this coffee reads up to {WEIGHTS_VERSION}"
            )
        config = dict(blob["config"])
        # The shipped files name the matcher's only position frame, no longer an option.
        config["matcher"] = {
            k: v for k, v in config["matcher"].items() if (k, v) != ("position_frame", "image")
        }
        return config, dict(blob["state_dict"])
    try:
        return convert_lightning_checkpoint(blob)
    except ValueError as err:
        raise ValueError(
            f"{path} is neither a coffee-model weights file nor a CoffeeModule checkpoint"
        ) from err


def load_weights(path: str | Path, map_location: str | torch.device = "cpu") -> CoffeeModel:
    """A :class:`CoffeeModel` from a weights file of :func:`save_weights` or a Lightning checkpoint.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is neither (or of a newer format version).
    """
    config, state = read_weights(path, map_location)
    model = CoffeeModel.from_config(config)
    model.load_state_dict(state)
    return model.to(map_location)


def save_refiner(refiner: MatchRefiner, path: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``{"format", "version", "config", "state_dict", "metadata"}`` to ``path`` (atomically)."""
    return save_module_file(
        refiner, path, REFINER_FORMAT, REFINER_VERSION, refiner.config, metadata=dict(metadata or {})
    )


def _read_refiner_file(path: str | Path, map_location: str | torch.device = "cpu") -> Mapping[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"refiner weights not found: {path}")
    blob = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(blob, Mapping) or blob.get("format") != REFINER_FORMAT:
        raise ValueError(f"{path} is not a coffee match-refiner file")
    if int(blob.get("version", 0)) > REFINER_VERSION:
        raise ValueError(
            f"{path} is refiner format version {blob['version']}; this coffee reads {REFINER_VERSION}"
        )
    return blob


def refiner_metadata(path: str | Path) -> dict[str, Any]:
    """The provenance a refiner file of :func:`save_refiner` carries (``{}`` if it has none).

    Raises:
        FileNotFoundError, ValueError: as :func:`load_refiner`.
    """
    return dict(_read_refiner_file(path).get("metadata") or {})


def load_refiner(path: str | Path, map_location: str | torch.device = "cpu") -> MatchRefiner:
    """A :class:`MatchRefiner` from a file of :func:`save_refiner`, in eval mode.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: not a refiner file, or of a newer format version.
    """
    blob = _read_refiner_file(path, map_location)
    refiner = MatchRefiner(**blob["config"])
    refiner.load_state_dict(blob["state_dict"])
    return refiner.to(map_location).eval()
