"""Slim a training checkpoint into a shippable model: ``python -m coffee.lit.export CKPT OUT``.

A Lightning checkpoint carries the optimiser's moments, the schedulers and the callbacks' states, three
times the size of the network. Inference (``Coffee.from_pretrained``, ``CoffeeModule.load_from_checkpoint``)
needs only the weights and the hyper-parameters that rebuild the layers; the export keeps those, and a JSON
of provenance (config, data seed, metrics) beside it when given.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

__all__ = ["export_checkpoint"]

_KEEP = ("state_dict", "hyper_parameters", "pytorch-lightning_version", "epoch", "global_step")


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
    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise ValueError(f"{src} is not a CoffeeModule checkpoint (no state_dict / hyper_parameters)")
    slim = {k: ckpt[k] for k in _KEEP if k in ckpt}
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save(slim, tmp)
    tmp.replace(dst)
    if metadata is not None:
        dst.with_suffix(".json").write_text(json.dumps(metadata, indent=2, sort_keys=True) + "\n")
    return dst


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="checkpoint written by python -m coffee.train")
    parser.add_argument("dst", type=Path, help="slim checkpoint to write")
    parser.add_argument("--meta", type=Path, default=None, help="JSON of provenance to write beside it")
    args = parser.parse_args(argv)
    meta = json.loads(args.meta.read_text()) if args.meta else None
    out = export_checkpoint(args.src, args.dst, meta)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
