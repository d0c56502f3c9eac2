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

The graphs take one pair of frames with no padding (``B = 1``, every point real) and any number of points;
the weights are constants of the graph. They are built from a model and traced once by the exporter; they
are not for training (no gradient reaches the model's parameters).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from coffee.matching.glue import CoffeeGlue, FusedTransformerLayer, masked_log_double_softmax
from coffee.matching.refine import MatchRefiner

__all__ = ["AssignmentGraph", "EncoderGraph", "LayerGraph", "RefinerGraph", "frozen_copy"]


def frozen_copy(module: nn.Module) -> nn.Module:
    """A copy of ``module`` in eval mode whose parameters want no gradient (what a graph is traced from)."""
    import copy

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


class LayerGraph(nn.Module):
    """Transformer layer ``index``: ``(desc0, desc1, encoding0, encoding1) -> (desc0, desc1[, logits0,
    logits1, matchability0, matchability1])``, the last four (1,N) / (1,M) for every layer but the last."""

    def __init__(self, glue: CoffeeGlue, index: int) -> None:
        super().__init__()
        glue = frozen_copy(glue)
        self.last = index == glue.n_layers - 1
        # A plain attribute, not a sub-module: the folded weights are traced as the graph's constants.
        self.__dict__["fused"] = FusedTransformerLayer(glue.transformers[index])
        with torch.no_grad():
            self.fused._weights()
        if not self.last:
            token = glue.token_confidence[index].token[0]
            match = glue.log_assignment[index].matchability
            self.register_buffer("token_weight", token.weight.detach().clone())
            self.register_buffer("token_bias", token.bias.detach().clone())
            self.register_buffer("match_weight", match.weight.detach().clone())
            self.register_buffer("match_bias", match.bias.detach().clone())

    def forward(self, desc0, desc1, encoding0, encoding1):
        desc0, desc1 = self.fused(desc0, desc1, encoding0, encoding1)
        if self.last:
            return desc0, desc1
        logits = [F.linear(d, self.token_weight, self.token_bias).squeeze(-1) for d in (desc0, desc1)]
        match = [
            torch.sigmoid(F.linear(d, self.match_weight, self.match_bias)).squeeze(-1) for d in (desc0, desc1)
        ]
        return desc0, desc1, *logits, *match


class AssignmentGraph(nn.Module):
    """Layer ``index``'s assignment head: ``(desc0, desc1) -> (1,N+1,M+1)`` log-assignment."""

    def __init__(self, glue: CoffeeGlue, index: int) -> None:
        super().__init__()
        head = frozen_copy(glue.log_assignment[index])
        self.final_proj = head.final_proj
        self.matchability = head.matchability

    def forward(self, desc0, desc1):
        m0, m1 = self.final_proj(desc0), self.final_proj(desc1)
        scale = m0.shape[-1] ** -0.25
        sim = torch.einsum("bmd,bnd->bmn", m0 * scale, m1 * scale)
        return masked_log_double_softmax(sim, self.matchability(desc0), self.matchability(desc1))


class RefinerGraph(nn.Module):
    """The match refiner's network: ``(patches0, patches1) -> (M,2)`` offsets (``MatchRefiner.forward``)."""

    def __init__(self, refiner: MatchRefiner) -> None:
        super().__init__()
        self.refiner = frozen_copy(refiner)

    def forward(self, patches0, patches1):
        return self.refiner(patches0, patches1)
