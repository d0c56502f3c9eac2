"""Matching losses: the paper's cross-entropy with a noisy target, and LightGlue's NLL.

Both take the matcher's output (a :class:`~coffee.matching.MatcherOutput` or a bare (B,N+1,M+1)
log-assignment) and a :class:`~coffee.matching.GroundTruth`, ignore points labelled -2 (unknown or
padding) and return :class:`LossOutput` with one value per pair and their mean.

The paper's loss (``paper_matching_loss``), ``L = -sum_ij S_ij T_ij`` over the full matrix with dustbins:

- ``T = (1 - noise) G + noise U`` on the real block, with ``U_ij = 1 / max(N', M')`` where N', M' count
  the points that are not ignored. Every row and column of ``noise U`` sums to at most ``noise``, so
  the dustbins, filled with what is left (``1 - row sum``, ``1 - column sum``), are never negative and
  every non-ignored row and column of ``T`` holds mass 1 (a distribution, as the double softmax
  models). ``noise_mode="random"`` scales ``U`` by uniform random numbers, as the authors' code does.
- normalisation: ``"none"`` (the default, as the authors: the plain sum per pair, so that the loss
  grows with the number of keypoints; the total is the batch mean), or ``"target"``: divided by the
  target's total mass ``T.sum()`` (between max(N', M') and N' + M'), about a per-point cross-entropy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from coffee.matching.glue import MatcherOutput
from coffee.matching.ground_truth import IGNORE, UNMATCHED, GroundTruth

__all__ = [
    "LightGlueNLLLoss",
    "LossOutput",
    "PaperMatchingLoss",
    "build_matching_loss",
    "confidence_loss",
    "distillation_loss",
    "lightglue_nll_loss",
    "nll_per_layer",
    "paper_matching_loss",
    "paper_target",
]


@dataclass
class LossOutput:
    """A loss: per-pair values, their mean, and named components (each (B,)) for logging."""

    per_sample: torch.Tensor
    total: torch.Tensor
    terms: dict[str, torch.Tensor] = field(default_factory=dict)


def _unpack(output: MatcherOutput | torch.Tensor, mask0, mask1):
    if isinstance(output, MatcherOutput):
        la = output.log_assignment
        mask0 = output.mask0 if mask0 is None else mask0
        mask1 = output.mask1 if mask1 is None else mask1
    elif isinstance(output, torch.Tensor):
        la = output
    else:
        raise TypeError(f"expected a MatcherOutput or a (B,N+1,M+1) tensor, got {type(output).__name__}")
    return la, mask0, mask1


def _layers(
    output: MatcherOutput | list[torch.Tensor] | torch.Tensor, mask0, mask1
) -> tuple[list[torch.Tensor], torch.Tensor | None, torch.Tensor | None]:
    """The per-layer log-assignments to supervise (every layer of a training-mode output, else the one
    given) and the masks (a MatcherOutput's unless given)."""
    if isinstance(output, MatcherOutput):
        layers = output.layer_log_assignments or [output.log_assignment]
        mask0 = output.mask0 if mask0 is None else mask0
        mask1 = output.mask1 if mask1 is None else mask1
    elif isinstance(output, torch.Tensor):
        layers = [output]
    else:
        layers = list(output)
    if not layers:
        raise ValueError("no log-assignment to supervise")
    return layers, mask0, mask1


def _valid(gt: GroundTruth, la: torch.Tensor, mask0, mask1) -> tuple[torch.Tensor, torch.Tensor]:
    b, n1, m1 = la.shape
    if la.dim() != 3 or gt.matches0.shape != (b, n1 - 1) or gt.matches1.shape != (b, m1 - 1):
        raise ValueError(
            f"log_assignment {tuple(la.shape)} does not fit the ground truth: matches0 "
            f"{tuple(gt.matches0.shape)}, matches1 {tuple(gt.matches1.shape)} (expected (B,N+1,M+1))"
        )
    v0 = gt.matches0 != IGNORE
    v1 = gt.matches1 != IGNORE
    if mask0 is not None:
        v0 = v0 & mask0.bool()
    if mask1 is not None:
        v1 = v1 & mask1.bool()
    return v0, v1


def paper_target(
    gt: GroundTruth,
    valid0: torch.Tensor,
    valid1: torch.Tensor,
    noise: float = 0.1,
    noise_mode: str = "uniform",
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """The paper's target T: (1 - noise) G + noise U with dustbins filled with what is left.

    Args:
        gt: ground truth; ``gt.assignment`` is G (B,N,M).
        valid0: (B,N) bool, rows that are not ignored.
        valid1: (B,M) bool, columns that are not ignored.
        noise: weight of the uniform noise, in [0, 1].
        noise_mode: "uniform" (U = 1 / max(N', M')) or "random" (U times uniform [0, 1) numbers).
        generator: random generator for "random".
        dtype: dtype of the target.

    Returns:
        (B,N+1,M+1) target; ignored rows and columns are 0.
    """
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must be in [0, 1], got {noise}")
    if noise_mode not in ("uniform", "random"):
        raise ValueError(f"noise_mode must be 'uniform' or 'random', got {noise_mode!r}")
    b = gt.assignment.shape[0]
    pair = (valid0[:, :, None] & valid1[:, None, :]).to(dtype)
    G = gt.assignment.to(dtype) * pair
    count = torch.maximum(valid0.sum(-1), valid1.sum(-1)).clamp(min=1).to(dtype)
    U = pair / count[:, None, None]
    if noise_mode == "random":
        U = U * torch.rand(U.shape, generator=generator, device=U.device, dtype=dtype)
    core = (1 - noise) * G + noise * U
    row_bin = ((1 - core.sum(2)) * valid0).clamp(min=0)
    col_bin = ((1 - core.sum(1)) * valid1).clamp(min=0)
    top = torch.cat([core, row_bin[:, :, None]], 2)
    bottom = torch.cat([col_bin, col_bin.new_zeros((b, 1))], 1)[:, None]
    return torch.cat([top, bottom], 1)


def paper_matching_loss(
    output: MatcherOutput | torch.Tensor,
    gt: GroundTruth,
    noise: float = 0.1,
    noise_mode: str = "uniform",
    normalize: str = "none",
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> LossOutput:
    """The paper's cross-entropy ``-sum(S * T)`` on the final log-assignment (see the module docstring).

    Args:
        output: matcher output or its (B,N+1,M+1) log-assignment S.
        gt: ground truth for the same keypoints.
        noise: uniform noise on G (the authors: 0.1).
        noise_mode: "uniform" or "random" (see :func:`paper_target`).
        normalize: "none" (the authors' plain sum) or "target" (divided by the target's mass).
        mask0: (B,N) bool padding mask; taken from ``output`` when it is a MatcherOutput.
        mask1: (B,M) bool.
        generator: random generator for ``noise_mode="random"``.

    Returns:
        :class:`LossOutput` with per_sample (B,) and total () = batch mean.
    """
    if normalize not in ("none", "target"):
        raise ValueError(f"normalize must be 'none' or 'target', got {normalize!r}")
    la, mask0, mask1 = _unpack(output, mask0, mask1)
    v0, v1 = _valid(gt, la, mask0, mask1)
    T = paper_target(gt, v0, v1, noise, noise_mode, generator, la.dtype)
    # where(): padded entries of S are large negatives, and 0 * S must not reach the gradient as NaN.
    per = -torch.where(T > 0, la * T, torch.zeros_like(la)).sum((1, 2))
    if normalize == "target":
        per = per / T.sum((1, 2)).clamp(min=1.0)
    return LossOutput(per_sample=per, total=per.mean(), terms={"cross_entropy": per.detach()})


def nll_per_layer(
    log_assignment: torch.Tensor, gt: GroundTruth, valid0: torch.Tensor, valid1: torch.Tensor, balancing=0.5
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """LightGlue's NLL of one log-assignment: balanced mean over positives and dustbin negatives.

    Args:
        log_assignment: (B,N+1,M+1).
        gt: ground truth.
        valid0: (B,N) bool, rows not ignored.
        valid1: (B,M) bool.
        balancing: weight of the positive term (1 - balancing for the negatives).

    Returns:
        (B,) loss, (B,) positive NLL, (B,) negative NLL.
    """
    la = log_assignment
    zero = torch.zeros_like(la[:, :-1, :-1])
    pos = gt.assignment & valid0[:, :, None] & valid1[:, None, :]
    num_pos = pos.sum((1, 2)).clamp(min=1)
    nll_pos = -torch.where(pos, la[:, :-1, :-1], zero).sum((1, 2)) / num_pos
    neg0 = (gt.matches0 == UNMATCHED) & valid0
    neg1 = (gt.matches1 == UNMATCHED) & valid1
    num_neg = (neg0.sum(-1) + neg1.sum(-1)).clamp(min=1)
    s0 = torch.where(neg0, la[:, :-1, -1], torch.zeros_like(la[:, :-1, -1])).sum(-1)
    s1 = torch.where(neg1, la[:, -1, :-1], torch.zeros_like(la[:, -1, :-1])).sum(-1)
    nll_neg = -(s0 + s1) / num_neg
    return balancing * nll_pos + (1 - balancing) * nll_neg, nll_pos, nll_neg


def confidence_loss(
    confidence_logits0: list[torch.Tensor],
    confidence_logits1: list[torch.Tensor],
    layer_log_assignments: list[torch.Tensor],
    valid0: torch.Tensor,
    valid1: torch.Tensor,
) -> torch.Tensor:
    """BCE of each layer's token confidence predicting that its prediction equals the final layer's.

    The prediction of a point is its arg-max over the row (column) of the log-assignment, dustbin
    included. Layer i's logits pair with ``layer_log_assignments[i]``; the last assignment is the
    reference. Means over real points, over the two images and over the layers.

    Returns:
        (B,) loss (zeros when there are no confidence heads).
    """
    final = layer_log_assignments[-1].detach()
    b = final.shape[0]
    if not confidence_logits0:
        return final.new_zeros(b)
    ref0, ref1 = final[:, :-1, :].argmax(-1), final[:, :, :-1].argmax(-2)
    total = final.new_zeros(b)
    for c0, c1, la in zip(confidence_logits0, confidence_logits1, layer_log_assignments):
        la = la.detach()
        same0 = (la[:, :-1, :].argmax(-1) == ref0).to(c0.dtype)
        same1 = (la[:, :, :-1].argmax(-2) == ref1).to(c1.dtype)
        l0 = F.binary_cross_entropy_with_logits(c0, same0, reduction="none")
        l1 = F.binary_cross_entropy_with_logits(c1, same1, reduction="none")
        m0 = (l0 * valid0).sum(-1) / valid0.sum(-1).clamp(min=1)
        m1 = (l1 * valid1).sum(-1) / valid1.sum(-1).clamp(min=1)
        total = total + (m0 + m1) / 2
    return total / len(confidence_logits0)


def lightglue_nll_loss(
    output: MatcherOutput | list[torch.Tensor] | torch.Tensor,
    gt: GroundTruth,
    balancing: float = 0.5,
    gamma: float = 1.0,
    confidence_weight: float = 1.0,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
) -> LossOutput:
    """LightGlue's loss: NLL with dustbins, deep supervision over layers, and the confidence loss.

    Args:
        output: a MatcherOutput from training mode (all layers' assignments and confidence logits), a
            list of per-layer (B,N+1,M+1) log-assignments, or a single one.
        gt: ground truth; -2 points are ignored, -1 points supervise the dustbins.
        balancing: weight of positives versus negatives in each layer's NLL (LightGlue: 0.5).
        gamma: layer i of L is weighted ``gamma ** (L - 1 - i)``, weights normalised to sum to 1
            (1.0: the plain mean over layers, LightGlue's default).
        confidence_weight: weight of the token-confidence loss (0 disables it).
        mask0: (B,N) bool padding mask; taken from ``output`` when it is a MatcherOutput.
        mask1: (B,M) bool.

    Returns:
        :class:`LossOutput`; terms hold "nll" (deep-supervised), "nll_final", "nll_pos", "nll_neg" (final
        layer) and "confidence".
    """
    conf0: list[torch.Tensor] = []
    conf1: list[torch.Tensor] = []
    layers, mask0, mask1 = _layers(output, mask0, mask1)
    if isinstance(output, MatcherOutput):
        conf0, conf1 = output.confidence_logits0, output.confidence_logits1
    v0, v1 = _valid(gt, layers[-1], mask0, mask1)
    n = len(layers)
    weights = torch.tensor([gamma ** (n - 1 - i) for i in range(n)], dtype=layers[-1].dtype)
    weights = weights / weights.sum()
    nll = layers[-1].new_zeros(layers[-1].shape[0])
    for w, la in zip(weights.tolist(), layers):
        nll = nll + w * nll_per_layer(la, gt, v0, v1, balancing)[0]
    final, pos, neg = nll_per_layer(layers[-1], gt, v0, v1, balancing)
    conf = nll.new_zeros(nll.shape)
    if confidence_weight > 0 and conf0 and len(layers) > 1:
        conf = confidence_loss(conf0, conf1, layers, v0, v1)
    per = nll + confidence_weight * conf
    terms = {"nll": nll.detach(), "nll_final": final.detach(), "nll_pos": pos.detach(),
             "nll_neg": neg.detach(), "confidence": conf.detach()}  # fmt: skip
    return LossOutput(per_sample=per, total=per.mean(), terms=terms)


def distillation_loss(
    student: MatcherOutput | list[torch.Tensor] | torch.Tensor,
    teacher: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
    balancing: float = 0.5,
) -> LossOutput:
    """LightGlue's balanced NLL with a teacher's soft assignment in place of the ground truth.

    A matcher taught by another (a compressed copy of it, a shallower one) learns from every point's full
    distribution, the near misses along a shadow edge and the dustbins included, not only from the few
    ground-truth pairs. With ``P = exp(teacher)``, per layer of the student ``S``:
    ``pos = -sum_ij P_ij S_ij / sum_ij P_ij`` over the real block, ``neg`` the same over the two dustbins,
    ``balancing * pos + (1 - balancing) * neg``; the mean over the student's layers (deep supervision, as
    :func:`lightglue_nll_loss` with ``gamma=1``). A one-hot ``P`` gives that loss's NLL exactly.

    Args:
        student: the student's output in training mode (every layer's log-assignment), a list of
            (B,N+1,M+1) log-assignments, or one.
        teacher: (B,N+1,M+1) the teacher's log-assignment on the same keypoints (no gradient reaches it).
        mask0: (B,N) bool, real points; from ``student`` when it is a MatcherOutput, else all.
        mask1: (B,M) bool.
        balancing: weight of the matched block against the dustbins, in [0, 1].

    Returns:
        :class:`LossOutput` with terms "distill_pos" and "distill_neg" (the student's last layer).
    """
    if not 0.0 <= balancing <= 1.0:
        raise ValueError(f"balancing must be in [0, 1], got {balancing}")
    layers, mask0, mask1 = _layers(student, mask0, mask1)
    if teacher.shape != layers[-1].shape:
        raise ValueError(f"teacher {tuple(teacher.shape)} and student {tuple(layers[-1].shape)} differ")
    b, n1, m1 = teacher.shape
    v0 = torch.ones((b, n1 - 1), dtype=torch.bool, device=teacher.device) if mask0 is None else mask0.bool()
    v1 = torch.ones((b, m1 - 1), dtype=torch.bool, device=teacher.device) if mask1 is None else mask1.bool()
    p = teacher.detach().exp()
    pair = (v0[:, :, None] & v1[:, None, :]).to(p.dtype)
    p_pos = p[:, :-1, :-1] * pair
    p_bin0, p_bin1 = p[:, :-1, -1] * v0, p[:, -1, :-1] * v1
    # The teacher's mass plays the ground truth's counts: a certain teacher gives nll_per_layer's means.
    mass_pos = p_pos.sum((1, 2)).clamp(min=1e-6)
    mass_neg = (p_bin0.sum(-1) + p_bin1.sum(-1)).clamp(min=1e-6)
    total = teacher.new_zeros(b)
    for la in layers:
        # where(), not a product: a padded student entry may be -inf, and 0 * -inf is NaN.
        pos = -torch.where(p_pos > 0, p_pos * la[:, :-1, :-1], 0.0).sum((1, 2)) / mass_pos
        s0 = torch.where(p_bin0 > 0, p_bin0 * la[:, :-1, -1], 0.0).sum(-1)
        s1 = torch.where(p_bin1 > 0, p_bin1 * la[:, -1, :-1], 0.0).sum(-1)
        neg = -(s0 + s1) / mass_neg
        total = total + balancing * pos + (1 - balancing) * neg
    per = total / len(layers)
    terms = {"distill_pos": pos.detach(), "distill_neg": neg.detach()}
    return LossOutput(per_sample=per, total=per.mean(), terms=terms)


class PaperMatchingLoss(nn.Module):
    """Module twin of :func:`paper_matching_loss`."""

    reads_layers = False  # the last layer's assignment only: the matcher may skip the others' heads

    def __init__(self, noise: float = 0.1, noise_mode: str = "uniform", normalize: str = "none") -> None:
        super().__init__()
        self.noise, self.noise_mode, self.normalize = noise, noise_mode, normalize

    def forward(self, output: MatcherOutput | torch.Tensor, gt: GroundTruth) -> LossOutput:
        """See :func:`paper_matching_loss`."""
        return paper_matching_loss(output, gt, self.noise, self.noise_mode, self.normalize)


class LightGlueNLLLoss(nn.Module):
    """Module twin of :func:`lightglue_nll_loss`."""

    reads_layers = True  # deep supervision: every layer's assignment and token confidence

    def __init__(self, balancing: float = 0.5, gamma: float = 1.0, confidence_weight: float = 1.0) -> None:
        super().__init__()
        self.balancing, self.gamma, self.confidence_weight = balancing, gamma, confidence_weight

    def forward(
        self, output: MatcherOutput | list[torch.Tensor] | torch.Tensor, gt: GroundTruth
    ) -> LossOutput:
        """See :func:`lightglue_nll_loss`."""
        return lightglue_nll_loss(output, gt, self.balancing, self.gamma, self.confidence_weight)


_LOSSES: dict[str, type[nn.Module]] = {"paper": PaperMatchingLoss, "lightglue": LightGlueNLLLoss}


def build_matching_loss(name: str, **kwargs) -> nn.Module:
    """Build a matching loss by name, for configs: "paper" or "lightglue"; kwargs go to its module.

    The module is called as ``loss(matcher_output, ground_truth) -> LossOutput``.
    """
    if name not in _LOSSES:
        raise ValueError(f"unknown matching loss {name!r}; choose one of {sorted(_LOSSES)}")
    return _LOSSES[name](**kwargs)
