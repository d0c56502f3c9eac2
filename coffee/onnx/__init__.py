"""COFFEE's learned parts as ONNX graphs, and a pipeline that runs them under ONNX Runtime.

- :func:`export_onnx` writes the matcher's steps and the match refiner's network as ONNX files with a
  manifest (``python -m coffee.export onnx OUT_DIR``); :mod:`coffee.onnx.graphs` defines what each computes.
- :func:`use_onnx` runs a ``Coffee`` pipeline's matcher and refiner as those graphs;
  ``Coffee.from_pretrained(runtime="onnx")`` does it for the weights it loads (:func:`onnx_folder`).

The detector, the descriptor and the pose solver run as they do in PyTorch and OpenCV. docs/onnx.md says how
to run the files without Python.
"""

from coffee.onnx.export import MANIFEST, OPSET, export_onnx, matcher_digest, read_manifest, refiner_digest
from coffee.onnx.runtime import (
    OnnxMatcherKernels,
    OnnxMatchRefiner,
    cache_root,
    onnx_folder,
    session,
    use_onnx,
)

__all__ = [
    "MANIFEST",
    "OPSET",
    "OnnxMatchRefiner",
    "OnnxMatcherKernels",
    "cache_root",
    "export_onnx",
    "matcher_digest",
    "onnx_folder",
    "read_manifest",
    "refiner_digest",
    "session",
    "use_onnx",
]
