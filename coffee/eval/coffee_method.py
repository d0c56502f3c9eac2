"""COFFEE behind the baselines' :class:`~coffee.eval.baselines.FeatureMethod` interface.

A thin adapter over ``coffee.pipeline.Coffee``: ``detect_and_describe`` is ``Coffee.extract`` and ``match`` is
``Coffee.match`` (the model's matcher, its shipped :class:`~coffee.model.MatchRule` and the refiner's
confidence), so that the evaluation measures exactly what ``Coffee.relative_pose`` hands its pose solver,
and solves with the same pixel threshold (:meth:`CoffeeMethod.pose_threshold`). COFFEE has no Lowe ratio:
its rule is the model's.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coffee.checks import as_numpy
from coffee.eval.baselines import FeatureMethod, Features
from coffee.geometry import PoseCheck
from coffee.model import CoffeeFeatures, CoffeeModel, MatchRule
from coffee.pipeline import Coffee, Matches, frame_pixels

__all__ = ["CoffeeMethod"]


class CoffeeMethod(FeatureMethod):
    """COFFEE's model as a :class:`FeatureMethod`.

    Args:
        checkpoint: a weights file (``Coffee.save_pretrained``) or a Lightning checkpoint; None: the reference
            model shipped with the package, or random weights when ``allow_random``.
        device: where it runs.
        model_config: ``CoffeeModel`` config for the random build (e.g. a small matcher).
        allow_random: with no checkpoint, random weights instead of the shipped model (timing and tests).
        max_keypoints: override the detector's keypoint budget (None keeps the model's).
        match_rule: another :class:`~coffee.model.MatchRule` (its dict) than the model's, for labelled
            extra rows of the evaluation.
        name: the method's name in the results.
        runtime: ``Coffee.from_pretrained``'s runtime for a weights file: ``"auto"`` (ONNX Runtime for the
            shipped weights on the CPU), ``"torch"``, ``"onnx"``, ``"int8"`` or ``"bf16"``.
        coffee: an already built ``Coffee`` to evaluate (then the arguments above that build one are unused).
    """

    tunable = False

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        device: str | torch.device = "cpu",
        model_config: Mapping[str, Any] | None = None,
        allow_random: bool = False,
        max_keypoints: int | None = None,
        match_rule: Mapping[str, Any] | None = None,
        name: str = "COFFEE",
        coffee: Coffee | None = None,
        runtime: str = "auto",
    ) -> None:
        self.name = name
        self.ratio = float("nan")
        self.random_weights = coffee is None and checkpoint is None and allow_random
        self.checkpoint = None if checkpoint is None else str(checkpoint)
        if coffee is None:
            # No "unavailable" here, unlike an optional baseline: a COFFEE that cannot be built is an error.
            if self.random_weights:
                coffee = Coffee(CoffeeModel.from_config(dict(model_config or {})))
            else:
                coffee = Coffee.from_pretrained(checkpoint, runtime=runtime)
        self.coffee = coffee.to(torch.device(device)).eval()
        self._matched: tuple[Features, Features, Matches] | None = None  # the last match, for match_points
        if max_keypoints is not None:
            self.coffee.detector.max_keypoints = int(max_keypoints)
        if match_rule is not None:
            self.coffee.model.match_rule = MatchRule.from_config(match_rule)

    def detect_and_describe(self, image, K=None, sun=None) -> Features:
        if K is None or sun is None:
            raise ValueError("COFFEE needs the intrinsics K (3,3) and the sun vector (3,) of each image")
        return self._features(self.coffee.extract(as_numpy(image, np.float32).squeeze(), K, sun))

    def _features(self, f: CoffeeFeatures) -> Features:
        keep = f.mask[0]
        return Features(
            f.valid_keypoints().numpy(),
            f.descriptors[0][keep].float().cpu().numpy(),
            f.scores[0][keep].double().cpu().numpy(),
            extra={"features": f},
        )

    def match(
        self, feats0: Features, feats1: Features, ratio: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        if len(feats0) == 0 or len(feats1) == 0:
            return np.zeros((0, 2), np.int64), np.zeros(0)
        matches = self.coffee.match(feats0.extra["features"], feats1.extra["features"], second_look=False)
        # The refiner ran to score them: match_points hands its positions back for these very matches.
        self._matched = (feats0, feats1, matches)
        return matches.pairs, matches.scores

    def match_pair(
        self, feats0: Features, feats1: Features
    ) -> tuple[Features, Features, np.ndarray, np.ndarray]:
        """``Coffee.match``: :meth:`match` with the pipeline's second look, whose features (both frames
        detected again, each unless the keypoint floor had already detected it at the fallback threshold)
        replace the given ones when it found more matches."""
        if len(feats0) == 0 or len(feats1) == 0:
            return feats0, feats1, np.zeros((0, 2), np.int64), np.zeros(0)
        f0, f1 = feats0.extra["features"], feats1.extra["features"]
        matches = self.coffee.match(f0, f1)
        # Each frame apart: one the keypoint floor already detected at the fallback threshold is kept.
        if matches.features0 is not f0:
            feats0 = self._features(matches.features0)
        if matches.features1 is not f1:
            feats1 = self._features(matches.features1)
        self._matched = (feats0, feats1, matches)
        return feats0, feats1, matches.pairs, matches.scores

    def match_points(self, feats0: Features, feats1: Features, matches: np.ndarray) -> np.ndarray:
        """The frame-1 positions ``Coffee.match`` gave these matches: moved by the pipeline's match refiner
        when it has one."""
        cached = self._matched
        if cached is not None and cached[0] is feats0 and cached[1] is feats1 and cached[2].pairs is matches:
            return cached[2].points1
        f0, f1 = feats0.extra["features"], feats1.extra["features"]
        return self.coffee.match(f0, f1, pairs=matches).points1

    def pose_refine(self, requested: bool) -> bool:
        """As the run asks, or as the pipeline polishes its own (``Coffee.pose_refine``, on as shipped)."""
        return requested or self.coffee.pose_refine

    def pose_min_inliers(self) -> int:
        """The pipeline's own (``Coffee.pose_min_inliers``)."""
        return self.coffee.pose_min_inliers

    def pose_check(self) -> PoseCheck:
        """The pipeline's own not-determined rule (``Coffee.pose_check``)."""
        return self.coffee.pose_check

    def pose_threshold(self, feats0: Features, feats1: Features, threshold_px: float) -> float:
        """``threshold_px`` (working-frame pixels, as the pipeline's) in this pair's pixels."""
        return frame_pixels(feats0.extra["features"], feats1.extra["features"], threshold_px)
