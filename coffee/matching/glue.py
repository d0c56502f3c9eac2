"""CoffeeGlue: LightGlue built from kornia's blocks, with a forward that keeps the graph.

kornia's ``LightGlue.forward`` detaches the input descriptors, so a matching loss could never train the
sparse descriptor through it. ``CoffeeGlue`` owns the same sub-modules under the same names (a kornia
``LightGlue`` state dict loads as is, and so do the authors' weights after kornia's key renaming) and runs
its own forward:

- training: every layer runs on the whole (padded) batch and its ``MatchAssignment`` gives a
  log-assignment for deep supervision; the token-confidence logits of every layer but the last are kept
  for the confidence loss;
- evaluation: LightGlue's adaptive depth (stop when enough tokens are confident) and width (drop points
  that are confidently unmatchable), both optional; without gradients, each layer runs as
  ``FusedTransformerLayer``, the same function in fewer matrix products.

Keypoints are normalised here, with kornia's formula, and never range-checked: the rotary encoding is
defined for any position, so augmented keypoints that leave the image are fine; only absurd values are
clamped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import torch
import torch.nn.functional as F
from kornia.feature.lightglue import (
    LearnableFourierPositionalEncoding,
    MatchAssignment,
    TokenConfidence,
    TransformerLayer,
    apply_cached_rotary_emb,
    filter_matches,
)
from torch import nn

from coffee.checks import check_same_batch, check_shape

__all__ = [
    "CoffeeGlue",
    "FusedTransformerLayer",
    "LayerHeads",
    "LowRankLinear",
    "MatcherKernels",
    "MatcherOutput",
    "TorchKernels",
    "first_layers_state_dict",
    "masked_log_double_softmax",
    "normalize_keypoints",
]

# Pruning costs gathers; like kornia, only prune above this many points (-1: always).
_PRUNING_MIN_KEYPOINTS = {"cpu": -1, "mps": -1, "cuda": 1024, "flash": 1536}


@dataclass
class MatcherOutput:
    """What :class:`CoffeeGlue` returns.

    Attributes:
        log_assignment: (B,N+1,M+1) log-assignment of the last layer run; the last row / column are the
            dustbins. Entries of padded (or pruned) points hold a large negative value (log 0 in practice),
            except a pruned point's dustbin entry, which is 0 (certainly unmatched).
        matches0: (B,N) long, index into image 1 or -1 (unmatched, padded or pruned).
        matches1: (B,M) long, index into image 0 or -1.
        scores0: (B,N) probability of each point's mutual nearest neighbour, as in kornia: set also where
            it is below ``match_threshold`` (so that candidates can be ranked), 0 where there is none.
        scores1: (B,M).
        layer_log_assignments: training only, the (B,N+1,M+1) log-assignment of every layer, first to last
            (of the last only when the matcher's ``layer_outputs`` is off).
        confidence_logits0: (B,N) token-confidence logits of each layer run but the last (training: all
            layers but the last; evaluation: those computed for early stopping).
        confidence_logits1: (B,M) likewise.
        stop_layer: number of layers run.
        match_threshold: the score threshold that ``matches0`` / ``matches1`` used.
        mask0: (B,N) bool, True for real keypoints (all True when no mask was given).
        mask1: (B,M) bool.
    """

    log_assignment: torch.Tensor
    matches0: torch.Tensor
    matches1: torch.Tensor
    scores0: torch.Tensor
    scores1: torch.Tensor
    mask0: torch.Tensor
    mask1: torch.Tensor
    layer_log_assignments: list[torch.Tensor] = field(default_factory=list)
    confidence_logits0: list[torch.Tensor] = field(default_factory=list)
    confidence_logits1: list[torch.Tensor] = field(default_factory=list)
    stop_layer: int = 0
    match_threshold: float = 0.1

    @property
    def confidences0(self) -> list[torch.Tensor]:
        """Token confidences (probabilities) of image 0, one (B,N) per layer in ``confidence_logits0``."""
        return [torch.sigmoid(c) for c in self.confidence_logits0]

    @property
    def confidences1(self) -> list[torch.Tensor]:
        """Token confidences (probabilities) of image 1, one (B,M) per layer."""
        return [torch.sigmoid(c) for c in self.confidence_logits1]


def normalize_keypoints(kpts: torch.Tensor, image_size: torch.Tensor, bound: float = 4.0) -> torch.Tensor:
    """Normalise pixel keypoints like kornia's LightGlue, without its [-1, 1] range check.

    ``(k - wh / 2) / (max(w, h) / 2)`` puts keypoints inside the image in [-1, 1]. Keypoints outside it
    (augmentation) keep their geometry up to ``bound``; beyond it (junk in padding) they are clamped.

    Args:
        kpts: (B,N,2) xy pixels.
        image_size: (B,2) width, height in pixels.
        bound: clamp the normalised coordinates to [-bound, bound].

    Returns:
        (B,N,2) normalised coordinates.
    """
    size = image_size.to(kpts)
    shift = size / 2
    scale = size.max(-1).values / 2
    out = (kpts - shift[:, None]) / scale[:, None, None]
    return out.nan_to_num(0.0).clamp(-bound, bound)


def first_layers_state_dict(state: Mapping[str, torch.Tensor], n_layers: int, prefix: str = "") -> dict:
    """A ``CoffeeGlue`` (or kornia ``LightGlue``) state dict cut to its first ``n_layers`` layers.

    The transformer and assignment head of every layer from ``n_layers`` on, and the confidence heads from
    ``n_layers - 1`` on, are dropped, and so is the derived ``confidence_thresholds`` (its schedule depends
    on the depth). LightGlue is trained with a loss at every layer, so its first layers with their heads
    are a complete, shallower matcher; nothing is re-initialised.

    Args:
        state: the state dict; keys of other modules pass through.
        n_layers: layers to keep (>= 1).
        prefix: the matcher's key prefix in ``state`` (e.g. ``"matcher."`` in a ``CoffeeModel``'s).

    Returns:
        A new dict that ``CoffeeGlue(n_layers=n_layers, ...)`` loads with only ``confidence_thresholds``
        missing.
    """
    if n_layers < 1:
        raise ValueError(f"n_layers must be >= 1, got {n_layers}")
    kept = {"transformers": n_layers, "log_assignment": n_layers, "token_confidence": n_layers - 1}
    out = {}
    for key, value in state.items():
        if key.startswith(prefix):
            head, _, rest = key.removeprefix(prefix).partition(".")
            index = rest.partition(".")[0]
            if head == "confidence_thresholds":
                continue
            if head in kept and index.isdigit() and int(index) >= kept[head]:
                continue
        out[key] = value
    return out


def masked_log_double_softmax(
    sim: torch.Tensor,
    z0: torch.Tensor,
    z1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
) -> torch.Tensor:
    """LightGlue's log double softmax with sigmoid matchability, ignoring padded points.

    Without masks this is kornia's ``sigmoid_log_double_softmax``. With masks, padded columns take no
    probability from real rows (and the other way round), and entries that involve a padded point are
    set to a large negative value so that they never win a max and add nothing to ``exp``.

    Args:
        sim: (B,N,M) similarity.
        z0: (B,N,1) matchability logits of image 0.
        z1: (B,M,1) matchability logits of image 1.
        mask0: (B,N) bool, True for real points, or None.
        mask1: (B,M) bool, or None.

    Returns:
        (B,N+1,M+1) log-assignment.
    """
    b, n, m = sim.shape
    neg = torch.finfo(sim.dtype).min / 4  # log 0; finite so that 0 * neg stays 0 in the losses
    pair = None
    if mask0 is not None or mask1 is not None:
        v0 = mask0 if mask0 is not None else sim.new_ones((b, n), dtype=torch.bool)
        v1 = mask1 if mask1 is not None else sim.new_ones((b, m), dtype=torch.bool)
        pair = v0[:, :, None] & v1[:, None, :]
        sim = sim.masked_fill(~pair, neg)
    certainties = F.logsigmoid(z0) + F.logsigmoid(z1).transpose(1, 2)
    scores0 = F.log_softmax(sim, 2)
    scores1 = F.log_softmax(sim.transpose(-1, -2).contiguous(), 2).transpose(-1, -2)
    core = scores0 + scores1 + certainties
    row_bin = F.logsigmoid(-z0.squeeze(-1))
    col_bin = F.logsigmoid(-z1.squeeze(-1))
    if pair is not None:
        core = core.masked_fill(~pair, neg)
        row_bin = row_bin.masked_fill(~v0, neg)
        col_bin = col_bin.masked_fill(~v1, neg)
    top = torch.cat([core, row_bin[:, :, None]], dim=2)
    bottom = torch.cat([col_bin, col_bin.new_zeros((b, 1))], dim=1)[:, None, :]
    return torch.cat([top, bottom], dim=1)


def _assignment(la: MatchAssignment, desc0, desc1, mask0=None, mask1=None) -> torch.Tensor:
    """Run one kornia ``MatchAssignment`` head with padding masks; returns (B,N+1,M+1)."""
    mdesc0, mdesc1 = la.final_proj(desc0), la.final_proj(desc1)
    d = mdesc0.shape[-1]
    mdesc0, mdesc1 = mdesc0 / d**0.25, mdesc1 / d**0.25
    sim = torch.einsum("bmd,bnd->bmn", mdesc0, mdesc1)
    return masked_log_double_softmax(sim, la.matchability(desc0), la.matchability(desc1), mask0, mask1)


def _filter(log_assignment: torch.Tensor, threshold: float, mask0, mask1):
    """Mutual nearest neighbours above ``threshold``; -1 for padded points and empty sides."""
    b, n1, m1 = log_assignment.shape
    n, m = n1 - 1, m1 - 1
    if n == 0 or m == 0:
        dev, dt = log_assignment.device, log_assignment.dtype
        return (
            torch.full((b, n), -1, device=dev, dtype=torch.long),
            torch.full((b, m), -1, device=dev, dtype=torch.long),
            torch.zeros((b, n), device=dev, dtype=dt),
            torch.zeros((b, m), device=dev, dtype=dt),
        )
    m0, m1, s0, s1 = filter_matches(log_assignment, threshold)
    m0_raw, m1_raw = log_assignment[:, :-1, :-1].max(2).indices, log_assignment[:, :-1, :-1].max(1).indices
    m0 = torch.where(mask0, m0, -1)
    m1 = torch.where(mask1, m1, -1)
    # A padded partner can only win when a row has no real partner at all: drop it.
    m0 = torch.where((m0 >= 0) & mask1.gather(1, m0.clamp(min=0)), m0, -1)
    m1 = torch.where((m1 >= 0) & mask0.gather(1, m1.clamp(min=0)), m1, -1)
    # Scores follow kornia: the probability of the mutual nearest neighbour, also below the threshold (useful
    # to rank candidates), 0 where there is none or it is padding.
    s0 = torch.where(mask0 & mask1.gather(1, m0_raw.clamp(min=0)), s0, 0.0)
    s1 = torch.where(mask1 & mask0.gather(1, m1_raw.clamp(min=0)), s1, 0.0)
    return m0, m1, s0, s1


class LowRankLinear(nn.Module):
    """A linear map stored as two factors, ``up(down(x))``: ``rank * (in + out)`` multiply-adds a token
    instead of ``in * out``.

    ``coffee.matching.compress.fit_low_rank`` fits the factors of a trained map to the subspace its outputs
    use; :class:`CoffeeGlue` builds these in place of the maps its ``low_rank`` names, and its inference
    layers (:class:`FusedTransformerLayer`) run the two factors as they are.

    Args:
        in_features: input width.
        out_features: output width.
        rank: width of the factors (>= 1).
        device, dtype: of the factors, as ``nn.Linear``'s.
    """

    def __init__(self, in_features: int, out_features: int, rank: int, device=None, dtype=None) -> None:
        super().__init__()
        if isinstance(rank, bool) or not isinstance(rank, int) or rank < 1:
            raise ValueError(f"rank must be a whole number >= 1, got {rank!r}")
        self.in_features, self.out_features, self.rank = in_features, out_features, rank
        self.down = nn.Linear(in_features, rank, device=device, dtype=dtype)
        self.up = nn.Linear(rank, out_features, device=device, dtype=dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., in_features) -> (..., out_features)."""
        return self.up(self.down(x))

    def dense(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The (out, in) weight and (out,) bias of the same affine map as one matrix."""
        return self.up.weight @ self.down.weight, self.up.weight @ self.down.bias + self.up.bias

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, rank={self.rank}"


def _dense(module: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, bias) of an ``nn.Linear`` or :class:`LowRankLinear` as one affine map."""
    if isinstance(module, LowRankLinear):
        return module.dense()
    return module.weight, module.bias


# A fused map: its first product over the tokens, the output widths it splits into, and each part's second
# product (None where the map is one matrix). Several maps of the same input share the first product.
_Fused = tuple[tuple[torch.Tensor, torch.Tensor], list[int], list[tuple[torch.Tensor, torch.Tensor] | None]]


def _fuse(modules: list[nn.Module], rows: torch.Tensor | None = None) -> _Fused:
    """The maps ``modules`` of one input as one :data:`_Fused`; ``rows`` reorders a single map's outputs."""
    firsts, sizes, seconds = [], [], []
    for module in modules:
        if isinstance(module, LowRankLinear):
            first, second = (module.down.weight, module.down.bias), (module.up.weight, module.up.bias)
            if rows is not None:
                second = (second[0][rows], second[1][rows])
        else:
            first, second = (module.weight, module.bias), None
            if rows is not None:
                first = (first[0][rows], first[1][rows])
        firsts.append(first)
        sizes.append(first[0].shape[0])
        seconds.append(None if second is None else (second[0].contiguous(), second[1].contiguous()))
    if len(firsts) == 1:  # the map's own tensors, no copy
        return (firsts[0][0].contiguous(), firsts[0][1].contiguous()), sizes, seconds
    weight = torch.cat([w for w, _ in firsts]).contiguous()
    bias = torch.cat([b for _, b in firsts]).contiguous()
    return (weight, bias), sizes, seconds


def _run(x: torch.Tensor, fused: _Fused) -> list[torch.Tensor]:
    """Apply a :data:`_Fused` map: one output per map it holds."""
    first, sizes, seconds = fused
    y = F.linear(x, *first)
    parts = y.split(sizes, -1) if len(sizes) > 1 else (y,)
    return [p if s is None else F.linear(p, *s) for p, s in zip(parts, seconds)]


def _attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, keys: torch.Tensor | None) -> torch.Tensor:
    """Scaled dot-product attention of (B,H,T,D/H) tensors; ``keys`` (B,1,1,S) bool masks padded keys.

    In bfloat16 on the CPU, two batched products and a softmax: PyTorch's fused CPU kernel is slower than
    that in bfloat16 (2.3 against 1.0 ms for 4 heads of 300 tokens, AVX-512 BF16). A query with no real
    key gives NaN in both forms, zeroed as kornia does.
    """
    if q.dtype == torch.bfloat16 and q.device.type == "cpu":
        logits = (q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)
        if keys is not None:
            logits = logits.masked_fill(~keys, float("-inf"))
        out = logits.softmax(-1) @ v
    else:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=keys)
    return out if keys is None else out.nan_to_num()


# The entries of FusedTransformerLayer's weights that are a layer norm's (weight, bias), not a fused map.
_NORMS = ("self_norm", "cross_norm")


class FusedTransformerLayer:
    """Inference form of one kornia ``TransformerLayer``: the same function in fewer matrix products.

    Every linear map the layer applies token by token runs once over both images' tokens together
    instead of once per image, and each block's output projection is folded into the first linear map of
    its feed-forward net (the net's first map is linear, so
    ``W_1 [x; W_o m + b_o] + b_1 = [W_1a, W_1b W_o] [x; m] + (b_1 + W_1b b_o)``). That removes two of the
    nineteen ``d x d`` blocks of multiply-adds a token costs, and the products that are left are fewer
    and larger. Equal to the layer up to float rounding (tested). A map stored as two factors
    (:class:`LowRankLinear`) runs as its two products; folded into the feed-forward net, an output projection
    becomes part of that net's first factor.

    The folded weights are derived from the layer's parameters without gradients and rebuilt whenever a
    parameter changes (a new tensor or an in-place update: an optimiser step, ``load_state_dict``); they
    hold about 13 ``d x d`` floats a layer beside the layer's own (31 MB for the 9-layer 256-d matcher).
    Gradients would not reach the parameters, so a call that could record them for a parameter that
    wants them is refused: :class:`CoffeeGlue` calls it under ``torch.no_grad`` or
    ``torch.inference_mode``, and kornia's layer otherwise.

    Args:
        layer: the kornia ``TransformerLayer`` to run.
    """

    def __init__(self, layer: TransformerLayer) -> None:
        self.layer = layer
        self._key: tuple | None = None
        self._w: dict[str, _Fused] = {}

    def _weights(self) -> dict[str, _Fused]:
        params = list(self.layer.parameters())
        if torch.is_grad_enabled() and any(p.requires_grad for p in params):
            raise RuntimeError(
                "FusedTransformerLayer is for inference: its folded weights carry no gradient to the "
                "layer's parameters; run it under torch.no_grad() or torch.inference_mode(), or call the "
                "kornia layer itself to train"
            )
        # The version counter moves with every in-place update, so the key sees optimiser steps too.
        key = tuple((p.data_ptr(), p._version, p.dtype) for p in params)
        if key == self._key:
            return self._w
        sa, ca = self.layer.self_attn, self.layer.cross_attn
        d, h = sa.embed_dim, sa.num_heads
        with torch.no_grad():
            # kornia lays Wqkv's rows out as (head, head_dim, 3); (3, head, head_dim) gives q | k | v.
            rows = torch.arange(3 * d, device=params[0].device)
            rows = rows.view(h, d // h, 3).permute(2, 0, 1).reshape(3 * d)

            def fold(ffn: nn.Sequential, out: nn.Module) -> _Fused:
                (w1, b1), sizes, seconds = _fuse([ffn[0]])
                w_out, b_out = _dense(out)
                w1b = w1[:, d:]
                weight = torch.cat([w1[:, :d], w1b @ w_out], 1)
                return (weight.contiguous(), b1 + w1b @ b_out), sizes, seconds

            self._w = {
                "qkv": _fuse([sa.Wqkv], rows),
                "self_ffn1": fold(sa.ffn, sa.out_proj),
                "self_ffn2": _fuse([sa.ffn[3]]),
                "qk_v": _fuse([ca.to_qk, ca.to_v]),
                "cross_ffn1": fold(ca.ffn, ca.to_out),
                "cross_ffn2": _fuse([ca.ffn[3]]),
                "self_norm": (sa.ffn[1].weight, sa.ffn[1].bias),
                "cross_norm": (ca.ffn[1].weight, ca.ffn[1].bias),
            }
        self._key = key
        return self._w

    def maps(self) -> dict[str, _Fused]:
        """The folded linear maps alone (the layer norms' weights left out)."""
        return {k: v for k, v in self._weights().items() if k not in _NORMS}

    def __call__(
        self,
        desc0: torch.Tensor,
        desc1: torch.Tensor,
        encoding0: torch.Tensor,
        encoding1: torch.Tensor,
        mask0: torch.Tensor | None = None,
        mask1: torch.Tensor | None = None,
        weights: dict | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the layer.

        Args:
            desc0: (B,N,D) descriptors of image 0.
            desc1: (B,M,D).
            encoding0: (2,B,1,N,D/H) rotary encoding of image 0, as ``LearnableFourierPositionalEncoding``.
            encoding1: (2,B,1,M,D/H).
            mask0: (B,N) bool, False for padding, or None (no padding); with it, ``mask1`` too.
            mask1: (B,M) bool or None.
            weights: the folded weights to run with, in the structure of :meth:`_weights` (what it gives
                when None); ``coffee.onnx.graphs.LayerGraph`` passes them in as a graph's inputs.

        Returns:
            The updated ``(desc0, desc1)``, as ``layer(desc0, desc1, encoding0, encoding1)``; with masks,
            as kornia's masked layer at the real points (padded points attend to the real ones here
            instead of to none: their outputs are not defined).
        """
        w = self._weights() if weights is None else weights
        sa = self.layer.self_attn
        h, n = sa.num_heads, desc0.shape[1]
        split = lambda t: t.unflatten(-1, (h, -1)).transpose(1, 2)  # (B,T,D) -> (B,H,T,D/H)
        merge = lambda t: t.transpose(1, 2).flatten(start_dim=-2)
        # Padding masks the keys only, (B,1,1,T); a side with no real point gives NaN, zeroed as kornia does.
        keys0 = None if mask0 is None else mask0[:, None, None, :]
        keys1 = None if mask1 is None else mask1[:, None, None, :]

        x = torch.cat([desc0, desc1], 1)
        enc = torch.cat([encoding0, encoding1], -2)
        (qkv,) = _run(x, w["qkv"])
        q, k, v = (split(t) for t in qkv.chunk(3, -1))
        q, k = apply_cached_rotary_emb(enc, q), apply_cached_rotary_emb(enc, k)
        ctx = torch.cat(
            [
                _attention(q[:, :, :n], k[:, :, :n], v[:, :, :n], keys0),
                _attention(q[:, :, n:], k[:, :, n:], v[:, :, n:], keys1),
            ],
            2,
        )
        eps = (sa.ffn[1].eps, self.layer.cross_attn.ffn[1].eps)
        x = x + self._ffn(x, merge(ctx), w["self_ffn1"], w["self_norm"], eps[0], w["self_ffn2"])
        qk, v = (split(t) for t in _run(x, w["qk_v"]))
        qk0, qk1 = qk[:, :, :n], qk[:, :, n:]
        msg = torch.cat(
            [_attention(qk0, qk1, v[:, :, n:], keys1), _attention(qk1, qk0, v[:, :, :n], keys0)], 2
        )
        x = x + self._ffn(x, merge(msg), w["cross_ffn1"], w["cross_norm"], eps[1], w["cross_ffn2"])
        return x[:, :n], x[:, n:]

    @staticmethod
    def _ffn(x, message, first: _Fused, norm: tuple, eps: float, second: _Fused) -> torch.Tensor:
        (y,) = _run(torch.cat([x, message], -1), first)
        y = F.layer_norm(y, norm[0].shape, norm[0], norm[1], eps)
        return _run(F.gelu(y), second)[0]


class LayerHeads(NamedTuple):
    """What LightGlue's adaptive depth and width read after a layer (each (B,N) or (B,M)).

    Attributes:
        logits0, logits1: token-confidence logits of the layer's outputs (early stopping).
        matchability0, matchability1: matchability probabilities of its assignment head (pruning).
    """

    logits0: torch.Tensor
    logits1: torch.Tensor
    matchability0: torch.Tensor
    matchability1: torch.Tensor


class MatcherKernels(Protocol):
    """The arithmetic of :class:`CoffeeGlue`'s inference, by step; the matcher keeps the control flow
    (when to stop, which points to prune, scattering back).

    The matcher's own (:class:`TorchKernels`) runs its layers in PyTorch; ``coffee.onnx.OnnxMatcherKernels``
    runs the same steps as ONNX graphs under ONNX Runtime (``CoffeeGlue.runtime``). Masks are (B,N) bool or
    None (no padding).
    """

    def encode(
        self, k0: torch.Tensor, k1: torch.Tensor, desc0: torch.Tensor, desc1: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Normalised (B,N,2) keypoints and input descriptors -> projected descriptors, rotary encodings."""
        ...

    def layer(
        self,
        i: int,
        desc0: torch.Tensor,
        desc1: torch.Tensor,
        enc0: torch.Tensor,
        enc1: torch.Tensor,
        mask0: torch.Tensor | None,
        mask1: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, LayerHeads | None]:
        """Transformer layer ``i`` and, for every layer but the last, the heads on its outputs."""
        ...

    def assignment(
        self,
        i: int,
        desc0: torch.Tensor,
        desc1: torch.Tensor,
        mask0: torch.Tensor | None,
        mask1: torch.Tensor | None,
    ) -> torch.Tensor:
        """Layer ``i``'s (B,N+1,M+1) log-assignment."""
        ...


class TorchKernels:
    """:class:`MatcherKernels` of a :class:`CoffeeGlue` in PyTorch: its fused layers without gradients
    (:class:`FusedTransformerLayer`), kornia's layers otherwise (and for FlashAttention on CUDA).

    Args:
        glue: the matcher.
        dtype: the dtype the fused layers run in, weights and descriptors, between the encoder and the
            heads; None: the weights' own. ``torch.bfloat16`` keeps a bfloat16 copy of each layer's folded
            weights (made once, again after the weights change) and runs the layers' products, attention
            and norms in it: about 2.5x the float32 rate where the CPU multiplies in bfloat16 (AVX-512
            BF16, AMX), and far slower where it does not. The keypoints' encoding is computed in float32
            before it is rounded, and the heads (confidences, matchability, the log-assignment) run in
            float32 on the layers' outputs. Only without gradients: training runs the weights' dtype.
    """

    def __init__(self, glue: CoffeeGlue, dtype: torch.dtype | None = None) -> None:
        if dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype, got {dtype}")
        self.glue = glue
        self.dtype = dtype
        self._cast: dict[int, tuple[tuple | None, dict]] = {}  # layer -> (key of its weights, the copy)

    def _low(self, t: torch.Tensor) -> bool:
        return self.dtype is not None and t.dtype != self.dtype and not torch.is_grad_enabled()

    def _weights(self, i: int, fused: FusedTransformerLayer) -> dict | None:
        """Layer ``i``'s folded weights in :attr:`dtype` (None: its own)."""
        w = fused._weights()
        if self.dtype is None or w["qkv"][0][0].dtype == self.dtype:
            return None
        key, copy = self._cast.get(i, (None, {}))
        if key != fused._key:
            pair = lambda t: None if t is None else (t[0].to(self.dtype), t[1].to(self.dtype))
            copy = {
                k: pair(v) if k in _NORMS else (pair(v[0]), v[1], [pair(s) for s in v[2]])
                for k, v in w.items()
            }
            self._cast[i] = (fused._key, copy)
        return copy

    def encode(self, k0, k1, desc0, desc1):
        out = self.glue._encode(k0, k1, desc0, desc1)
        return tuple(t.to(self.dtype) for t in out) if self._low(desc0) else out

    def layer(self, i, desc0, desc1, enc0, enc1, mask0, mask1):
        glue = self.glue
        fused = not torch.is_grad_enabled() and not (glue.flash and desc0.device.type == "cuda")
        if fused:
            layer = glue._fused_layers()[i]
            desc0, desc1 = layer(desc0, desc1, enc0, enc1, mask0, mask1, weights=self._weights(i, layer))
        else:
            am0, am1 = (None, None) if mask0 is None else (mask0[:, None, :, None], mask1[:, None, :, None])
            desc0, desc1 = glue.transformers[i](desc0, desc1, enc0, enc1, mask0=am0, mask1=am1)
        if i == glue.n_layers - 1:
            return desc0, desc1, None
        la = glue.log_assignment[i]
        d0, d1 = self._heads_in(desc0), self._heads_in(desc1)
        heads = LayerHeads(
            glue._token_logits(i, d0),
            glue._token_logits(i, d1),
            la.get_matchability(d0),
            la.get_matchability(d1),
        )
        return desc0, desc1, heads

    def _heads_in(self, desc: torch.Tensor) -> torch.Tensor:
        """The heads' input: the layers' output in the heads' dtype."""
        return desc.to(self.glue.log_assignment[0].final_proj.weight.dtype)

    def assignment(self, i, desc0, desc1, mask0, mask1):
        return _assignment(
            self.glue.log_assignment[i], self._heads_in(desc0), self._heads_in(desc1), mask0, mask1
        )


class CoffeeGlue(nn.Module):
    """LightGlue matcher whose forward keeps the graph back to the input descriptors.

    Sub-module names follow kornia's ``LightGlue`` (``input_proj``, ``posenc``, ``transformers``,
    ``log_assignment``, ``token_confidence``), so ``load_state_dict`` takes its state dict.

    Args:
        descriptor_dim: width of the transformer (the paper: 256).
        n_layers: number of self + cross attention layers (the paper: 9).
        num_heads: attention heads (the paper: 4).
        input_dim: width of the input descriptors; a linear projection is added when it differs.
        flash: let kornia run CUDA attention in float16 (FlashAttention); ignored on CPU.
        depth_confidence: evaluation only, stop early once this fraction of points is confident;
            -1 disables adaptive depth.
        width_confidence: evaluation only, prune points whose matchability is below
            ``1 - width_confidence``; -1 disables adaptive width.
        filter_threshold: minimum match probability for ``matches0`` / ``matches1``.
        keypoint_bound: normalised keypoints are clamped to [-bound, bound] (see ``normalize_keypoints``).
        pruning_min_keypoints: prune only images with more points than this; None uses kornia's
            per-device defaults (-1 on CPU: always).
        low_rank: linear maps stored as two factors (:class:`LowRankLinear`), by their names in this module
            (``"transformers.0.self_attn.Wqkv"``) with their ranks; None: none. What
            ``coffee.matching.compress.fit_low_rank`` writes, so that a weights file of a compressed matcher
            rebuilds it.

    Attribute ``runtime`` (None; not part of the config): other :class:`MatcherKernels` to run inference on,
    e.g. ``coffee.onnx.OnnxMatcherKernels`` (ONNX Runtime); training and gradients always run in PyTorch.

    Attribute ``layer_outputs`` (True; not part of the config, training sets it from its loss): in training,
    also give every layer's log-assignment and token-confidence logits (deep supervision). False when the
    loss reads the last layer only (the paper's): the heads of the other layers are not run.
    """

    def __init__(
        self,
        descriptor_dim: int = 256,
        n_layers: int = 9,
        num_heads: int = 4,
        input_dim: int = 256,
        flash: bool = False,
        depth_confidence: float = 0.95,
        width_confidence: float = 0.99,
        filter_threshold: float = 0.1,
        keypoint_bound: float = 4.0,
        pruning_min_keypoints: int | None = None,
        low_rank: Mapping[str, int] | None = None,
    ) -> None:
        super().__init__()
        if descriptor_dim % num_heads != 0:
            raise ValueError(
                f"descriptor_dim ({descriptor_dim}) must be divisible by num_heads ({num_heads})"
            )
        if n_layers < 1:
            raise ValueError(f"n_layers must be >= 1, got {n_layers}")
        self.descriptor_dim = descriptor_dim
        self.n_layers = n_layers
        self.num_heads = num_heads
        self.input_dim = input_dim
        self.flash = flash
        self.depth_confidence = depth_confidence
        self.width_confidence = width_confidence
        self.filter_threshold = filter_threshold
        self.keypoint_bound = keypoint_bound
        self.pruning_min_keypoints = pruning_min_keypoints
        self.layer_outputs = True
        self.runtime: MatcherKernels | None = None

        self.input_proj: nn.Module = (
            nn.Linear(input_dim, descriptor_dim) if input_dim != descriptor_dim else nn.Identity()
        )
        head_dim = descriptor_dim // num_heads
        # Rotary encoding of (x, y) only, as the authors did (no scale or orientation).
        self.posenc = LearnableFourierPositionalEncoding(2, head_dim, head_dim)
        self.transformers = nn.ModuleList(
            [TransformerLayer(descriptor_dim, num_heads, flash) for _ in range(n_layers)]
        )
        self._fused: list[FusedTransformerLayer] = []  # built on first use, see _fused_layers
        self.log_assignment = nn.ModuleList([MatchAssignment(descriptor_dim) for _ in range(n_layers)])
        self.token_confidence = nn.ModuleList([TokenConfidence(descriptor_dim) for _ in range(n_layers - 1)])
        # LightGlue's schedule: stricter confidence early, 0.8 at the end.
        thresholds = [min(max(0.8 + 0.1 * math.exp(-4.0 * i / n_layers), 0.0), 1.0) for i in range(n_layers)]
        self.register_buffer("confidence_thresholds", torch.tensor(thresholds))
        self.low_rank = {str(k): int(v) for k, v in (low_rank or {}).items()}
        for name, rank in self.low_rank.items():
            parent, _, leaf = name.rpartition(".")
            try:
                owner = self.get_submodule(parent)
                linear = getattr(owner, leaf)
            except AttributeError:
                linear = None
            if not isinstance(linear, nn.Linear):
                raise ValueError(f"low_rank names {name!r}, which is not a linear map of this matcher")
            like = {"device": linear.weight.device, "dtype": linear.weight.dtype}
            setattr(owner, leaf, LowRankLinear(linear.in_features, linear.out_features, rank, **like))

    # ----------------------------------------------------------------------------------------------
    def forward(
        self,
        kpts0: torch.Tensor,
        kpts1: torch.Tensor,
        desc0: torch.Tensor,
        desc1: torch.Tensor,
        image_size0: torch.Tensor,
        image_size1: torch.Tensor,
        mask0: torch.Tensor | None = None,
        mask1: torch.Tensor | None = None,
    ) -> MatcherOutput:
        """Match two sets of keypoints.

        Args:
            kpts0: (B,N,2) xy pixels of image 0.
            kpts1: (B,M,2) xy pixels of image 1.
            desc0: (B,N,input_dim) descriptors of image 0 (gradients flow back into them).
            desc1: (B,M,input_dim).
            image_size0: (B,2) or (2,) width, height of image 0.
            image_size1: (B,2) or (2,).
            mask0: (B,N) bool, False for padding, or None.
            mask1: (B,M) bool, or None.

        Returns:
            :class:`MatcherOutput`.
        """
        kpts0, kpts1, desc0, desc1, size0, size1, mask0, mask1 = self._check(
            kpts0, kpts1, desc0, desc1, image_size0, image_size1, mask0, mask1
        )
        b, n, m = kpts0.shape[0], kpts0.shape[1], kpts1.shape[1]
        if n == 0 or m == 0:
            return self._empty(desc0, desc1, mask0, mask1)
        k0 = normalize_keypoints(kpts0, size0, self.keypoint_bound)
        k1 = normalize_keypoints(kpts1, size1, self.keypoint_bound)
        if self.training:
            return self._forward_train(k0, k1, desc0, desc1, mask0, mask1)
        if (self.width_confidence > 0 or not isinstance(self.kernels(kpts0.device), TorchKernels)) and b > 1:
            # Pruning keeps a different number of points per pair, and a runtime's graphs take no padding:
            # run the pairs one at a time.
            outs = [
                self._forward_eval(k0[i : i + 1], k1[i : i + 1], desc0[i : i + 1], desc1[i : i + 1],
                                   mask0[i : i + 1], mask1[i : i + 1])
                for i in range(b)
            ]  # fmt: skip
            return self._stack(outs)
        return self._forward_eval(k0, k1, desc0, desc1, mask0, mask1)

    # ----------------------------------------------------------------------------------------------
    def _check(self, kpts0, kpts1, desc0, desc1, size0, size1, mask0, mask1):
        check_shape(kpts0, ["B", "N", "2"], "kpts0")
        check_shape(kpts1, ["B", "M", "2"], "kpts1")
        check_shape(desc0, ["B", "N", "D"], "desc0")
        check_shape(desc1, ["B", "M", "D"], "desc1")
        b = check_same_batch(("kpts0", kpts0), ("kpts1", kpts1), ("desc0", desc0), ("desc1", desc1))
        if desc0.shape[1] != kpts0.shape[1] or desc1.shape[1] != kpts1.shape[1]:
            raise ValueError(
                f"descriptors and keypoints disagree on the number of points: kpts0 {tuple(kpts0.shape)}, "
                f"desc0 {tuple(desc0.shape)}, kpts1 {tuple(kpts1.shape)}, desc1 {tuple(desc1.shape)}"
            )
        for name, d in (("desc0", desc0), ("desc1", desc1)):
            if d.shape[-1] != self.input_dim:
                raise ValueError(f"{name} has {d.shape[-1]} channels, the matcher expects {self.input_dim}")
        sizes = []
        for name, s in (("image_size0", size0), ("image_size1", size1)):
            s = torch.as_tensor(s, device=kpts0.device)
            if s.dim() == 1:
                s = s[None].expand(b, -1)
            check_shape(s, [str(b), "2"], name)
            if bool((s <= 0).any()):
                raise ValueError(f"{name} must be positive (width, height), got {s.tolist()}")
            sizes.append(s)
        masks = []
        for name, mk, k in (("mask0", mask0, kpts0), ("mask1", mask1, kpts1)):
            if mk is None:
                mk = torch.ones(k.shape[:2], dtype=torch.bool, device=k.device)
            else:
                check_shape(mk, [str(b), str(k.shape[1])], name)
                mk = mk.bool()
            masks.append(mk)
        return kpts0, kpts1, desc0, desc1, sizes[0], sizes[1], masks[0], masks[1]

    def _empty(self, desc0, desc1, mask0, mask1) -> MatcherOutput:
        b, n, m = desc0.shape[0], desc0.shape[1], desc1.shape[1]
        # All mass in the dustbins (log 1 = 0), still attached to the inputs so that backward() works.
        la = desc0.new_zeros((b, n + 1, m + 1)) + 0.0 * (desc0.sum() + desc1.sum())
        layers = [la] * self.n_layers if self.training else []
        return self._output(la, mask0, mask1, layer_log_assignments=layers, stop_layer=0)

    def _output(self, la: torch.Tensor, mask0, mask1, **fields) -> MatcherOutput:
        """A :class:`MatcherOutput` from the final log-assignment: its matches at the filter threshold."""
        m0, m1, s0, s1 = _filter(la, self.filter_threshold, mask0, mask1)
        return MatcherOutput(
            log_assignment=la,
            matches0=m0,
            matches1=m1,
            scores0=s0,
            scores1=s1,
            mask0=mask0,
            mask1=mask1,
            match_threshold=self.filter_threshold,
            **fields,
        )

    def _encode(self, k0, k1, desc0, desc1):
        desc0 = self.input_proj(desc0)
        desc1 = self.input_proj(desc1)
        dt = self.posenc.Wr.weight.dtype
        return desc0, desc1, self.posenc(k0.to(dt)), self.posenc(k1.to(dt))

    @staticmethod
    def _attn_masks(mask0, mask1):
        # kornia's masked_forward builds mask0 & mask1^T: (B,1,N,1) gives a (B,1,N,M) head-broadcast mask.
        if bool(mask0.all()) and bool(mask1.all()):
            return None, None
        return mask0[:, None, :, None], mask1[:, None, :, None]

    def _token_logits(self, i: int, desc: torch.Tensor) -> torch.Tensor:
        # Same head as kornia's TokenConfidence, before its sigmoid; detached as in LightGlue.
        return self.token_confidence[i].token[0](desc.detach()).squeeze(-1)

    def _forward_train(self, k0, k1, desc0, desc1, mask0, mask1) -> MatcherOutput:
        desc0, desc1, enc0, enc1 = self._encode(k0, k1, desc0, desc1)
        am0, am1 = self._attn_masks(mask0, mask1)
        las, c0s, c1s = [], [], []
        last = self.n_layers - 1
        for i in range(self.n_layers):
            desc0, desc1 = self.transformers[i](desc0, desc1, enc0, enc1, mask0=am0, mask1=am1)
            if i == last or self.layer_outputs:
                las.append(_assignment(self.log_assignment[i], desc0, desc1, mask0, mask1))
            if i < last and self.layer_outputs:
                c0s.append(self._token_logits(i, desc0))
                c1s.append(self._token_logits(i, desc1))
        return self._output(
            las[-1],
            mask0,
            mask1,
            layer_log_assignments=las,
            confidence_logits0=c0s,
            confidence_logits1=c1s,
            stop_layer=self.n_layers,
        )

    def _fused_layers(self) -> list[FusedTransformerLayer]:
        if len(self._fused) != len(self.transformers) or any(
            f.layer is not t for f, t in zip(self._fused, self.transformers)
        ):
            self._fused = [FusedTransformerLayer(t) for t in self.transformers]
        return self._fused

    def _min_prune(self, device: torch.device) -> int:
        if self.pruning_min_keypoints is not None:
            return self.pruning_min_keypoints
        if device.type == "cuda" and self.flash:
            return _PRUNING_MIN_KEYPOINTS["flash"]
        return _PRUNING_MIN_KEYPOINTS.get(device.type, -1)

    def kernels(self, device: torch.device) -> MatcherKernels:
        """What runs the inference steps on ``device``: :attr:`runtime` when set, on the CPU, with no
        gradient recorded; else this matcher in PyTorch."""
        if self.runtime is not None and device.type == "cpu" and not torch.is_grad_enabled():
            return self.runtime
        return TorchKernels(self)

    def _forward_eval(self, k0, k1, desc0, desc1, mask0, mask1) -> MatcherOutput:
        b, n, m = k0.shape[0], k0.shape[1], k1.shape[1]
        device = k0.device
        prune = self.width_confidence > 0
        kernels = self.kernels(device)
        # Pruning, and a runtime's graphs (which take no padding), see a single pair's real points only.
        compact = prune or not isinstance(kernels, TorchKernels)
        if compact:
            assert b == 1
            keep0, keep1 = torch.nonzero(mask0[0]).squeeze(-1), torch.nonzero(mask1[0]).squeeze(-1)
            if keep0.numel() == 0 or keep1.numel() == 0:
                return self._empty(desc0, desc1, mask0, mask1)
            ind0, ind1 = keep0, keep1
            k0, desc0 = k0[:, ind0], desc0[:, ind0]
            k1, desc1 = k1[:, ind1], desc1[:, ind1]
            vm0 = torch.ones((1, ind0.numel()), dtype=torch.bool, device=device)
            vm1 = torch.ones((1, ind1.numel()), dtype=torch.bool, device=device)
        else:
            vm0, vm1 = mask0, mask1
        desc0, desc1, enc0, enc1 = kernels.encode(k0, k1, desc0, desc1)
        padded = not (compact or (bool(vm0.all()) and bool(vm1.all())))
        fm0, fm1 = (vm0, vm1) if padded else (None, None)
        c0s, c1s = [], []
        min_prune = self._min_prune(device)
        i = 0
        for i in range(self.n_layers):
            desc0, desc1, heads = kernels.layer(i, desc0, desc1, enc0, enc1, fm0, fm1)
            if heads is None:  # the last layer
                break
            t0 = t1 = None
            # As LightGlue: confidences only with early stopping; without it pruning uses matchability alone.
            if self.depth_confidence > 0:
                c0s.append(heads.logits0)
                c1s.append(heads.logits1)
                t0, t1 = torch.sigmoid(heads.logits0), torch.sigmoid(heads.logits1)
            if self.depth_confidence > 0 and self._should_stop(t0, t1, vm0, vm1, i):
                break
            if prune:
                if desc0.shape[1] > min_prune:
                    keep = self._keep(t0, heads.matchability0, i)[0]
                    ind0, desc0, enc0 = ind0[keep], desc0[:, keep], enc0[..., keep, :]
                if desc1.shape[1] > min_prune:
                    keep = self._keep(t1, heads.matchability1, i)[0]
                    ind1, desc1, enc1 = ind1[keep], desc1[:, keep], enc1[..., keep, :]
                vm0 = torch.ones((1, desc0.shape[1]), dtype=torch.bool, device=device)
                vm1 = torch.ones((1, desc1.shape[1]), dtype=torch.bool, device=device)
        stop = i + 1
        if compact and (desc0.shape[1] == 0 or desc1.shape[1] == 0):
            out = self._empty(desc0.new_zeros((1, n, 1)), desc1.new_zeros((1, m, 1)), mask0, mask1)
            out.stop_layer = stop
            return out
        la = kernels.assignment(i, desc0, desc1, fm0, fm1)
        if compact:
            la = self._scatter_assignment(la, ind0, ind1, n, m)
        return self._output(
            la,
            mask0,
            mask1,
            # With pruning, each layer's confidences cover a different subset of points: not reported.
            confidence_logits0=[] if prune else c0s,
            confidence_logits1=[] if prune else c1s,
            stop_layer=stop,
        )

    def _should_stop(self, t0, t1, vm0, vm1, i: int) -> bool:
        th = self.confidence_thresholds[i]
        unconfident = ((t0 < th) & vm0).sum(-1) + ((t1 < th) & vm1).sum(-1)
        num = (vm0.sum(-1) + vm1.sum(-1)).clamp(min=1)
        ratio = 1.0 - unconfident.float() / num.float()
        return bool((ratio > self.depth_confidence).all())

    def _keep(self, conf, matchability, i: int) -> torch.Tensor:
        keep = matchability > (1 - self.width_confidence)
        if conf is not None:
            keep = keep | (conf <= self.confidence_thresholds[i])  # unconfident points are never pruned
        return keep

    @staticmethod
    def _scatter_assignment(la, ind0, ind1, n, m):
        """Put a pruned (1,n'+1,m'+1) assignment back at full size; pruned points go to the dustbin."""
        neg = torch.finfo(la.dtype).min / 4
        full = la.new_full((1, n + 1, m + 1), neg)
        full[:, n, m] = 0.0
        full[:, :n, m] = 0.0
        full[:, n, :m] = 0.0
        r = torch.cat([ind0, ind0.new_tensor([n])])
        c = torch.cat([ind1, ind1.new_tensor([m])])
        full[:, r[:, None], c[None, :]] = la
        return full

    @staticmethod
    def _stack(outs: list[MatcherOutput]) -> MatcherOutput:
        cat = lambda name: torch.cat([getattr(o, name) for o in outs])
        return MatcherOutput(
            log_assignment=cat("log_assignment"),
            matches0=cat("matches0"),
            matches1=cat("matches1"),
            scores0=cat("scores0"),
            scores1=cat("scores1"),
            mask0=cat("mask0"),
            mask1=cat("mask1"),
            stop_layer=max(o.stop_layer for o in outs),
            match_threshold=outs[0].match_threshold,
        )
