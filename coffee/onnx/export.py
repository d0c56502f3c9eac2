"""Write a model's learned parts as ONNX files: :func:`export_onnx` (``python -m coffee.export onnx OUT``).

A folder of one export holds, beside ``coffee-onnx.json`` (the manifest: what each file computes, its
inputs and outputs, the digest of the weights it was made from, the versions that made it):

- ``encoder.onnx``, ``layer{i}.onnx`` and ``assignment{i}.onnx`` for each of the matcher's layers
  (``coffee.onnx.graphs``);
- ``refiner.onnx`` when the pipeline has a match refiner.

The graphs come from ``torch.onnx.export`` (the ``torch.export`` based exporter, opset 18) with the number
of points dynamic. The manifest's digest is of the tensors themselves (:func:`matcher_digest`,
:func:`refiner_digest`), so a folder is never run with weights other than its own.

``quantize="int8"`` stores the layers' matrices as int8 (ONNX Runtime's dynamic quantization: each product
quantizes its input per call and multiplies in int8, VNNI where the CPU has it); the manifest says so, and
the encoder, the assignment heads, attention and the refiner stay float32.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import shutil
import tempfile
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import onnx
import torch
from onnx import numpy_helper
from torch import nn

from coffee.matching.glue import CoffeeGlue
from coffee.matching.refine import MatchRefiner
from coffee.onnx.graphs import AssignmentGraph, EncoderGraph, LayerGraph, RefinerGraph

__all__ = [
    "MANIFEST",
    "ONNX_FORMAT",
    "OPSET",
    "QUANTIZE",
    "export_onnx",
    "matcher_digest",
    "read_manifest",
    "refiner_digest",
]

log = logging.getLogger(__name__)

MANIFEST = "coffee-onnx.json"
ONNX_FORMAT = "coffee-onnx"
ONNX_VERSION = 1
OPSET = 18
# What export_onnx(quantize=...) takes, besides None (float32 throughout).
QUANTIZE = ("int8",)


def _digest(module: nn.Module, config: Any) -> str:
    h = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode())
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def matcher_digest(glue: CoffeeGlue) -> str:
    """First 16 hex digits of a sha256 of the matcher's architecture and tensors."""
    arch = {k: getattr(glue, k) for k in ("descriptor_dim", "n_layers", "num_heads", "input_dim")}
    return _digest(glue, {**arch, "low_rank": glue.low_rank})


def refiner_digest(refiner: MatchRefiner) -> str:
    """First 16 hex digits of a sha256 of the refiner's config and tensors."""
    return _digest(refiner, refiner.config)


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The manifest of an export folder.

    Raises:
        FileNotFoundError: no manifest there. ValueError: not a coffee ONNX manifest, or a newer one.
    """
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(
            f"{directory} holds no ONNX export ({MANIFEST}): python -m coffee.export onnx"
        )
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}): export again") from err
    if not isinstance(manifest, dict) or manifest.get("format") != ONNX_FORMAT:
        raise ValueError(f"{path} is not a coffee ONNX manifest (format {ONNX_FORMAT!r})")
    if int(manifest.get("version", 0)) > ONNX_VERSION:
        raise ValueError(f"{path} is version {manifest['version']}; this coffee reads up to {ONNX_VERSION}")
    return manifest


def _export(
    graph: nn.Module,
    example: tuple[torch.Tensor, ...],
    dims: Sequence[dict[int, str]],
    inputs: Sequence[str],
    outputs: Sequence[str],
    path: Path | None = None,
) -> onnx.ModelProto:
    """Trace ``graph`` on ``example`` with the named dims of its first inputs dynamic (the rest, its weights,
    of fixed shape); the model, written to ``path`` when given."""
    named: dict[str, torch.export.Dim] = {}

    def dim(d: dict[int, str]) -> dict:
        return {axis: named.setdefault(n, torch.export.Dim(n, min=1, max=1 << 16)) for axis, n in d.items()}

    # An input past the dims named is a graph's list of weights (fixed shapes).
    shapes: tuple = tuple(dim(d) for d in dims)
    if len(example) > len(dims):
        shapes += ([None] * len(example[len(dims)]),)
    quiet = logging.getLogger("torch.onnx")  # its notes on optional torchvision ops it skips
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with torch.no_grad(), warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")  # the exporter's notes on renamed dims and its own deprecations
            program = torch.onnx.export(
                graph,
                example,
                dynamo=True,
                input_names=list(inputs),
                output_names=list(outputs),
                dynamic_shapes=shapes,
                opset_version=OPSET,
                external_data=False,
                verbose=False,
            )
    finally:
        quiet.setLevel(level)
    model = program.model_proto
    if path is not None:
        onnx.save(model, str(path))
    return model


def _bind(
    template: onnx.ModelProto, names: Sequence[str], weights: Sequence[torch.Tensor], path: Path
) -> None:
    """Write ``template`` with its inputs ``names`` turned into initialisers holding ``weights``."""
    model = onnx.ModelProto()
    model.CopyFrom(template)
    given = {i.name for i in model.graph.input}
    if not set(names) <= given:
        raise RuntimeError(f"the traced graph lost weight inputs {sorted(set(names) - given)}")
    kept = [i for i in model.graph.input if i.name not in set(names)]
    del model.graph.input[:]
    model.graph.input.extend(kept)
    model.graph.initializer.extend(
        numpy_helper.from_array(w.detach().to(torch.float32).contiguous().numpy(), name)
        for name, w in zip(names, weights, strict=True)
    )
    onnx.save(model, str(path))


def export_onnx(
    matcher: CoffeeGlue,
    out_dir: str | Path,
    refiner: MatchRefiner | None = None,
    provenance: dict[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    quantize: str | None = None,
) -> Path:
    """Write the matcher (and refiner) as ONNX graphs and their manifest to ``out_dir``.

    The folder is written beside ``out_dir`` and moved in place when complete: an interrupted export leaves
    no partial folder that a runtime could pick up.

    Args:
        matcher: the model's matcher (``Coffee.model.matcher``).
        out_dir: the folder to write (replaced when it exists).
        refiner: the pipeline's match refiner, or None.
        provenance: extra manifest entries (e.g. the weights file and its digest).
        progress: called with a line before each graph (None: logged at INFO).
        quantize: ``"int8"``: the layers' matrices in int8 (see the module's docstring); None: float32.

    Returns:
        ``out_dir``.
    """
    if not isinstance(matcher, CoffeeGlue):
        raise TypeError(f"export_onnx exports a CoffeeGlue, got {type(matcher).__name__}")
    if quantize is not None and quantize not in QUANTIZE:
        raise ValueError(f"quantize must be None or one of {QUANTIZE}, got {quantize!r}")
    say = progress or log.info
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=out_dir.name + ".", dir=out_dir.parent))
    try:
        files: dict[str, Any] = {}
        d, h, n_in = matcher.descriptor_dim, matcher.num_heads, matcher.input_dim
        n, m = 7, 9  # example sizes; every point dim is dynamic
        k0, k1 = torch.rand(1, n, 2) * 2 - 1, torch.rand(1, m, 2) * 2 - 1
        x0, x1 = torch.randn(1, n, n_in), torch.randn(1, m, n_in)
        graph = EncoderGraph(matcher)
        say("encoder")
        io = (["kpts0", "kpts1", "desc0", "desc1"], ["desc0_out", "desc1_out", "encoding0", "encoding1"])
        _export(graph, (k0, k1, x0, x1), [{1: "n"}, {1: "m"}, {1: "n"}, {1: "m"}], *io, tmp / "encoder.onnx")
        files["encoder"] = {"file": "encoder.onnx", "inputs": io[0], "outputs": io[1]}
        with torch.no_grad():
            y0, y1, e0, e1 = graph(k0, k1, x0, x1)
        # One trace of each kind of layer (the last has no confidence head; a low-rank matcher's layers may
        # factor other maps) and of an assignment head, each bound to every layer of its kind's weights.
        data_dims = [{1: "n"}, {1: "m"}, {3: "n"}, {3: "m"}]
        traced: dict[tuple, onnx.ModelProto] = {}
        for i in range(matcher.n_layers):
            say(f"layer {i + 1} of {matcher.n_layers}")
            last = i == matcher.n_layers - 1
            outputs = ["desc0_out", "desc1_out"]
            if not last:
                outputs += ["logits0", "logits1", "matchability0", "matchability1"]
            inputs = ["desc0", "desc1", "encoding0", "encoding1"]
            layer = LayerGraph(matcher, i)
            kind = ("layer", last, repr(layer.spec), tuple(tuple(w.shape) for w in layer.weights))
            if kind not in traced:
                example = (y0, y1, e0, e1, list(layer.weights))
                traced[kind] = _export(layer, example, data_dims, inputs + layer.weight_names, outputs)
            _bind(traced[kind], layer.weight_names, layer.weights, tmp / f"layer{i}.onnx")
            if quantize == "int8":
                _quantize_int8(tmp / f"layer{i}.onnx")
            files[f"layer{i}"] = {"file": f"layer{i}.onnx", "inputs": inputs, "outputs": outputs}
            head = AssignmentGraph(matcher, i)
            kind = ("assignment", tuple(tuple(w.shape) for w in head.weights))
            if kind not in traced:
                dims = [{1: "n"}, {1: "m"}]
                names = ["desc0", "desc1", *head.weight_names]
                traced[kind] = _export(head, (y0, y1, list(head.weights)), dims, names, ["log_assignment"])
            _bind(traced[kind], head.weight_names, head.weights, tmp / f"assignment{i}.onnx")
            files[f"assignment{i}"] = {
                "file": f"assignment{i}.onnx",
                "inputs": ["desc0", "desc1"],
                "outputs": ["log_assignment"],
            }
        manifest: dict[str, Any] = {
            "format": ONNX_FORMAT,
            "version": ONNX_VERSION,
            "opset": OPSET,
            "matcher": {
                "digest": matcher_digest(matcher),
                "descriptor_dim": d,
                "num_heads": h,
                "input_dim": n_in,
                "n_layers": matcher.n_layers,
                "low_rank": dict(matcher.low_rank),
            },
            "refiner": None,
            "quantize": quantize,
            "files": files,
            "exported_with": {"torch": torch.__version__, **_versions()},
            **(provenance or {}),
        }
        if refiner is not None:
            say("refiner")
            s = refiner.patch_size
            p0, p1 = torch.rand(5, s, s), torch.rand(5, s, s)
            inputs, outputs = ["patches0", "patches1"], ["offsets"]
            _export(
                RefinerGraph(refiner), (p0, p1), [{0: "m"}, {0: "m"}], inputs, outputs, tmp / "refiner.onnx"
            )
            files["refiner"] = {"file": "refiner.onnx", "inputs": inputs, "outputs": outputs}
            manifest["refiner"] = {"digest": refiner_digest(refiner), **refiner.config}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.replace(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _quantize_int8(path: Path) -> None:
    """Store a graph's constant matrices as int8, in place (ONNX Runtime's dynamic quantization).

    The bound graphs transpose their weights inside (they were traced with the weights as inputs), and the
    quantizer takes only products by an initialiser: ONNX Runtime's basic optimisations fold those
    transposes into constants first.
    """
    import onnxruntime as ort
    from onnxruntime.quantization import QuantType, quantize_dynamic

    folded = path.with_suffix(".folded.onnx")
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    options.optimized_model_filepath = str(folded)
    options.log_severity_level = 3
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    quiet = logging.getLogger()  # the quantizer advises pre-processing on the root logger: not needed here
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        quantize_dynamic(folded, path, weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"])
    finally:
        quiet.setLevel(level)
        folded.unlink(missing_ok=True)


def _versions() -> dict[str, str]:
    from coffee import __version__

    return {"onnx": onnx.__version__, "coffee": __version__}
