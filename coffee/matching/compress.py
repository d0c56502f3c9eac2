"""Low-rank compression of a trained matcher, fitted to the subspaces its linear maps' outputs use.

On asteroid frames the outputs of the matcher's linear maps lie in small subspaces (99 % of their variance
in a few dozen of 256 dimensions), while the weights themselves are not low-rank. So each map ``y = W x + b``
is replaced by its projection onto the top-``r`` principal directions ``U_r`` of its outputs on a few
calibration pairs, the mean ``mu`` kept:

    y ~ mu + U_r U_r^T (W x + b - mu) = U_r (A x + a) + mu,   A = U_r^T W,  a = U_r^T (b - mu)

and stored as the two factors ``A`` (r x in) and ``U_r`` (out x r), ``r (in + out)`` multiply-adds a token
instead of ``in out`` (:class:`~coffee.matching.glue.LowRankLinear`). No training: zero-shot.

```python
from coffee.eval.data import load_pairs
from coffee.matching.compress import compress_model
from coffee.weights import load_weights, save_weights

model = load_weights("coffee/weights/coffee-reference.pt")
small = compress_model(model, load_pairs("data/other", "val", 4), rank=64)   # a CoffeeModel
save_weights(small, "coffee-r64.pt")                 # Coffee.from_pretrained("coffee-r64.pt") loads it
```

``python -m coffee.lit.export SRC DST --matcher-rank 64 --calibration ROOT:SPLIT[:N]`` does the same.

Which maps: the input projection and every linear map of the transformer layers except the attention
blocks' output projections, which the inference path (``FusedTransformerLayer``) folds into the next
feed-forward net's first map, so that factoring them would save nothing there. Attention itself, the
assignment heads and the confidence heads are left exact. A map is stored as factors only where that costs
fewer multiply-adds; elsewhere (``r (in + out) >= in out``) it stays one matrix, projected the same way
(``W <- U_r U_r^T W``), and one with ``out <= r`` is left as it is (the projection is the identity).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import torch
from torch import nn

from coffee.checks import as_tensor
from coffee.matching.glue import CoffeeGlue, FusedTransformerLayer, LowRankLinear, normalize_keypoints
from coffee.model import CoffeeModel

__all__ = [
    "LowRankLinear",
    "calibration_inputs",
    "compress_model",
    "fit_low_rank",
    "low_rank_targets",
    "transformer_macs",
]

# The attention blocks' output projections: folded into the feed-forward nets at inference, never factored.
_FOLDED = ("self_attn.out_proj", "cross_attn.to_out")
_INPUT_KEYS = ("kpts0", "kpts1", "desc0", "desc1", "image_size0", "image_size1")


def low_rank_targets(matcher: CoffeeGlue) -> list[str]:
    """Names (in ``matcher``) of the linear maps :func:`fit_low_rank` fits, in the order the matcher runs
    them: the input projection (when the matcher has one) and every layer's maps but the folded ones."""
    names = ["input_proj"] if isinstance(matcher.input_proj, nn.Linear) else []
    factored = [f"{n}." for n, m in matcher.transformers.named_modules() if isinstance(m, LowRankLinear)]
    for name, module in matcher.transformers.named_modules():
        inside = any(name.startswith(f) for f in factored)  # a factor of a map already factored
        if isinstance(module, nn.Linear) and not name.endswith(_FOLDED) and not inside:
            names.append(f"transformers.{name}")
    return names


def calibration_inputs(
    model: CoffeeModel, samples: Iterable[Mapping[str, Any]]
) -> list[dict[str, torch.Tensor]]:
    """The matcher's inputs on pair samples, as ``model.match`` would give them: one dict a pair.

    Args:
        model: the model whose detector and descriptor make the features (and whose matcher is to be fitted).
        samples: pair samples (``image0, image1 (1,H,W) or (H,W)``, ``K0, K1 (3,3)``, ``sun0, sun1 (3,)``),
            e.g. ``coffee.eval.data.load_pairs(root, split, 4)``.

    Returns:
        Dicts of ``kpts0, kpts1 (1,N,2)``, ``desc0, desc1 (1,N,C)``, ``image_size0, image_size1 (1,2)``:
        each frame's valid keypoints only.
    """
    p = next(model.descriptor.parameters())
    out = []
    with torch.inference_mode():
        for s in samples:
            frames = []
            for i in "01":
                img = as_tensor(s[f"image{i}"], p.dtype, p.device)
                img = img.reshape(1, 1, *img.shape[-2:])
                K = as_tensor(s[f"K{i}"], p.dtype, p.device).reshape(1, 3, 3)
                sun = as_tensor(s[f"sun{i}"], p.dtype, p.device).reshape(1, 3)
                f = model.extract(img, K, sun)
                keep = f.mask[0]
                frames.append((f.keypoints[:, keep], f.descriptors[:, keep], f.image_size))
            (k0, d0, s0), (k1, d1, s1) = frames
            out.append(dict(zip(_INPUT_KEYS, (k0, k1, d0, d1, s0, s1))))
    return out


class _Moments:
    """A map's output mean and scatter about it, in float64, merged batch by batch (Chan et al.): summed
    outer products minus the mean's would cancel away the small directions' variance."""

    def __init__(self) -> None:
        self.n, self.mean, self.scatter = 0, None, None

    def __call__(self, module: nn.Module, args: tuple, output: torch.Tensor) -> None:
        y = output.detach().reshape(-1, output.shape[-1]).double()
        n_b, mean_b = y.shape[0], y.mean(0)
        scatter_b = (y - mean_b).T @ (y - mean_b)
        if self.mean is None:
            self.n, self.mean, self.scatter = n_b, mean_b, scatter_b
            return
        n = self.n + n_b
        delta = mean_b - self.mean
        self.scatter = self.scatter + scatter_b + torch.outer(delta, delta) * (self.n * n_b / n)
        self.mean = self.mean + delta * (n_b / n)
        self.n = n

    def principal(self, rank: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean (out,) and the top-``rank`` principal directions (out, rank), largest first."""
        cov = self.scatter / self.n
        _, vectors = torch.linalg.eigh(0.5 * (cov + cov.T))
        return self.mean, vectors[:, -rank:].flip(-1)


def _check_rank(rank: Any) -> int:
    if isinstance(rank, bool) or not isinstance(rank, int) or rank < 1:
        raise ValueError(f"rank must be a whole number >= 1, got {rank!r}")
    return rank


def fit_low_rank(
    matcher: CoffeeGlue,
    calibration: Sequence[Mapping[str, torch.Tensor]],
    rank: int,
) -> CoffeeGlue:
    """A copy of ``matcher`` with each linear map of :func:`low_rank_targets` projected onto the top-``rank``
    principal directions of its outputs on the calibration pairs (the module docstring has the formula).

    The statistics are those of the matcher as it is, with every layer and every keypoint (no early stop
    or pruning), through kornia's layers: every map is fitted on the original's activations, in one pass.
    Maps stored as factors are named with their ranks in the copy's ``low_rank`` (its config: a weights
    file of it rebuilds it).

    Args:
        matcher: the trained matcher (not changed).
        calibration: the matcher's inputs on a few pairs, dicts of ``kpts0, kpts1 (B,N,2)``,
            ``desc0, desc1 (B,N,C)``, ``image_size0, image_size1 (B,2) or (2,)`` and optionally
            ``mask0, mask1 (B,N)`` (:func:`calibration_inputs` makes them); padded points are left out.
        rank: the rank of every map's projection (>= 1); a map with at most ``rank`` outputs is kept.

    Returns:
        The compressed matcher, on the same device and dtype, in the original's mode.

    Raises:
        ValueError: a rank that is not a whole number >= 1, no calibration pair, or a pair with no keypoint.
    """
    rank = _check_rank(rank)
    if len(calibration) == 0:
        raise ValueError("fit_low_rank needs at least one calibration pair")
    names = low_rank_targets(matcher)
    moments = _moments(matcher, calibration, names)
    out = copy.deepcopy(matcher)
    out._fused = []
    ranks = dict(out.low_rank)
    with torch.no_grad():
        for name in names:
            new = _projected(matcher.get_submodule(name), moments[name], rank)
            if new is None:
                continue
            parent, _, leaf = name.rpartition(".")
            setattr(out.get_submodule(parent), leaf, new)
            if isinstance(new, LowRankLinear):
                ranks[name] = rank
            else:
                ranks.pop(name, None)
    out.low_rank = ranks
    return out.train(matcher.training)


def _moments(matcher: CoffeeGlue, calibration, names: list[str]) -> dict[str, _Moments]:
    """The output moments of the maps ``names`` of ``matcher`` over the calibration pairs."""
    moments = {name: _Moments() for name in names}
    hooks = [matcher.get_submodule(n).register_forward_hook(moments[n]) for n in names]
    try:
        with torch.no_grad():
            for item in calibration:
                _run_all_layers(matcher, item)
    finally:
        for h in hooks:
            h.remove()
    return moments


def _projected(linear: nn.Linear, moments: _Moments, rank: int) -> nn.Module | None:
    """``linear`` projected onto its outputs' top-``rank`` principal directions: two factors where they cost
    fewer multiply-adds, one matrix elsewhere; None where the projection is the identity."""
    n_in, n_out = linear.in_features, linear.out_features
    if n_out <= rank:
        return None
    weight, bias = linear.weight.double(), linear.bias.double()
    mean, u = moments.principal(rank)
    down_w, down_b = u.T @ weight, u.T @ (bias - mean)
    like = {"device": linear.weight.device, "dtype": linear.weight.dtype}
    if rank * (n_in + n_out) < n_in * n_out:
        new = LowRankLinear(n_in, n_out, rank, **like)
        new.down.weight.copy_(down_w)
        new.down.bias.copy_(down_b)
        new.up.weight.copy_(u)
        new.up.bias.copy_(mean)
        return new
    new = nn.Linear(n_in, n_out, **like)
    new.weight.copy_(u @ down_w)
    new.bias.copy_(u @ down_b + mean)
    return new


def _run_all_layers(matcher: CoffeeGlue, item: Mapping[str, torch.Tensor]) -> None:
    """The matcher's input projection and every transformer layer on one calibration batch (no heads)."""
    missing = [k for k in _INPUT_KEYS if k not in item]
    if missing:
        raise ValueError(f"a calibration pair needs {list(_INPUT_KEYS)}; missing {missing}")
    k0, k1, d0, d1, s0, s1, m0, m1 = matcher._check(
        *(item[k] for k in _INPUT_KEYS), item.get("mask0"), item.get("mask1")
    )
    if not (bool(m0.all()) and bool(m1.all())):
        if k0.shape[0] != 1:
            raise ValueError("a calibration pair with padding (masks) must be a batch of one")
        k0, d0, k1, d1 = k0[:, m0[0]], d0[:, m0[0]], k1[:, m1[0]], d1[:, m1[0]]
    if k0.shape[1] == 0 or k1.shape[1] == 0:
        raise ValueError("a calibration pair has no keypoint in one of its frames")
    d0, d1, e0, e1 = matcher._encode(
        normalize_keypoints(k0, s0, matcher.keypoint_bound),
        normalize_keypoints(k1, s1, matcher.keypoint_bound),
        d0,
        d1,
    )
    for layer in matcher.transformers:
        d0, d1 = layer(d0, d1, e0, e1)


def compress_model(model: CoffeeModel, samples: Iterable[Mapping[str, Any]], rank: int) -> CoffeeModel:
    """A copy of ``model`` whose matcher is :func:`fit_low_rank` of its own on ``samples``.

    Args:
        model: the trained model (not changed).
        samples: calibration pair samples (:func:`calibration_inputs`); pairs of another set than those
            the compressed model will be judged on.
        rank: as :func:`fit_low_rank`.

    Returns:
        A :class:`CoffeeModel` whose config names the factored maps (``matcher.low_rank``), so that
        ``coffee.weights.save_weights`` / ``load_weights`` (and ``Coffee.from_pretrained``) round-trip it.
    """
    rank = _check_rank(rank)
    training = model.training
    try:
        inputs = calibration_inputs(model.eval(), samples)  # features as at inference
    finally:
        model.train(training)
    matcher = fit_low_rank(model.matcher, inputs, rank)
    config = model.config
    config["matcher"] = {**config["matcher"], "low_rank": dict(matcher.low_rank)}
    p = next(model.parameters())
    out = CoffeeModel.from_config(config).to(device=p.device, dtype=p.dtype)
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("matcher.")}
    state.update({f"matcher.{k}": v for k, v in matcher.state_dict().items()})
    out.load_state_dict(state)
    return out.train(training)


def transformer_macs(matcher: CoffeeGlue) -> int:
    """Multiply-adds a token costs in the linear maps of one pass through all of ``matcher``'s transformer
    layers, as its inference path runs them (``FusedTransformerLayer``: output projections folded, factored
    maps as their two products). Attention and the heads are not counted."""
    total = 0
    with torch.no_grad():
        for layer in matcher.transformers:
            for first, _, seconds in FusedTransformerLayer(layer).maps().values():
                total += first[0].numel() + sum(s[0].numel() for s in seconds if s is not None)
    return total
