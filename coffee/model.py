"""``CoffeeModel``: the one two-view model, detector + descriptor + matcher + the match rule.

Everything that runs COFFEE (``Coffee.relative_pose``, the LightningModule's training and validation, the
evaluation's COFFEE method, ``python -m coffee.bench pipeline``) calls the same three methods:

```python
model = CoffeeModel.from_config(config)                    # plain dicts, see CoffeeModel.config
f0 = model.extract(image0, K0, sun0)                       # CoffeeFeatures, passed whole
f1 = model.extract(image1, K1, sun1)
out = model.match(f0, f1)                                  # the matcher's MatcherOutput
(pairs, scores), = model.select_matches(out, f0, f1)       # the shipped match rule, per pair
```

``extract`` and ``match`` keep the autograd graph (training uses them); ``coffee.pipeline.Coffee`` wraps them
in ``torch.inference_mode`` for users. Before detection ``extract`` resamples each frame to the model's
working scale (``coffee.geometry.working_frame``); features live in that working frame and
``CoffeeFeatures.image_keypoints`` maps them back to the caller's pixels.

Its weights files (save, load, the shipped ones, digests) live in :mod:`coffee.weights`. Nothing here
imports Lightning.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from coffee.checks import check_shape
from coffee.feature.descriptor import SparseResNetDescriptor
from coffee.feature.shadow import ShadowKeypointDetector, ShadowKeypoints
from coffee.geometry.working_frame import WorkingFrame, WorkingFrameSampler, WorkingScale
from coffee.matching.glue import CoffeeGlue, MatcherOutput
from coffee.timing import Laps

__all__ = [
    "DETECTOR_DEFAULTS",
    "REFERENCE_WORKING_SCALE",
    "CoffeeFeatures",
    "CoffeeModel",
    "MatchRule",
    "ModelLayers",
    "mutual_nearest_neighbours",
    "to_plain",
]


# The reference data's working scale, which the shipped model carries: ``python -m coffee.eval.calibrate
# working-scale data/reference`` on the 64 frames of its validation split (256 px, f = 256 px, the body's
# bounding sphere over 0.55-0.85 of the height). Body extent (the estimator's bounding box of the pixels
# above 0.15 x the robust maximum): median 133 px, 5-95 % 97-176 px; robust maximum: median 0.867, 5-95 %
# 0.68-0.89. So a training frame is resampled by 0.76-1.37, the median one by 1.
REFERENCE_WORKING_SCALE = WorkingScale(extent=133.0, peak=0.867, size=256, fraction=0.15)

# The model's detector detects a frame again at a lower edge threshold when it gives fewer keypoints than
# this (``ShadowKeypointDetector.min_keypoints``): a body with few or soft shadow edges, a high sun, blurred
# optics. A detector config that names them keeps its own.
DETECTOR_DEFAULTS = {"min_keypoints": 150, "fallback_edge_threshold": 0.025}


# --------------------------------------------------------------------------------------------- match rule


def mutual_nearest_neighbours(
    log_assignment: torch.Tensor, mask0: torch.Tensor | None = None, mask1: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of the log-assignment without its dustbins, scored by probability.

    Args:
        log_assignment: (B,N+1,M+1) log-scores, dustbin row and column last.
        mask0: (B,N) bool, False for padding, or None.
        mask1: (B,M) bool, or None.

    Returns:
        (B,N) index into view 1 (-1: no mutual partner, padding, or probability 0) and (B,N) probability.
    """
    check_shape(log_assignment, ["B", "N", "M"], "log_assignment")
    s = log_assignment[:, :-1, :-1]
    b, n, m = s.shape
    if n == 0 or m == 0:
        return s.new_full((b, n), -1, dtype=torch.long), s.new_zeros((b, n))
    if mask0 is not None:
        s = s.masked_fill(~mask0.bool()[:, :, None], float("-inf"))
    if mask1 is not None:
        s = s.masked_fill(~mask1.bool()[:, None, :], float("-inf"))
    best, j = s.max(2)
    i_of_j = s.max(1).indices  # (B,M)
    prob = best.exp()
    mutual = (i_of_j.gather(1, j) == torch.arange(n, device=s.device)) & (prob > 0)
    return torch.where(mutual, j, torch.full_like(j, -1)), torch.where(mutual, prob, torch.zeros_like(prob))


@dataclass(frozen=True)
class MatchRule:
    """Which of the matcher's proposals go to the pose solver: the one rule every caller uses.

    The candidates are the mutual nearest neighbours of the final log-assignment (dustbins left out),
    ranked by probability. The rule keeps the best ``n`` of them with
    ``n = clamp(#{probability >= min_score}, min_matches, max_matches)``: all the confident ones up to
    ``max_matches``, and, when fewer than ``min_matches`` pass the floor, the best ones below it too, so
    that the pose solver gets enough whenever the model has them (its robust estimator sorts them out).

    The dataclass defaults are the 100 best, no floor; a model's own rule lives in its config, chosen for
    it on validation sets only (``python -m coffee.eval.calibrate match-rule`` ranks rules through the real
    pose solver).

    Attributes:
        min_score: probability floor of a confident match.
        max_matches: at most this many matches (the best by probability).
        min_matches: top up to this many with the best mutual matches below the floor.
    """

    min_score: float = 0.0
    max_matches: int = 100
    min_matches: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.min_score <= 1:
            raise ValueError(f"min_score must be in [0, 1], got {self.min_score}")
        for name in ("max_matches", "min_matches"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} must be a whole number of matches, got {value!r}")
        if not 0 <= self.min_matches <= self.max_matches:
            raise ValueError(
                f"need 0 <= min_matches <= max_matches, got {self.min_matches} and {self.max_matches}"
            )

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | MatchRule | None) -> MatchRule:
        """A rule from its dict (None: the defaults)."""
        if isinstance(config, MatchRule):
            return config
        return cls(**dict(config or {}))

    @property
    def config(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def select(
        self,
        log_assignment: torch.Tensor,
        mask0: torch.Tensor | None = None,
        mask1: torch.Tensor | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Apply the rule to each pair of a batch.

        Args:
            log_assignment: (B,N+1,M+1) log-scores with dustbins.
            mask0: (B,N) bool, or None; mask1: (B,M) bool, or None.

        Returns:
            Per pair, (L,2) int64 ``(i, j)`` rows into the (padded) keypoints of view 0 and view 1, best
            first, and their (L,) probabilities; detached.
        """
        j, prob = mutual_nearest_neighbours(log_assignment.detach(), mask0, mask1)
        out = []
        for jb, pb in zip(j, prob):
            i = torch.nonzero(jb >= 0).squeeze(1)
            p = pb[i]
            order = torch.argsort(p, descending=True, stable=True)
            confident = int((p >= self.min_score).sum())
            n = min(max(confident, self.min_matches), self.max_matches, len(order))
            keep = i[order[:n]]
            out.append((torch.stack([keep, jb[keep]], 1), pb[keep]))
        return out


# ---------------------------------------------------------------------------------------------- features


@dataclass
class CoffeeFeatures:
    """Keypoints and descriptors of a batch of frames, in the working frame, passed whole to ``match``.

    Attributes:
        detections: the detector's output in the working frame (keypoints (B,N,2) xy px, shadow_size,
            scores, mask (B,N), and whatever else the detector returns, e.g. light directions).
        descriptors: (B,N,D) unit descriptors, zero rows on padding.
        image_size: (B,2) (width, height) of the working frame: what the matcher normalises by.
        frame: the map between the working frame and the caller's image (identity without resampling).
        support: the edge sites the descriptor convolved over (``descriptor.support == "edges"``), else None.
        image: (B,1,H,W) the frames the detector saw (the working frames): what a match refinement reads.
        K: (B,3,3) the working frames' intrinsics and sun: (B,3) the sun vectors the detector was given;
            with ``image``, what :meth:`CoffeeModel.redetect` detects again.
    """

    detections: ShadowKeypoints
    descriptors: torch.Tensor
    image_size: torch.Tensor
    frame: WorkingFrame
    support: ShadowKeypoints | None = None
    image: torch.Tensor | None = None
    K: torch.Tensor | None = None
    sun: torch.Tensor | None = None

    @property
    def keypoints(self) -> torch.Tensor:
        """(B,N,2) xy pixels of the working frame."""
        return self.detections.keypoints

    @property
    def shadow_size(self) -> torch.Tensor:
        """(B,N) shadow sizes in working-frame pixels."""
        return self.detections.shadow_size

    @property
    def scores(self) -> torch.Tensor:
        return self.detections.scores

    @property
    def mask(self) -> torch.Tensor:
        """(B,N) bool, False on padding rows."""
        return self.detections.mask

    @property
    def image_keypoints(self) -> torch.Tensor:
        """(B,N,2) xy pixels of the caller's image (what ground truth and the pose solver use)."""
        return self.frame.to_image(self.keypoints)

    def valid_keypoints(self) -> torch.Tensor:
        """(N,2) float64 valid keypoints of a batch of one, in the caller's pixels (CPU): the rows that
        match indices (``Coffee.match``'s pairs) point at."""
        if self.mask.shape[0] != 1:
            raise ValueError(f"valid_keypoints reads a batch of one frame, got {self.mask.shape[0]}")
        return self.image_keypoints[0][self.mask[0]].double().cpu()

    def with_keypoints(self, keypoints: torch.Tensor) -> CoffeeFeatures:
        """The same features with other (B,N,2) working-frame positions (training's augmentation)."""
        check_shape(keypoints, [str(s) for s in self.keypoints.shape], "keypoints")
        return dataclasses.replace(self, detections=dataclasses.replace(self.detections, keypoints=keypoints))


# ---------------------------------------------------------------------------------------------- the model


def _live_settings(layer: nn.Module, given: Mapping[str, Any]) -> dict[str, Any]:
    """A layer's constructor kwargs as it runs now: ``given`` updated with the plain settings changed since.

    Run-time settings are plain attributes named as their argument (``detector.max_keypoints``,
    ``matcher.depth_confidence``); one set after construction must reach a saved file, not be lost on
    reload. Tensors (learned values, which the state dict carries) and architecture that has no such
    attribute keep what was given; an unchanged default is not written.
    """
    out = dict(given)
    for name, param in inspect.signature(type(layer).__init__).parameters.items():
        value = getattr(layer, name, None)
        if isinstance(value, (bool, int, float, str)) and (name in out or value != param.default):
            out[name] = value
    return out


def to_plain(value: Any) -> Any:
    """Deep-convert mappings and sequences (e.g. an OmegaConf container) to plain dicts and lists."""
    if isinstance(value, Mapping):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    return value


class ModelLayers:
    """The three layers of ``self.model`` (a :class:`CoffeeModel`) by name, for the classes that hold one."""

    model: CoffeeModel

    @property
    def detector(self) -> ShadowKeypointDetector:
        return self.model.detector

    @property
    def descriptor(self) -> SparseResNetDescriptor:
        return self.model.descriptor

    @property
    def matcher(self) -> CoffeeGlue:
        return self.model.matcher


class CoffeeModel(nn.Module):
    """COFFEE's shadow detector, sparse descriptor and LightGlue matcher, with the match rule.

    Args:
        detector: keyword arguments of ``coffee.feature.ShadowKeypointDetector``, over
            :data:`DETECTOR_DEFAULTS` (the keypoint floor).
        descriptor: keyword arguments of ``coffee.feature.SparseResNetDescriptor``.
        matcher: keyword arguments of ``coffee.matching.CoffeeGlue``.
        match_rule: :class:`MatchRule` or its dict (None: the defaults).
        working_scale: :class:`~coffee.geometry.working_frame.WorkingScale` or its dict: the scale the
            layers were trained at, to which every frame is resampled first (``coffee.lit.CoffeeModule``
            measures it on its training frames; :data:`REFERENCE_WORKING_SCALE` is the reference data's).
            None uses frames as they come.
    """

    def __init__(
        self,
        detector: Mapping[str, Any] | None = None,
        descriptor: Mapping[str, Any] | None = None,
        matcher: Mapping[str, Any] | None = None,
        match_rule: Mapping[str, Any] | MatchRule | None = None,
        working_scale: Mapping[str, Any] | WorkingScale | None = None,
    ) -> None:
        super().__init__()
        layers = {
            "detector": {**DETECTOR_DEFAULTS, **(detector or {})},
            "descriptor": descriptor,
            "matcher": matcher,
        }
        self._layers = {name: to_plain(kw or {}) for name, kw in layers.items()}
        self.detector = ShadowKeypointDetector(**self._layers["detector"])
        self.descriptor = SparseResNetDescriptor(**self._layers["descriptor"])
        self.matcher = CoffeeGlue(**self._layers["matcher"])
        if self.descriptor.descriptor_dim != self.matcher.input_dim:
            raise ValueError(
                f"the descriptor outputs {self.descriptor.descriptor_dim} channels but the matcher takes "
                f"{self.matcher.input_dim}: set matcher.input_dim (and descriptor_dim) to match"
            )
        self.match_rule = MatchRule.from_config(match_rule)
        scale = WorkingScale.from_config(working_scale)
        self.working = None if scale is None else WorkingFrameSampler(scale)

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> CoffeeModel:
        """Build from the dict of :attr:`config` (unknown keys raise)."""
        return cls(**dict(config))

    @property
    def config(self) -> dict[str, Any]:
        """Plain dict that rebuilds this model: layer kwargs, match rule and working scale."""
        return {
            **{name: to_plain(_live_settings(getattr(self, name), kw)) for name, kw in self._layers.items()},
            "match_rule": self.match_rule.config,
            "working_scale": None if self.working is None else self.working.scale.config,
        }

    # ---- the three stages -----------------------------------------------------------------------------

    def extract(
        self,
        image: torch.Tensor,
        K: torch.Tensor,
        sun: torch.Tensor,
        working_scale: bool = True,
        timings: dict[str, float] | None = None,
        detections: ShadowKeypoints | None = None,
        support: ShadowKeypoints | None = None,
    ) -> CoffeeFeatures:
        """Detect and describe a batch of frames (keeps the autograd graph).

        Args:
            image: (B,1,H,W) float frames in [0, 1].
            K: (B,3,3) intrinsics.
            sun: (B,3) vectors towards the sun, camera coordinates.
            working_scale: resample to the model's working scale first (when it has one). Training passes
                False (its frames are the training distribution as they are) unless it trains at the
                working scale (``CoffeeModule(train_at_working_scale=True)``).
            timings: when given, seconds per stage (``resample``, ``detector``, ``descriptor``) are added.
            detections: the detector's output on the frames it sees (the working frames when resampling),
                computed before by this model (training caches a frozen detector's,
                ``coffee.lit.detection_cache``): the detector is skipped.
            support: likewise the frames' edge sites, for a descriptor with ``support="edges"`` (computed
                here when not given).

        Returns:
            :class:`CoffeeFeatures` in the working frame.

        Raises:
            ValueError: bad shapes or values; ``NoBodyError`` (a ValueError) when a frame holds no body.
        """
        check_shape(image, ["B", "1", "H", "W"], "image")
        if not image.is_floating_point():
            raise ValueError(f"image must be float in [0, 1], got dtype {image.dtype}")
        clock = Laps(timings, cuda=image.device.type == "cuda")
        if self.working is not None and working_scale:
            image, K, frame = self.working(image, K)
        else:
            frame = WorkingFrame.identity(image)
        clock.lap("resample")
        if detections is None:
            detections = self.detector(image, K, sun)
        elif detections.keypoints.shape[0] != image.shape[0]:
            raise ValueError(
                f"detections hold {detections.keypoints.shape[0]} frames, image {image.shape[0]}"
            )
        if support is None and self.descriptor.support == "edges":
            sites = self.descriptor.max_support_sites
            support = self.detector.edge_sites(image, K, sun, sites, detections.edge_threshold)
        clock.lap("detector")
        descriptors = self._describe(image, detections, support)
        clock.lap("descriptor")
        return CoffeeFeatures(detections, descriptors, frame.size, frame, support, image, K, sun)

    def redetect(self, features: CoffeeFeatures, edge_threshold: float) -> CoffeeFeatures:
        """The same frames detected again in one pass at another edge threshold, and described.

        Reads the working frames the features carry (no resampling again); ``coffee.pipeline.Coffee``'s
        second look at a pair it could hardly match (``Coffee.retry_matches``). Returns ``features``
        itself when every frame was detected at that threshold already (a keypoint floor's fallback):
        detecting them again would give the same keypoints.

        Raises:
            ValueError: features without their working frames (``image``, ``K``, ``sun``), or a threshold
                that is not positive.
        """
        if features.image is None or features.K is None or features.sun is None:
            raise ValueError("redetect needs the features' working frames, their K and sun (image, K, sun)")
        if not float(edge_threshold) > 0:
            raise ValueError(f"edge_threshold must be positive, got {edge_threshold}")
        found = features.detections.edge_threshold
        if found is not None and bool((found == float(edge_threshold)).all()):
            return features
        image, K, sun = features.image, features.K, features.sun
        detections = self.detector(image, K, sun, edge_threshold=float(edge_threshold))
        support = None
        if self.descriptor.support == "edges":
            support = self.detector.edge_sites(
                image, K, sun, self.descriptor.max_support_sites, edge_threshold=float(edge_threshold)
            )
        descriptors = self._describe(image, detections, support)
        return CoffeeFeatures(
            detections, descriptors, features.image_size, features.frame, support, image, K, sun
        )

    def _describe(
        self, image: torch.Tensor, detections: ShadowKeypoints, support: ShadowKeypoints | None
    ) -> torch.Tensor:
        """(B,N,D) descriptors of the detections: the one place the descriptor is called.

        Args:
            image: (B,1,H,W) working frame.
            detections: the detector's output.
            support: the edge sites (``descriptor.support == "edges"``) or None.
        """
        return self.descriptor(
            detections.keypoints, detections.shadow_size, detections.mask, image.shape[-2:], support=support
        )

    def match(self, f0: CoffeeFeatures, f1: CoffeeFeatures) -> MatcherOutput:
        """The matcher on two frames' features (keeps the autograd graph)."""
        return self.matcher(
            f0.keypoints, f1.keypoints, f0.descriptors, f1.descriptors,
            f0.image_size, f1.image_size, f0.mask, f1.mask,
        )  # fmt: skip

    def select_matches(
        self, output: MatcherOutput, f0: CoffeeFeatures, f1: CoffeeFeatures
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The match rule on the matcher's output: per pair, (L,2) int64 rows into f0/f1 and (L,) scores."""
        return self.match_rule.select(output.log_assignment, f0.mask, f1.mask)
