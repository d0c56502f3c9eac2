"""Export a model: ``python -m coffee.export onnx OUT_DIR`` (ONNX graphs) or ``python -m coffee.export CKPT
OUT.pt`` (a checkpoint to a weights file, ``coffee.lit.export``).

``onnx`` writes the matcher's and the match refiner's graphs of a weights file (the shipped reference by
default) with their manifest (``coffee.onnx.export_onnx``; ``--int8``: the layers' matrices in int8), then
runs the PyTorch and ONNX pipelines on the same synthetic matcher input and prints how far their assignment
probabilities are apart (``--no-check`` skips it).
``Coffee.from_pretrained(path, runtime="onnx", onnx_dir=OUT_DIR)`` runs the folder; docs/onnx.md says how
to run it without Python.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

__all__ = ["check_export", "main"]

# The largest difference of the assignment probabilities allowed between PyTorch and ONNX Runtime on the
# check's pair: float32 throughout (the graphs fold the layers' output projections, so rounding differs;
# the reference model: 9e-7, the fast one 7e-5), and with int8 layers (the reference model: 0.034).
CHECK_TOLERANCE = 1e-3
INT8_CHECK_TOLERANCE = 0.1


def check_export(weights: str | None, directory: Path, refiner: str | None = "auto") -> float:
    """The largest |difference| of the assignment probabilities (``exp`` of the final log-assignments) of
    the PyTorch (float32) and ONNX matchers on a synthetic pair (300 / 280 points), at full depth (no early
    stop, no pruning). Probabilities, not their logs: a log moves by 1e-3 where a probability of 1e-6
    moves by 1e-9."""
    from coffee.onnx import read_manifest
    from coffee.pipeline import Coffee

    runtime = "int8" if read_manifest(directory).get("quantize") == "int8" else "onnx"
    torch_side = Coffee.from_pretrained(weights, refiner=refiner, runtime="torch")
    onnx_side = Coffee.from_pretrained(weights, refiner=refiner, runtime=runtime, onnx_dir=directory)
    g = torch.Generator().manual_seed(0)
    d = torch_side.model.matcher.input_dim
    k0, k1 = torch.rand(1, 300, 2, generator=g) * 512, torch.rand(1, 280, 2, generator=g) * 512
    x0 = torch.nn.functional.normalize(torch.randn(1, 300, d, generator=g), dim=-1)
    x1 = torch.nn.functional.normalize(torch.randn(1, 280, d, generator=g), dim=-1)
    size = torch.tensor([[512.0, 512.0]])
    outs = []
    for side in (torch_side, onnx_side):
        glue = side.model.matcher
        glue.depth_confidence, glue.width_confidence = -1.0, -1.0
        with torch.inference_mode():
            outs.append(glue(k0, k1, x0, x1, size, size).log_assignment.exp())
    return float((outs[0] - outs[1]).abs().max())


def _onnx(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m coffee.export onnx", description="Write a model's learned parts as ONNX graphs."
    )
    parser.add_argument("out_dir", type=Path, help="the folder to write (replaced when it exists)")
    parser.add_argument(
        "--weights",
        default=None,
        help="weights file, or 'reference' / 'fast' (default: the shipped reference)",
    )
    parser.add_argument("--refiner", default="auto", help="match-refiner file, 'auto' (default) or 'none'")
    parser.add_argument("--no-check", action="store_true", help="skip comparing PyTorch and ONNX Runtime")
    parser.add_argument(
        "--int8", action="store_true", help="the layers' matrices in int8 (runtime='int8'; faster with VNNI)"
    )
    args = parser.parse_args(argv)

    from coffee.onnx import export_onnx
    from coffee.pipeline import Coffee
    from coffee.weights import weights_digest, weights_path

    refiner = None if args.refiner == "none" else args.refiner
    coffee = Coffee.from_pretrained(args.weights, refiner=refiner, runtime="torch")  # the networks themselves
    weights = weights_path(args.weights or "reference")
    provenance = {"weights": str(weights), "weights_digest": weights_digest(weights)}
    start = time.perf_counter()
    total = coffee.model.matcher.n_layers
    export_onnx(
        coffee.model.matcher,
        args.out_dir,
        coffee.refiner,
        provenance=provenance,
        progress=lambda what: print(f"exporting {what}", file=sys.stderr, flush=True),
        quantize="int8" if args.int8 else None,
    )
    files = sorted(args.out_dir.glob("*.onnx"))
    size = sum(f.stat().st_size for f in files) / 2**20
    print(
        f"wrote {len(files)} graphs ({total} matcher layers{', the refiner' if coffee.refiner else ''}), "
        f"{size:.1f} MiB, to {args.out_dir} in {time.perf_counter() - start:.0f} s"
    )
    if not args.no_check:
        diff = check_export(args.weights, args.out_dir, refiner)
        tolerance = INT8_CHECK_TOLERANCE if args.int8 else CHECK_TOLERANCE
        verdict = "within" if diff <= tolerance else "OUTSIDE"
        apart = f"{diff:.1e} apart ({verdict} {tolerance:.0e})"
        print(f"PyTorch against ONNX Runtime: assignment probabilities {apart}")
        if diff > tolerance:
            raise SystemExit(1)


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["onnx"]:
        _onnx(args[1:])
        return
    if args[:1] in (["-h"], ["--help"]):
        print(__doc__)
        print(
            "`python -m coffee.export onnx --help` and `python -m coffee.export CKPT OUT --help` for options."
        )
        return
    from coffee.lit.export import main as export_weights

    export_weights(args)


if __name__ == "__main__":
    main()
