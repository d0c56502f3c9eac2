"""``CoffeeModule``: detector + sparse descriptor + matcher, trained from one matching loss.

The paper's "Training" section: the matcher's log-score matrix ``S`` and the ground-truth correspondences
``G`` (keypoints of view 0 reprojected into view 1 with depth and ``T_0to1``, under one pixel) give the loss,
and its gradient flows through the matcher into the sparse descriptor. The authors' code adds one random
scale, shift and rotation of the keypoint positions fed to the matcher, shared by both frames, and skips
pairs with 64 ground-truth matches or fewer; both are knobs here.

The network is a ``coffee.model.CoffeeModel`` (``self.model``), built from plain dicts of keyword arguments
(``detector``, ``descriptor``, ``matcher``, plus the ``match_rule`` and ``working_scale`` it ships with),
saved as hyper-parameters, so that ``CoffeeModule.load_from_checkpoint(path)`` rebuilds the whole model
without Hydra and a notebook can construct the module directly. Training and validation call the model's
``extract`` / ``match`` / ``select_matches``, as inference does.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import nn
from torchmetrics import CatMetric, MeanMetric, SumMetric

from coffee.checks import check_shape
from coffee.feature import ShadowKeypointDetector, SparseResNetDescriptor
from coffee.geometry.working_frame import WorkingFrameSampler, WorkingScale, WorkingScaleMeter
from coffee.lit.detection_cache import DetectionCache
from coffee.lit.targets import TargetSpec, call_target, layer_kwargs, target_spec
from coffee.matching import build_matching_loss, ground_truth_matches, metrics
from coffee.matching.glue import CoffeeGlue
from coffee.matching.ground_truth import GroundTruth
from coffee.model import CoffeeFeatures, CoffeeModel, MatchRule, ModelLayers, to_plain

__all__ = [
    "CoffeeModule",
    "PairOutput",
    "augment_keypoints",
    "candidate_matches",
    "concatenated",
]

# The paper's optimiser and schedule ("Training"): Adam at 1e-5, the learning rate decayed by 0.95 per epoch.
PAPER_OPTIMIZER: TargetSpec = {
    "_target_": "torch.optim.Adam",
    "_partial_": True,
    "lr": 1e-5,
    "weight_decay": 0.0,
}
PAPER_SCHEDULER: TargetSpec = {
    "_target_": "torch.optim.lr_scheduler.ExponentialLR",
    "_partial_": True,
    "gamma": 0.95,
}


# --------------------------------------------------------------------------------------------------------
# Functional pieces (no state): augmentation and the validation metrics


def augment_keypoints(
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    image_size: tuple[int, int],
    scale: tuple[float, float] = (0.8, 1.25),
    shift: float = 0.1,
    rotation: float = math.pi,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Move the keypoints of both frames by one random similarity per sample (the authors' augmentation).

    Each sample ``b`` draws a scale ``s`` (log-uniform in ``scale``), a rotation ``a`` (uniform in
    ``[-rotation, rotation]``) about the image centre ``c`` and a shift ``u`` (uniform, up to ``shift``
    times the image size), and maps ``x -> s R(a) (x - c) + c + u`` in both frames, so that the matcher
    cannot learn absolute positions while the relative geometry of the pair stays intact.

    Args:
        kpts0: (B,N,2) xy pixels of view 0.
        kpts1: (B,M,2) xy pixels of view 1.
        image_size: (H, W) of the images.
        scale: (min, max) scale factors, ``min > 0``.
        shift: the largest shift as a fraction of the image size.
        rotation: the largest rotation in radians.
        generator: optional random generator.

    Returns:
        The moved (B,N,2) and (B,M,2) keypoints.
    """
    check_shape(kpts0, ["B", "N", "2"], "kpts0")
    check_shape(kpts1, ["B", "M", "2"], "kpts1")
    if kpts0.shape[0] != kpts1.shape[0]:
        raise ValueError(f"kpts0 and kpts1 batch sizes differ: {kpts0.shape[0]} vs {kpts1.shape[0]}")
    lo, hi = float(scale[0]), float(scale[1])
    if not 0 < lo <= hi:
        raise ValueError(f"scale must satisfy 0 < min <= max, got {scale}")
    batch, device, dtype = kpts0.shape[0], kpts0.device, kpts0.dtype
    rand = torch.rand(batch, 4, generator=generator).to(device=device, dtype=dtype)
    s = torch.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * rand[:, 0])
    a = (2 * rand[:, 1] - 1) * rotation
    height, width = image_size
    size = torch.tensor([width, height], device=device, dtype=dtype)
    u = (2 * rand[:, 2:] - 1) * shift * size
    c = (size - 1) / 2
    cos, sin = torch.cos(a), torch.sin(a)
    A = s[:, None, None] * torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)

    def move(k: torch.Tensor) -> torch.Tensor:
        return (k - c) @ A.transpose(-1, -2) + c + u[:, None]

    return move(kpts0), move(kpts1)


def candidate_matches(
    log_assignment: torch.Tensor, mask0: torch.Tensor | None = None, mask1: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every keypoint of view 0 proposes its best partner in view 1, for the K-best precision.

    The row-wise maximum of ``S`` without the dustbins, scored by its probability: the paper's
    "K-best selection" criterion, which (unlike the matcher's threshold) always yields a proposal per
    keypoint, so that precision at K is defined from the first epoch on.

    Args:
        log_assignment: (B,N+1,M+1) log-scores with dustbins.
        mask0, mask1: optional (B,N), (B,M) bool, False for padding.

    Returns:
        (B,N) index into view 1 (-1 for padding) and (B,N) scores in [0, 1] (0 for padding).
    """
    scores = log_assignment[:, :-1, :-1]
    if mask1 is not None:
        scores = scores.masked_fill(~mask1[:, None, :], float("-inf"))
    best, j = scores.max(-1)
    valid = torch.isfinite(best)
    if mask0 is not None:
        valid = valid & mask0
    return torch.where(valid, j, torch.full_like(j, -1)), torch.where(
        valid, best.exp(), torch.zeros_like(best)
    )


def concatenated(metric: CatMetric) -> torch.Tensor:
    """A ``CatMetric``'s finite values as one (P,) tensor.

    Its ``compute`` gives a list when nothing (or only NaN, dropped) was added and a 0-d tensor for a
    single value; both are normalised here.
    """
    values = metric.compute() if metric.update_count else []
    if isinstance(values, (list, tuple)):
        values = torch.cat([torch.as_tensor(v).reshape(-1) for v in values]) if values else torch.zeros(0)
    values = values.reshape(-1)
    return values[torch.isfinite(values)]


def _pairs(matches0: torch.Tensor, scores0: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(N,) matches0 and scores of one pair -> (L,2) ``(i, j)`` pairs and (L,) scores, for coffee.eval."""
    i = torch.nonzero(matches0 >= 0).squeeze(-1)
    pairs = torch.stack([i, matches0[i]], -1).cpu().numpy()
    return pairs, scores0[i].detach().double().cpu().numpy()


# --------------------------------------------------------------------------------------------------------
# The Lightning module


@dataclass
class PairOutput:
    """Everything one pass over a batch of pairs produces.

    ``keypoints0`` / ``keypoints1`` are the frames' features (:class:`~coffee.model.CoffeeFeatures`, or the
    detector's output: anything with ``keypoints`` (B,N,2) and ``mask`` (B,N)), ``matches`` the matcher's
    output and ``ground_truth`` the correspondences on the un-augmented keypoints. ``teacher`` is the teacher
    matcher's (B,N+1,M+1) log-assignment on the keypoints the matcher saw (training steps with a teacher).
    """

    keypoints0: Any
    keypoints1: Any
    descriptors0: torch.Tensor
    descriptors1: torch.Tensor
    matches: Any
    ground_truth: Any
    teacher: torch.Tensor | None = None


class CoffeeModule(ModelLayers, L.LightningModule):
    """COFFEE's detector, sparse descriptor and LightGlue matcher, trained jointly on pairs.

    The network is ``self.model``, a :class:`~coffee.model.CoffeeModel`; ``detector``, ``descriptor`` and
    ``matcher`` are its layers.

    Args:
        detector: keyword arguments of ``coffee.feature.ShadowKeypointDetector`` (e.g. ``max_keypoints``),
            or a ``functools.partial`` of that class (a Hydra ``_partial_: true`` target): see
            :func:`coffee.lit.targets.layer_kwargs`. The hyper-parameters keep the keyword arguments.
        descriptor: the same for ``coffee.feature.SparseResNetDescriptor``.
        matcher: the same for ``coffee.matching.CoffeeGlue``; its ``input_dim`` must equal the descriptor's
            ``descriptor_dim``.
        loss: ``"paper"`` (cross-entropy ``-sum(S * G)`` with uniform noise on ``G``) or ``"lightglue"``
            (NLL with dustbins and deep supervision), built by ``coffee.matching.build_matching_loss``.
        loss_kwargs: extra keyword arguments of that loss.
        pose_loss_weight: weight of ``coffee.matching.pose_loss.pose_aware_loss``; 0 turns it off.
        pose_loss_kwargs: extra keyword arguments of the pose-aware loss (e.g. ``top_k``).
        teacher: a weights file or checkpoint, or a shipped name (``"reference"``, ``"fast"``), whose
            matcher teaches this one: in training steps it runs, frozen and at full depth, on the keypoints
            and descriptors this matcher sees, and :func:`coffee.matching.losses.distillation_loss` pulls
            this matcher's assignments towards its own (e.g. a low-rank copy of the shipped matcher learning
            it back). It stays out of the optimiser, ``trainable_modules`` and the exported weights. Its
            input width must be this descriptor's. None: no teacher.
        distill_weight: weight of that loss (> 0 needs a ``teacher``); 0 turns it off.
        optimizer: called with the trainable parameters in ``configure_optimizers``: a ``functools.partial``
            (``partial(torch.optim.AdamW, lr=1e-3)``, what Hydra makes of a ``_partial_: true`` node) or its
            dict ``{"_target_": "torch.optim.AdamW", "lr": 1e-3}``; stored as that dict. The default is the
            paper's Adam at 1e-5.
        scheduler: called with the optimiser, given like ``optimizer``; None keeps the learning rate
            constant. The default is the paper's ``ExponentialLR`` with gamma 0.95 per epoch.
        scheduler_interval: ``"epoch"`` (the paper's) or ``"step"``: how often the scheduler steps. A
            fine-tune of a few epochs decays per step (e.g. ``CosineAnnealingLR`` with ``T_max`` in
            optimiser steps, as ``+experiment=shipped`` does).
        gt_threshold: pixel distance under which a reprojected keypoint matches (the paper: 1 px).
        min_gt_matches: pairs with fewer ground-truth matches get zero weight in the loss (the authors
            skip pairs with 64 or fewer, i.e. 65 here at 1024 px; scale it down with the image size).
        augment: move the matcher's keypoint positions by one random similarity shared by both frames.
        augment_scale: (min, max) scale of that similarity.
        augment_shift: its largest shift, as a fraction of the image size.
        augment_rotation: its largest rotation in radians.
        eval_top_k: the K of the validation's precision at K (the paper reports 100, 200, 500).
        train_detector: let the optimiser move the detector's continuous settings (thresholds,
            smoothing); the paper trains descriptor and matcher only, pose-aware fine-tuning all three.
        train_descriptor: let the optimiser move the descriptor (the paper's); False freezes it, batch
            norm statistics included (it runs as at inference), so that only the matcher learns, e.g. a new
            matcher on a trained descriptor.
        cache_detections: while the detector is frozen, keep each pair's detections and ground truth from
            the first time it is seen (``coffee.lit.detection_cache``): later epochs skip both.
        match_rule: the model's :class:`~coffee.model.MatchRule` (its dict; None: the defaults), which the
            validation's precision, recall, F1 and pixel error use, as inference does.
        working_scale: the working scale the model ships with, to which inference resamples every frame:
            ``"auto"`` measures it on the training frames over the first epoch (``WorkingScaleMeter``, the
            estimator inference applies) and stores it in the hyper-parameters; a dict sets it; None: none.
            Training and validation use their frames as they are, unless ``train_at_working_scale``.
        train_at_working_scale: resample training and validation frames to the working scale too, as
            inference does, so that the layers learn the frames they will see (the shipped model runs 2x
            finer than the training renders). Needs a fixed ``working_scale`` (a dict; with "auto" the first
            forward pass raises, since there is nothing to resample to yet). The ground truth and the
            validation's pixel errors stay in the frames' own pixels.
        train_max_keypoints: the detector's keypoint budget in training steps only (its best keypoints by
            score, cached as such); validation, the exported model and inference keep the detector's own
            ``max_keypoints``. The matcher's cost grows with the keypoints, so a smaller training budget
            buys more steps a minute (``+experiment=reference`` trains at 128, validates at 512). None: the
            detector's own.
    """

    def __init__(
        self,
        detector: Mapping[str, Any] | functools.partial | None = None,
        descriptor: Mapping[str, Any] | functools.partial | None = None,
        matcher: Mapping[str, Any] | functools.partial | None = None,
        loss: str = "paper",
        loss_kwargs: Mapping[str, Any] | None = None,
        pose_loss_weight: float = 0.0,
        pose_loss_kwargs: Mapping[str, Any] | None = None,
        teacher: str | None = None,
        distill_weight: float = 0.0,
        optimizer: Mapping[str, Any] | Callable[..., torch.optim.Optimizer] = PAPER_OPTIMIZER,
        scheduler: Mapping[str, Any] | Callable[..., Any] | None = PAPER_SCHEDULER,
        scheduler_interval: str = "epoch",
        gt_threshold: float = 1.0,
        min_gt_matches: int = 65,
        augment: bool = True,
        augment_scale: tuple[float, float] = (0.8, 1.25),
        augment_shift: float = 0.1,
        augment_rotation: float = math.pi,
        eval_top_k: int = 100,
        train_detector: bool = False,
        train_descriptor: bool = True,
        cache_detections: bool = True,
        match_rule: Mapping[str, Any] | None = None,
        working_scale: Mapping[str, Any] | WorkingScale | str | None = "auto",
        train_at_working_scale: bool = False,
        train_max_keypoints: int | None = None,
    ) -> None:
        super().__init__()
        if scheduler_interval not in ("epoch", "step"):
            raise ValueError(f"scheduler_interval must be 'epoch' or 'step', got {scheduler_interval!r}")
        if pose_loss_weight < 0:
            raise ValueError(f"pose_loss_weight must be >= 0, got {pose_loss_weight}")
        if distill_weight < 0:
            raise ValueError(f"distill_weight must be >= 0, got {distill_weight}")
        if distill_weight > 0 and not teacher:
            raise ValueError(f"distill_weight={distill_weight} needs a teacher, the weights that teach")
        teacher = str(teacher) if teacher else None
        # Plain containers only: hparams must pickle into a checkpoint and reload without Hydra.
        detector = layer_kwargs(detector, ShadowKeypointDetector, "detector")
        descriptor = layer_kwargs(descriptor, SparseResNetDescriptor, "descriptor")
        matcher = layer_kwargs(matcher, CoffeeGlue, "matcher")
        optimizer, scheduler = target_spec(optimizer, "optimizer"), target_spec(scheduler, "scheduler")
        if optimizer is None:
            raise ValueError("optimizer must be given (a `_partial_: true` target such as torch.optim.AdamW)")
        loss_kwargs, pose_loss_kwargs = to_plain(loss_kwargs or {}), to_plain(pose_loss_kwargs or {})
        augment_scale = tuple(float(s) for s in augment_scale)
        rule = MatchRule.from_config(to_plain(match_rule))
        match_rule = rule.config
        if isinstance(working_scale, str) and working_scale != "auto":
            raise ValueError(f"working_scale must be 'auto', a dict or None, got {working_scale!r}")
        auto = working_scale == "auto"
        scale = None if auto else WorkingScale.from_config(working_scale)
        working_scale = "auto" if auto else (None if scale is None else scale.config)
        if train_at_working_scale and working_scale is None:
            raise ValueError("train_at_working_scale needs a working_scale to resample to, got None")
        if train_max_keypoints is not None and (
            isinstance(train_max_keypoints, bool) or int(train_max_keypoints) < 1
        ):
            raise ValueError(
                f"train_max_keypoints must be a positive number or None, got {train_max_keypoints!r}"
            )
        # Every argument, as normalised above.
        self.save_hyperparameters()
        self.model = CoffeeModel(detector, descriptor, matcher, rule, scale)
        self._working_meter = WorkingScaleMeter() if auto else None
        self.detector.freeze(not train_detector)
        self.descriptor.requires_grad_(train_descriptor)
        if not train_descriptor:
            # Now, not only in train(): Lightning (2.2 on) no longer calls train() when a fit starts, so a
            # frozen descriptor left in the mode it was built in would move its batch-norm statistics.
            self.descriptor.eval()
        self._detection_cache = DetectionCache()
        self.matching_loss = build_matching_loss(loss, **loss_kwargs)
        self.matcher.layer_outputs = bool(self.matching_loss.reads_layers)
        if not self.matcher.layer_outputs:
            # Heads the loss never reaches (the other layers' assignments, the token confidences): frozen,
            # so that DDP finds no parameter without a gradient and the optimiser skips them, as before.
            for head in [*self.matcher.log_assignment[:-1], *self.matcher.token_confidence]:
                head.requires_grad_(False)
        # Not under self.model: the exported weights (the model.* entries) are the student's alone.
        self.teacher = None if teacher is None else self._load_teacher(teacher)
        self._pose_loss = None
        if pose_loss_weight > 0:
            from coffee.matching.pose_loss import pose_aware_loss

            self._pose_loss = pose_aware_loss

        # Validation, micro-averaged over the epoch and synchronised across processes under DDP.
        self.val_loss = MeanMetric()
        self.val_tp, self.val_pred, self.val_gt = SumMetric(), SumMetric(), SumMetric()
        self.val_k_hit, self.val_k_sel = SumMetric(), SumMetric()
        self.val_pixel_error = CatMetric(nan_strategy="ignore")

    def _load_teacher(self, path: str) -> CoffeeGlue:
        """The matcher of the weights ``path`` (a file or a shipped name), frozen, at full depth and width."""
        from coffee.weights import load_weights, weights_path

        teacher = load_weights(weights_path(path)).matcher
        if teacher.input_dim != self.matcher.input_dim:
            raise ValueError(
                f"the teacher {path} takes {teacher.input_dim}-d descriptors, this descriptor gives "
                f"{self.matcher.input_dim}"
            )
        teacher.depth_confidence, teacher.width_confidence = -1.0, -1.0
        teacher.layer_outputs = False  # only its final assignment is read
        return teacher.requires_grad_(False).eval()

    # ---- the working scale, measured on the training frames ---------------------------------------------

    def calibrate_working_scale(self) -> WorkingScale | None:
        """Fix the working scale measured so far (``working_scale="auto"``) into the model and hparams.

        Called at the end of the first training epoch and of fitting; a no-op once fixed or before any
        training frame was seen. Returns the model's working scale.
        """
        if self._working_meter is not None and len(self._working_meter):
            scale = self._working_meter.working_scale()
            self.model.working = WorkingFrameSampler(scale)
            self.hparams["working_scale"] = scale.config
            self._working_meter = None
        return None if self.model.working is None else self.model.working.scale

    def on_fit_start(self) -> None:
        # The cache is keyed by split and pair index: a fit with other data must not read another's pairs.
        self._detection_cache.clear()
        # A validation before the fit (validate_first) reset these in inference mode, whose tensors the
        # fit's validation could not update in place: fresh ones, made here, outside it.
        self._reset_validation_metrics()

    def on_train_epoch_end(self) -> None:
        self.calibrate_working_scale()

    def on_fit_end(self) -> None:
        self.calibrate_working_scale()

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # A checkpoint within the first epoch carries the scale measured so far (and keeps measuring).
        meter = self._working_meter
        if meter is not None and len(meter) and "hyper_parameters" in checkpoint:
            checkpoint["hyper_parameters"]["working_scale"] = meter.working_scale().config

    # ---- the forward pass shared by training and validation ------------------------------------------

    def forward_pair(
        self, batch: Mapping[str, torch.Tensor], augment: bool = False, split: str | None = None
    ) -> PairOutput:
        """Detect, describe, match and compute the ground truth on a batch of pairs.

        Args:
            batch: a collated pair dict (``image0, image1, depth0, depth1 (B,1,H,W)``, ``K0, K1 (B,3,3)``,
                ``T_0to1 (B,4,4)``, ``sun0, sun1 (B,3)``, and ``index (B,)`` for the cache).
            augment: apply the shared random similarity to the keypoints the matcher sees.
            split: the split the batch comes from (``"train"``, ``"val"``): with ``cache_detections`` and a
                frozen detector, its detections and ground truth are taken from (or put into) the
                :class:`~coffee.lit.detection_cache.DetectionCache` under this name. None: no cache.

        Returns:
            A ``PairOutput``; the ground truth is computed on the un-augmented keypoints.
        """
        for key in ("image0", "image1", "depth0", "depth1"):
            check_shape(batch[key], ["B", "1", "H", "W"], key)
        cached = None
        use_cache = split is not None and self.detection_cache is not None and "index" in batch
        if use_cache:
            indices = [int(i) for i in torch.as_tensor(batch["index"]).reshape(-1)]
            cached = self.detection_cache.lookup(split, indices)
        det0 = det1 = sup0 = sup1 = gt = None
        if cached is not None:
            det0, det1, gt = cached.detections0, cached.detections1, cached.ground_truth
            sup0, sup1 = cached.support0, cached.support1
        # Training frames are the training distribution as they are, or resampled as inference does.
        resample = bool(self.hparams.train_at_working_scale)
        if resample and self.model.working is None:
            # "auto" is measured on the frames as they come; it cannot also be what they are resampled to.
            raise ValueError(
                "train_at_working_scale needs a fixed working_scale (a dict, or weights that carry one, "
                "given by ckpt=...): this model's is still to be measured ('auto')"
            )
        with self._keypoint_budget(split):
            f0, f1 = (
                self.model.extract(
                    batch[f"image{i}"], batch[f"K{i}"], batch[f"sun{i}"],
                    working_scale=resample, detections=d, support=sup,
                )
                for i, d, sup in ((0, det0, sup0), (1, det1, sup1))
            )  # fmt: skip
        m0, m1 = f0, f1
        if augment:
            # (H, W) of the frames the matcher sees (the working frames when resampled).
            size0, size1 = (tuple(int(v) for v in f.image_size[0].flip(0)) for f in (f0, f1))
            if size0 != size1:
                raise ValueError(f"augmentation needs equal image sizes, got {size0} and {size1}")
            h = self.hparams
            pts0, pts1 = augment_keypoints(
                f0.keypoints, f1.keypoints, size0, h.augment_scale, h.augment_shift, h.augment_rotation
            )
            m0, m1 = f0.with_keypoints(pts0), f1.with_keypoints(pts1)
        out = self.model.match(m0, m1)
        teacher = None
        if self.teacher is not None and self.training and self.hparams.distill_weight > 0:
            with torch.no_grad():
                d0, d1 = m0.descriptors.detach(), m1.descriptors.detach()
                teacher = self.teacher(
                    m0.keypoints, m1.keypoints, d0, d1, m0.image_size, m1.image_size, m0.mask, m1.mask
                ).log_assignment
        if gt is None:
            gt = self.ground_truth(f0, f1, batch)
            if use_cache:
                self.detection_cache.store(
                    split, indices, f0.detections, f1.detections, gt, f0.support, f1.support
                )
        return PairOutput(f0, f1, f0.descriptors, f1.descriptors, out, gt, teacher)

    def ground_truth(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, batch: Mapping[str, torch.Tensor]
    ) -> GroundTruth:
        """The correspondences between two frames' keypoints (``gt_threshold`` pixels), without gradient."""
        with torch.no_grad():
            return ground_truth_matches(
                f0.image_keypoints,
                f1.image_keypoints,
                batch["depth0"],
                batch["depth1"],
                batch["K0"],
                batch["K1"],
                batch["T_0to1"],
                mask0=f0.mask,
                mask1=f1.mask,
                threshold=self.hparams.gt_threshold,
            )

    @property
    def detection_cache(self) -> DetectionCache | None:
        """The frozen detector's per-pair cache (None when ``cache_detections`` is off or it is trained)."""
        if not self.hparams.cache_detections or self.hparams.train_detector:
            return None
        return self._detection_cache

    def compute_loss(
        self, pair: PairOutput, batch: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The training objective: matching loss over pairs with enough ground truth, plus the pose term.

        Returns:
            The scalar loss (zero, with the graph kept, when no pair qualifies, so that every process of
            a DDP run still takes part in the backward pass) and a dict of logged parts.
        """
        num_gt = (pair.ground_truth.matches0 >= 0).sum(-1)
        weight = (num_gt >= self.hparams.min_gt_matches).to(pair.descriptors0.dtype)
        matching = self.matching_loss(pair.matches, pair.ground_truth)
        per_sample = matching.per_sample
        # Zero weight rather than skipping keeps a NaN of a skipped pair out of the sum as well.
        per_sample = torch.where(weight > 0, per_sample, torch.zeros_like(per_sample))
        loss = (per_sample * weight).sum() / weight.sum().clamp(min=1)
        parts = {"matching": loss.detach(), "pairs_used": weight.mean(), "gt_matches": num_gt.float().mean()}
        for name, term in getattr(matching, "terms", {}).items():
            parts[f"matching_{name}"] = (term.detach() * weight).sum() / weight.sum().clamp(min=1)
        if pair.teacher is not None:
            from coffee.matching.losses import distillation_loss

            # Every pair: the teacher needs no ground truth, so pairs with too little of it teach too.
            distill = distillation_loss(pair.matches, pair.teacher)
            loss = loss + self.hparams.distill_weight * distill.total
            parts["distill"] = distill.total.detach()
            for name, term in distill.terms.items():
                parts[name] = term.float().mean()
        if self._pose_loss is not None:
            # Keypoints in the frames' own pixels, where K0 and K1 hold (resampled for training or not).
            pose = self._pose_loss(
                pair.matches.log_assignment,
                pair.keypoints0.image_keypoints,
                pair.keypoints1.image_keypoints,
                batch["K0"],
                batch["K1"],
                batch["T_0to1"],
                mask0=pair.keypoints0.mask,
                mask1=pair.keypoints1.mask,
                **self.hparams.pose_loss_kwargs,
            )
            loss = loss + self.hparams.pose_loss_weight * pose.total
            parts["pose"] = pose.total.detach()
            for name, term in getattr(pose, "terms", {}).items():
                parts[f"pose_{name}"] = term.detach().float().mean()
        return loss, parts

    # ---- Lightning hooks -------------------------------------------------------------------------------

    def training_step(self, batch: Mapping[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        if self._working_meter is not None:
            self._working_meter.update(batch["image0"])
            self._working_meter.update(batch["image1"])
        pair = self.forward_pair(batch, augment=self.hparams.augment, split="train")
        loss, parts = self.compute_loss(pair, batch)
        batch_size = batch["image0"].shape[0]
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=batch_size)
        for name, value in parts.items():
            self.log(f"train/{name}", value, batch_size=batch_size)
        return loss

    @contextmanager
    def _keypoint_budget(self, split: str | None) -> Iterator[None]:
        """The detector at ``train_max_keypoints`` while a training batch is detected, else as it is."""
        budget = self.hparams.train_max_keypoints
        if split != "train" or budget is None:
            yield
            return
        saved, self.detector.max_keypoints = self.detector.max_keypoints, int(budget)
        try:
            yield
        finally:
            self.detector.max_keypoints = saved

    @contextmanager
    def full_depth_matcher(self) -> Iterator[None]:
        """Run the matcher without adaptive depth and width, so validation scores the whole network."""
        saved = self.matcher.depth_confidence, self.matcher.width_confidence
        self.matcher.depth_confidence, self.matcher.width_confidence = -1.0, -1.0
        try:
            yield
        finally:
            self.matcher.depth_confidence, self.matcher.width_confidence = saved

    def validation_step(self, batch: Mapping[str, torch.Tensor], batch_idx: int) -> None:
        with self.full_depth_matcher():
            pair = self.forward_pair(batch, augment=False, split="val")
        loss, _ = self.compute_loss(pair, batch)
        gt, out = pair.ground_truth, pair.matches
        f0, f1 = pair.keypoints0, pair.keypoints1
        self.val_loss.update(loss.detach(), weight=batch["image0"].shape[0])
        # P, R, F1 and pixel error of the matches the model ships (its rule, as inference selects them);
        # P@K of every keypoint's row-wise best candidate (the paper's K-best criterion), defined from the
        # first epoch on. coffee.matching.metrics is the one home of these numbers; the sums are pooled over
        # the epoch (and over processes under DDP) before dividing.
        selected = self.model.select_matches(out, f0, f1)
        best0, best_scores0 = candidate_matches(out.log_assignment.detach(), f0.mask, f1.mask)
        k = self.hparams.eval_top_k
        tp = pred = pos = k_hit = k_sel = 0
        errors = []
        for b, (pairs, _) in enumerate(selected):
            G = gt.assignment[b].cpu().numpy()
            tp += int(metrics.match_correctness(G, pairs).sum())
            pred, pos = pred + len(pairs), pos + int(G.sum())
            cand, cand_scores = _pairs(best0[b], best_scores0[b])
            hits, n = metrics.top_k_hits(metrics.match_correctness(G, cand), cand_scores, k)
            k_hit, k_sel = k_hit + hits, k_sel + n
            e = metrics.pixel_errors(
                f0.image_keypoints[b].detach(),
                f1.image_keypoints[b].detach(),
                pairs,
                batch["depth0"][b],
                batch["K0"][b],
                batch["K1"][b],
                batch["T_0to1"][b],
            )
            errors.append(e[np.isfinite(e)])
        for metric, value in ((self.val_tp, tp), (self.val_pred, pred), (self.val_gt, pos)):
            metric.update(torch.tensor(float(value)))
        self.val_k_hit.update(torch.tensor(float(k_hit)))
        self.val_k_sel.update(torch.tensor(float(k_sel)))
        e = torch.from_numpy(np.concatenate(errors)).float() if errors else torch.zeros(0)
        # CatMetric needs a value on every process; NaN marks "no match here" and is dropped at the end.
        self.val_pixel_error.update(e if e.numel() else torch.full((1,), float("nan")))

    def on_validation_epoch_end(self) -> None:
        # The epoch's counts (summed over processes) -> the ratios, formed where coffee.evaluate forms them.
        precision, recall, f1 = metrics.precision_recall_f1_from_counts(
            self.val_tp.compute(), self.val_pred.compute(), self.val_gt.compute()
        )
        p_at_k = metrics.precision_at_k_from_counts(self.val_k_hit.compute(), self.val_k_sel.compute())
        errors = concatenated(self.val_pixel_error)
        k = self.hparams.eval_top_k
        self.log_dict(
            {
                "val/loss": self.val_loss.compute(),
                "val/precision": precision,
                "val/recall": recall,
                f"val/precision@{k}": p_at_k,
                "val/pixel_error": errors.median() if errors.numel() else torch.tensor(float("nan")),
            },
            prog_bar=False,
            sync_dist=True,
        )
        # torchmetrics already summed over processes, so every rank holds the same values: sync_dist
        # averages equal numbers (no change), and stops Lightning warning that they were not synchronised.
        self.log("val/f1", f1, prog_bar=True, sync_dist=True)
        self._reset_validation_metrics()

    def _reset_validation_metrics(self) -> None:
        sums = (self.val_tp, self.val_pred, self.val_gt, self.val_k_hit, self.val_k_sel)
        for metric in (self.val_loss, *sums, self.val_pixel_error):
            metric.reset()

    def train(self, mode: bool = True) -> CoffeeModule:
        super().train(mode)
        if not self.hparams.train_descriptor:
            self.descriptor.eval()  # frozen: its batch norms keep their running statistics
        if self.teacher is not None:
            self.teacher.eval()  # it always runs as at inference
        return self

    def configure_optimizers(self) -> dict[str, Any]:
        h = self.hparams
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = call_target(h.optimizer, params)
        if h.scheduler is None:
            return {"optimizer": optimizer}
        scheduler = call_target(h.scheduler, optimizer)
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": h.scheduler_interval},
        }

    def trainable_modules(self) -> dict[str, nn.Module]:
        """The three stages by name (for counting parameters or freezing one)."""
        return {"detector": self.detector, "descriptor": self.descriptor, "matcher": self.matcher}
