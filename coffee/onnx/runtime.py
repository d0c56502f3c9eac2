"""Run a ``Coffee`` pipeline's learned parts under ONNX Runtime (``Coffee.from_pretrained(runtime="onnx")``).

```python
from coffee import Coffee

model = Coffee.from_pretrained(runtime="onnx")   # finds or exports the ONNX files of the shipped weights
result = model.relative_pose(image0, image1, K, sun0, sun1)
```

:class:`OnnxMatcherKernels` runs the matcher's steps (``coffee.matching.glue.MatcherKernels``) as the graphs
of an export folder, and the matcher keeps its control flow (early stopping, pruning), so its output is the
PyTorch one up to float rounding. :class:`OnnxMatchRefiner` does the same for the match refiner. The
detector and the descriptor stay in PyTorch. :func:`use_onnx` attaches a folder to a pipeline, after checking
that its digests are those of the pipeline's weights; :func:`onnx_folder` finds a folder for them: the one
named by the caller, one shipped beside the weights (``WEIGHTS.onnx/``), or one in the cache
(``$COFFEE_CACHE`` or ``~/.cache/coffee``), exported there on first use.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from coffee.matching.glue import CoffeeGlue, LayerHeads
from coffee.matching.refine import MatchRefiner
from coffee.onnx.export import export_onnx, matcher_digest, read_manifest, refiner_digest

if TYPE_CHECKING:
    import onnxruntime

    from coffee.pipeline import Coffee

__all__ = [
    "OnnxMatchRefiner",
    "OnnxMatcherKernels",
    "cache_root",
    "onnx_folder",
    "session",
    "use_onnx",
]

log = logging.getLogger(__name__)


def cache_root() -> Path:
    """Where exports made on first use go: ``$COFFEE_CACHE/onnx`` or ``~/.cache/coffee/onnx``."""
    base = os.environ.get("COFFEE_CACHE") or Path.home() / ".cache" / "coffee"
    return Path(base) / "onnx"


def session(path: str | Path, threads: int | None = None) -> onnxruntime.InferenceSession:
    """An ONNX Runtime session on the CPU with ``threads`` intra-op threads (None: PyTorch's count), all
    graph optimisations on."""
    try:
        import onnxruntime as ort
    except ImportError as err:  # a core dependency; only a broken install lacks it
        raise ImportError("runtime='onnx' needs onnxruntime: pip install onnxruntime") from err
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads or torch.get_num_threads())
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _feed(names: list[str], tensors: tuple[torch.Tensor, ...]) -> dict[str, np.ndarray]:
    out = {}
    for name, t in zip(names, tensors):
        if t.device.type != "cpu":
            raise ValueError(f"runtime='onnx' runs on the CPU; {name} is on {t.device}")
        out[name] = np.ascontiguousarray(t.detach().to(torch.float32).numpy())
    return out


class _Graph:
    """One graph of an export folder: call it with tensors, get tensors. A copy (``copy.deepcopy``, pickle)
    opens its own session on the same file."""

    def __init__(self, directory: Path, entry: Mapping[str, Any], threads: int | None) -> None:
        self._open(Path(directory), dict(entry), threads)

    def _open(self, directory: Path, entry: dict, threads: int | None) -> None:
        path = directory / entry["file"]
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing from the ONNX export: export again")
        self.directory, self.entry, self.threads = directory, entry, threads
        self.session = session(path, threads)
        self.inputs, self.outputs = list(entry["inputs"]), list(entry["outputs"])
        got = [i.name for i in self.session.get_inputs()]
        if got != self.inputs:
            raise ValueError(f"{path} takes {got}, its manifest says {self.inputs}: export again")

    def __getstate__(self) -> dict:
        return {"directory": self.directory, "entry": self.entry, "threads": self.threads}

    def __setstate__(self, state: dict) -> None:
        self._open(state["directory"], state["entry"], state["threads"])

    def __call__(self, *tensors: torch.Tensor) -> list[torch.Tensor]:
        return [torch.from_numpy(o) for o in self.session.run(self.outputs, _feed(self.inputs, tensors))]


class OnnxMatcherKernels:
    """``MatcherKernels`` of an export folder: the matcher's encoder, layers and heads under ONNX Runtime.

    Args:
        directory: an export folder (``coffee.onnx.export_onnx``).
        threads: intra-op threads of each session (None: PyTorch's count at load).
    """

    def __init__(self, directory: str | Path, threads: int | None = None) -> None:
        self.directory = Path(directory)
        manifest = read_manifest(self.directory)
        self.manifest = manifest
        self.quantize: str | None = manifest.get("quantize")  # None: float32
        files = manifest["files"]
        self.n_layers = int(manifest["matcher"]["n_layers"])
        self.encoder = _Graph(self.directory, files["encoder"], threads)
        self.layers = [_Graph(self.directory, files[f"layer{i}"], threads) for i in range(self.n_layers)]
        self.heads = [_Graph(self.directory, files[f"assignment{i}"], threads) for i in range(self.n_layers)]

    @staticmethod
    def _unpadded(mask0: torch.Tensor | None, mask1: torch.Tensor | None) -> None:
        if mask0 is not None or mask1 is not None:
            raise ValueError("the ONNX matcher graphs take no padding (CoffeeGlue runs them pair by pair)")

    def encode(self, k0, k1, desc0, desc1):
        return tuple(self.encoder(k0, k1, desc0, desc1))

    def layer(self, i, desc0, desc1, enc0, enc1, mask0, mask1):
        self._unpadded(mask0, mask1)
        out = self.layers[i](desc0, desc1, enc0, enc1)
        if len(out) == 2:
            return out[0], out[1], None
        return out[0], out[1], LayerHeads(*out[2:])

    def assignment(self, i, desc0, desc1, mask0, mask1):
        self._unpadded(mask0, mask1)
        return self.heads[i](desc0, desc1)[0]


class OnnxMatchRefiner(MatchRefiner):
    """A :class:`MatchRefiner` whose network runs as ``refiner.onnx`` of an export folder.

    Its config and weights are the refiner's it was made from (the passes, the patches and the confidence
    are read from them); ``forward`` runs the graph on CPU tensors without gradients, PyTorch otherwise.

    Args:
        refiner: the refiner the folder was exported from.
        directory: the export folder.
        threads: intra-op threads of the session (None: PyTorch's count at load).
    """

    def __init__(self, refiner: MatchRefiner, directory: str | Path, threads: int | None = None) -> None:
        super().__init__(**refiner.config)
        self.load_state_dict(refiner.state_dict())
        self.eval()
        entry = read_manifest(directory)["files"].get("refiner")
        if entry is None:
            raise ValueError(f"{directory} holds no refiner graph: export it with the pipeline's refiner")
        self.graph = _Graph(Path(directory), entry, threads)

    def forward(self, patches0: torch.Tensor, patches1: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() or patches0.device.type != "cpu" or patches0.shape[0] == 0:
            return super().forward(patches0, patches1)
        S = self.patch_size
        if tuple(patches0.shape[1:]) != (S, S) or patches1.shape != patches0.shape:
            return super().forward(patches0, patches1)  # its own checks say what is wrong
        return self.graph(patches0, patches1)[0].to(patches0.dtype)


def _check_digests(
    manifest: Mapping[str, Any],
    matcher: CoffeeGlue,
    refiner: MatchRefiner | None,
    quantize: str | None = None,
) -> str | None:
    """Why a folder does not fit these weights (or this quantization), or None when it does."""
    if manifest.get("quantize") != quantize:
        return f"its quantization is {manifest.get('quantize')}, not {quantize}"
    if manifest["matcher"]["digest"] != matcher_digest(matcher):
        return "its matcher digest is not this model's"
    if refiner is not None:
        if manifest.get("refiner") is None:
            return "it has no refiner and this pipeline has one"
        if manifest["refiner"]["digest"] != refiner_digest(refiner):
            return "its refiner digest is not this pipeline's"
    return None


def onnx_folder(
    coffee: Coffee,
    directory: str | Path | None = None,
    weights: str | Path | None = None,
    quantize: str | None = None,
) -> Path:
    """The export folder of a pipeline's weights, exported into the cache when there is none yet.

    Args:
        coffee: the pipeline.
        directory: a folder to use (must fit the weights) or None to look beside ``weights`` and in the
            cache.
        weights: the weights file the pipeline was loaded from (where a shipped folder would lie).
        quantize: the folder's quantization (``export_onnx``'s): None (float32) or ``"int8"``; a folder
            of another one does not fit.

    Raises:
        ValueError: ``directory`` does not fit the pipeline's weights or ``quantize``.
    """
    matcher, refiner = coffee.model.matcher, coffee.refiner
    if directory is not None:
        why = _check_digests(read_manifest(directory), matcher, refiner, quantize)
        if why:
            raise ValueError(f"{directory} does not fit these weights: {why}; export it from them")
        return Path(directory)
    key = matcher_digest(matcher) + ("" if refiner is None else "-" + refiner_digest(refiner))
    candidates = [cache_root() / (key if quantize is None else f"{key}-{quantize}")]
    if weights is not None:  # NAME.onnx/ or NAME.int8.onnx/ beside NAME.pt
        candidates.insert(0, Path(weights).with_suffix(".onnx" if quantize is None else f".{quantize}.onnx"))
    for folder in candidates:
        try:
            if _check_digests(read_manifest(folder), matcher, refiner, quantize) is None:
                return folder
        except (FileNotFoundError, ValueError):
            continue
    folder = candidates[-1]
    log.warning("exporting the model to ONNX once, into %s (about 15 s)", folder)
    provenance = {} if weights is None else {"weights": str(weights)}
    return export_onnx(matcher, folder, refiner, provenance=provenance, quantize=quantize)


def use_onnx(coffee: Coffee, directory: str | Path, threads: int | None = None) -> Coffee:
    """Run ``coffee``'s matcher and refiner as the graphs of ``directory`` (in place; returns it), float32
    or quantized as the folder was exported.

    Raises:
        ValueError: the folder's digests are not those of the pipeline's weights.
    """
    manifest = read_manifest(directory)
    why = _check_digests(manifest, coffee.model.matcher, coffee.refiner, manifest.get("quantize"))
    if why:
        raise ValueError(f"{directory} does not fit these weights: {why}; export it from them")
    coffee.model.matcher.runtime = OnnxMatcherKernels(directory, threads)
    if coffee.refiner is not None:
        coffee.refiner = OnnxMatchRefiner(coffee.refiner, directory, threads)
    return coffee
