"""The learned parts of COFFEE as fixed graphs: what ``coffee.onnx.export_onnx`` writes to ONNX.

Each graph is one step of a layer's inference with no control flow inside, so that its file runs under
any ONNX runtime; the control flow stays with the caller (``CoffeeGlue``'s adaptive depth and width,
``MatchRefiner.refine``'s passes), as :class:`~coffee.matching.glue.MatcherKernels` describes:

- :class:`EncoderGraph`: the matcher's input projection and rotary position encoding;
- :class:`LayerGraph`: one transformer layer, in its inference form (``FusedTransformerLayer``: output
  projections folded into the feed-forward nets, both frames' tokens in one product), and for every layer
  but the last the token-confidence logits and matchability that early stopping and pruning read;
- :class:`AssignmentGraph`: one layer's log-assignment (dual softmax with the matchability dustbins);
- :class:`RefinerGraph`: the match refiner's network on two patch stacks.

The layers' and the heads' weights are inputs of their graphs, so that one trace serves every layer: the
exporter binds a copy of it to each layer's weights, as initialisers.

The graphs take one pair of frames with no padding (``B = 1``, every point real) and any number of points.
They are built from a model and traced by the exporter; they are not for training (no gradient reaches the
model's parameters).
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from coffee.matching.glue import CoffeeGlue, FusedTransformerLayer, masked_log_double_softmax
from coffee.matching.refine import MatchRefiner

__all__ = ["AssignmentGraph", "EncoderGraph", "LayerGraph", "RefinerGraph", "frozen_copy"]


def frozen_copy(module: nn.Module) -> nn.Module:
    """A copy of ``module`` in eval mode whose parameters want no gradient (what a graph is traced from)."""
    # A matcher already running ONNX graphs holds sessions that do not copy: the copy runs PyTorch.
    runtime = getattr(module, "runtime", None)
    if runtime is not None:
        module.runtime = None
    try:
        out = copy.deepcopy(module).eval()
    finally:
        if runtime is not None:
            module.runtime = runtime
    for p in out.parameters():
        p.requires_grad_(False)
    return out


class EncoderGraph(nn.Module):
    """``(kpts0, kpts1, desc0, desc1) -> (desc0, desc1, encoding0, encoding1)``.

    Inputs: (1,N,2) and (1,M,2) normalised keypoints (``coffee.matching.normalize_keypoints``), (1,N,D_in)
    and (1,M,D_in) descriptors. Outputs: (1,N,D) and (1,M,D) projected descriptors, (2,1,1,N,D/H) and
    (2,1,1,M,D/H) rotary encodings.
    """

    def __init__(self, glue: CoffeeGlue) -> None:
        super().__init__()
        glue = frozen_copy(glue)
        self.input_proj = glue.input_proj
        self.posenc = glue.posenc

    def forward(self, kpts0, kpts1, desc0, desc1):
        dt = self.posenc.Wr.weight.dtype
        return (
            self.input_proj(desc0),
            self.input_proj(desc1),
            self.posenc(kpts0.to(dt)),
            self.posenc(kpts1.to(dt)),
        )


def _flatten(w: dict) -> tuple[list, list[torch.Tensor]]:
    """A ``FusedTransformerLayer`` weights dict as a spec and a flat list of tensors (:func:`_unflatten`)."""
    spec, flat = [], []
    for key, value in w.items():
        if len(value) == 2:  # a layer norm's (weight, bias)
            spec.append((key, None, None))
            flat += list(value)
            continue
        first, sizes, seconds = value
        spec.append((key, list(sizes), [s is not None for s in seconds]))
        flat += list(first)
        for s in seconds:
            if s is not None:
                flat += list(s)
    return spec, [t.detach().clone().contiguous() for t in flat]


def _unflatten(spec: list, flat: tuple[torch.Tensor, ...]) -> dict:
    out, k = {}, 0
    for key, sizes, has_second in spec:
        if sizes is None:
            out[key] = (flat[k], flat[k + 1])
            k += 2
            continue
        first = (flat[k], flat[k + 1])
        k += 2
        seconds = []
        for has in has_second:
            seconds.append((flat[k], flat[k + 1]) if has else None)
            k += 2 * has
        out[key] = (first, sizes, seconds)
    return out


class _WeightInputs(nn.Module):
    """A graph whose weights (:attr:`weights`, a list of tensors) are its last input."""

    weights: list[torch.Tensor]

    @property
    def weight_names(self) -> list[str]:
        """The weights' input names, in order."""
        return [f"weight{k}" for k in range(len(self.weights))]


class LayerGraph(_WeightInputs):
    """Transformer layer ``index``: ``(desc0, desc1, encoding0, encoding1, weights) -> (desc0, desc1[,
    logits0, logits1, matchability0, matchability1])``, the last four (1,N) / (1,M) for every layer but the
    last.

    The weights are inputs of the graph (:attr:`weights`, in order): every layer of a matcher has the same
    graph, which the exporter traces once and binds to each layer's weights as initialisers.
    """

    def __init__(self, glue: CoffeeGlue, index: int) -> None:
        super().__init__()
        glue = frozen_copy(glue)
        self.last = index == glue.n_layers - 1
        # A plain attribute, not a sub-module: its arithmetic only, with the weights given to forward.
        self.__dict__["fused"] = FusedTransformerLayer(glue.transformers[index])
        with torch.no_grad():
            self.spec, self.weights = _flatten(self.fused._weights())
            self.layer_weights = len(self.weights)
            if not self.last:
                token = glue.token_confidence[index].token[0]
                match = glue.log_assignment[index].matchability
                self.weights += [
                    t.detach().clone() for t in (token.weight, token.bias, match.weight, match.bias)
                ]

    def forward(self, desc0, desc1, encoding0, encoding1, weights: list[torch.Tensor]):
        w = _unflatten(self.spec, weights[: self.layer_weights])
        desc0, desc1 = self.fused(desc0, desc1, encoding0, encoding1, weights=w)
        if self.last:
            return desc0, desc1
        tw, tb, mw, mb = weights[self.layer_weights :]
        logits = [F.linear(d, tw, tb).squeeze(-1) for d in (desc0, desc1)]
        match = [torch.sigmoid(F.linear(d, mw, mb)).squeeze(-1) for d in (desc0, desc1)]
        return desc0, desc1, *logits, *match


class AssignmentGraph(_WeightInputs):
    """Layer ``index``'s assignment head: ``(desc0, desc1, weights) -> (1,N+1,M+1)`` log-assignment; the
    weights (:attr:`weights`: the final projection's and the matchability's) are inputs, as
    :class:`LayerGraph`'s."""

    def __init__(self, glue: CoffeeGlue, index: int) -> None:
        super().__init__()
        head = glue.log_assignment[index]
        self.weights = [
            t.detach().clone()
            for t in (
                head.final_proj.weight,
                head.final_proj.bias,
                head.matchability.weight,
                head.matchability.bias,
            )
        ]

    def forward(self, desc0, desc1, weights: list[torch.Tensor]):
        proj_weight, proj_bias, match_weight, match_bias = weights
        m0, m1 = F.linear(desc0, proj_weight, proj_bias), F.linear(desc1, proj_weight, proj_bias)
        scale = m0.shape[-1] ** -0.25
        sim = torch.einsum("bmd,bnd->bmn", m0 * scale, m1 * scale)
        z0, z1 = F.linear(desc0, match_weight, match_bias), F.linear(desc1, match_weight, match_bias)
        return masked_log_double_softmax(sim, z0, z1)


class RefinerGraph(nn.Module):
    """The match refiner's network: ``(patches0, patches1) -> (M,2)`` offsets (``MatchRefiner.forward``)."""

    def __init__(self, refiner: MatchRefiner) -> None:
        super().__init__()
        self.refiner = frozen_copy(refiner)

    def forward(self, patches0, patches1):
        return self.refiner(patches0, patches1)
