"""Ship a trained model: ``python -m coffee.lit.export CKPT OUT.pt`` (or ``OUT.ckpt``) ``[--meta JSON]``.

A Lightning checkpoint carries the optimiser's moments, the schedulers and the callbacks' states, three
times the size of the network. Inference needs the model's config and weights only:

- ``OUT.pt``: the plain weights file of ``Coffee.save_pretrained`` (``{"format": "coffee-model", "version",
  "config", "state_dict"}``), which ``Coffee.from_pretrained`` loads without Lightning. Checkpoints of the
  earlier layout (layers at the top level, no match rule or working scale) convert too: the current
  defaults fill in what they lack.
- ``OUT.ckpt``: a slim Lightning checkpoint (weights and hyper-parameters) that
  ``CoffeeModule.load_from_checkpoint`` still rebuilds, e.g. to fine-tune.

A JSON of provenance (config, data seed, metrics) is written beside the output when given.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

__all__ = ["export_checkpoint", "export_weights"]

_KEEP = ("state_dict", "hyper_parameters", "pytorch-lightning_version", "epoch", "global_step")


def _load(src: Path) -> dict:
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise ValueError(f"{src} is not a CoffeeModule checkpoint (no state_dict / hyper_parameters)")
    return ckpt


def _write_meta(dst: Path, metadata: dict | None) -> None:
    if metadata is not None:
        dst.with_suffix(".json").write_text(json.dumps(metadata, indent=2, sort_keys=True) + "\n")


def export_checkpoint(src: str | Path, dst: str | Path, metadata: dict | None = None) -> Path:
    """Write ``dst`` with the weights and hyper-parameters of the Lightning checkpoint ``src``.

    Args:
        src: a checkpoint written by ``python -m coffee.train``.
        dst: the slim checkpoint; ``CoffeeModule.load_from_checkpoint(dst)`` rebuilds the model.
        metadata: written as ``dst`` with the suffix ``.json`` when given (provenance of the model).

    Raises:
        ValueError: naming ``src`` if it is not a CoffeeModule checkpoint.
    """
    src, dst = Path(src), Path(dst)
    ckpt = _load(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save({k: ckpt[k] for k in _KEEP if k in ckpt}, tmp)
    tmp.replace(dst)
    _write_meta(dst, metadata)
    return dst


def export_weights(src: str | Path, dst: str | Path, metadata: dict | None = None) -> Path:
    """Convert the Lightning checkpoint ``src`` into the weights file ``dst`` of ``Coffee.save_pretrained``.

    Args:
        src: a ``CoffeeModule`` checkpoint, of the current or the earlier key layout.
        dst: the weights file (``Coffee.from_pretrained(dst)`` loads it).
        metadata: written as ``dst`` with the suffix ``.json`` when given.

    Raises:
        ValueError: naming ``src`` if it is not a CoffeeModule checkpoint.
    """
    from coffee.model import CoffeeModel, convert_lightning_checkpoint, save_weights

    src = Path(src)
    config, state = convert_lightning_checkpoint(_load(src))
    model = CoffeeModel.from_config(config)
    model.load_state_dict(state)  # strict: every layer's weights are there, and nothing else
    out = save_weights(model, dst)
    _write_meta(out, metadata)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="checkpoint written by python -m coffee.train")
    parser.add_argument("dst", type=Path, help="weights file to write: .pt (plain) or .ckpt (slim Lightning)")
    parser.add_argument("--meta", type=Path, default=None, help="JSON of provenance to write beside it")
    args = parser.parse_args(argv)
    meta = json.loads(args.meta.read_text()) if args.meta else None
    export = export_checkpoint if args.dst.suffix == ".ckpt" else export_weights
    out = export(args.src, args.dst, meta)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
