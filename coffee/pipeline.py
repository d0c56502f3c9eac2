"""`Coffee`: the whole method in one object, detector + descriptor + matcher + relative pose.

```python
from coffee import Coffee

model = Coffee.from_pretrained()            # the reference model shipped with the package, or a path
result = model.relative_pose(image0, image1, K, sun0, sun1)
if result.ok:
    print(result.R, result.t)
else:
    print("no pose:", result.reason)
```

Frames of any size and bit depth (floats in [0, 1], or uint8 / uint16 as read from a file) work: each is
resampled to the model's working scale first (``coffee.geometry.working_frame``), and keypoints, matches
and pose come back in the caller's pixels and camera. ``Coffee.match`` and ``Coffee.solve`` are the two
halves of ``relative_pose`` after ``extract``, for callers that look at or filter the matches in between.
``Coffee.model`` is the :class:`~coffee.model.CoffeeModel` that training, validation and the evaluation
run too; ``Coffee.save_pretrained`` / ``from_pretrained`` read and write its weights file.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from coffee.checks import as_tensor, check_count
from coffee.data.photometric import RGB_LUMINANCE
from coffee.geometry.determinacy import PoseCheck, determine_pose
from coffee.geometry.pose import MIN_MATCHES, RelativePose, estimate_relative_pose
from coffee.geometry.rotation import pose_matrix
from coffee.matching.glue import MatcherOutput, TorchKernels
from coffee.matching.refine import MatchRefiner
from coffee.model import CoffeeFeatures, CoffeeModel, ModelLayers
from coffee.timing import stage, total
from coffee.weights import (
    SHIPPED_WEIGHTS,
    fitting_refiner,
    is_shipped,
    load_refiner,
    load_weights,
    save_weights,
    weights_path,
)

if TYPE_CHECKING:
    from coffee.sequence import SequenceEstimate, SequenceOptions

__all__ = [
    "COVARIANCE_FLOOR_DEG",
    "COVARIANCE_SCALE",
    "POSE_CHECK",
    "RETRY_MATCHES",
    "Coffee",
    "CoffeeFeatures",
    "Matches",
    "PoseEstimate",
    "frame_pixels",
]

ArrayLike = np.ndarray | torch.Tensor
log = logging.getLogger(__name__)

# Coffee.retry_matches: a pair the rule gives fewer matches is matched again at the detector's fallback edge
# threshold (the shipped default, chosen on validation pairs through relative_pose).
RETRY_MATCHES = 80
# Coffee.pose_check: when a found pose counts as determined (coffee.geometry.determinacy); and the model of
# its covariance, the solver's scaled plus a floor. Both chosen on validation sets, through relative_pose,
# by `python -m coffee.eval.calibrate pose-check` (docs/pose.md, "Not determined").
POSE_CHECK = PoseCheck(min_inlier_ratio=0.75, resamples=16, min_agreement=0.6, agreement_deg=5.0)
COVARIANCE_SCALE = 3.0
COVARIANCE_FLOOR_DEG = 0.1
# What Coffee.from_pretrained(runtime=...) takes.
RUNTIMES = ("auto", "torch", "onnx", "int8", "bf16")


@dataclass
class PoseEstimate:
    """The relative pose between two frames, ``X1 = R @ X0 + t``, and how it was found.

    ``ok`` is False when there is no pose, with the reason in ``reason``; R is then the identity and t zero.
    ``matches`` holds index pairs (M,2) into ``keypoints0`` / ``keypoints1``, best first, and
    ``match_scores`` (M,) their scores (:meth:`Coffee.match`); ``inliers`` (M,) flags the RANSAC inliers
    among them. ``points1`` (M,2) are the frame-1 positions the solver was given: the
    matched keypoints, moved by the model's match refiner when it has one. ``timings`` gives seconds per
    stage.

    ``rotation_covariance`` (3,3) is the covariance of the rotation error vector ``w`` (axis times angle,
    radians) with ``R_true = expm([w]x) @ R``, and ``translation_covariance`` (3,3) that of the unit
    translation direction (rank 2), both in radians^2: first-order in the inliers' epipolar residuals
    (``coffee.geometry.pose_covariance``), scaled, plus a floor for the error that does not average out
    (``Coffee.covariance_scale``, ``covariance_floor_deg``); infinite when there is no pose.
    ``agreement`` is the share of bootstrap resamples of the matches whose pose agrees with this one
    (``coffee.geometry.determinacy``; nan when not measured), over the resamples run: the check stops as
    soon as its verdict is certain (10 of 16 agreeing decide a clear pose).
    """

    R: np.ndarray
    t: np.ndarray
    ok: bool
    reason: str
    keypoints0: np.ndarray
    keypoints1: np.ndarray
    matches: np.ndarray
    match_scores: np.ndarray
    inliers: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    points1: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    rotation_covariance: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.inf))
    translation_covariance: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.inf))
    agreement: float = float("nan")

    @property
    def T_0to1(self) -> np.ndarray:
        """(4,4) homogeneous form of ``(R, t)``."""
        return pose_matrix(self.R, self.t)

    @classmethod
    def no_pose(cls, reason: str, timings: dict[str, float], matches: Matches | None = None) -> PoseEstimate:
        """No pose, and why (``RelativePose.failure``: R = I, t = 0, no inliers)."""
        pose = RelativePose.failure(reason, 0 if matches is None else len(matches))
        return cls.of(pose, timings, matches)

    @classmethod
    def of(
        cls,
        pose: RelativePose,
        timings: dict[str, float],
        matches: Matches | None = None,
        agreement: float = float("nan"),
    ) -> PoseEstimate:
        """The solver's result on ``matches`` (``timings`` get their ``total``)."""
        timings["total"] = total(timings)
        empty = np.zeros((0, 2))
        return cls(
            R=pose.R,
            t=pose.t,
            ok=pose.ok,
            reason=pose.reason,
            keypoints0=empty if matches is None else matches.keypoints0,
            keypoints1=empty if matches is None else matches.keypoints1,
            matches=np.zeros((0, 2), dtype=np.int64) if matches is None else matches.pairs,
            match_scores=np.zeros(0) if matches is None else matches.scores,
            inliers=np.asarray(pose.inliers, dtype=bool),
            timings=timings,
            points1=empty if matches is None else matches.points1,
            rotation_covariance=pose.covariance.rotation,
            translation_covariance=pose.covariance.translation,
            agreement=agreement,
        )


@dataclass
class Matches:
    """Two frames' matches as ``Coffee.relative_pose`` hands them to its pose solver (:meth:`Coffee.match`).

    Attributes:
        features0, features1: the frames' features the matches index (after a second look: both frames
            detected again at the detector's fallback threshold).
        pairs: (L,2) int64 index pairs into the frames' valid keypoints, best first.
        scores: (L,) the ranking: the matcher's probabilities times the refiner's confidence in its move.
        probabilities: (L,) the matcher's probabilities alone (the match rule's scores).
        points1: (L,2) float64 frame-1 positions in the caller's pixels: the matched keypoints, moved by the
            match refiner when there is one.
        moves: (L,2) float64 how far the refiner moved each, in working-frame pixels (zeros without one).

    Indexing (a slice, a boolean mask or indices) gives the matches of those rows, e.g. ``matches[:100]``.
    """

    features0: CoffeeFeatures
    features1: CoffeeFeatures
    pairs: np.ndarray
    scores: np.ndarray
    probabilities: np.ndarray
    points1: np.ndarray
    moves: np.ndarray

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, rows: slice | np.ndarray | Sequence[int]) -> Matches:
        pick = lambda a: a[rows] if isinstance(rows, slice) else a[np.asarray(rows)]
        return dataclasses.replace(
            self,
            pairs=pick(self.pairs),
            scores=pick(self.scores),
            probabilities=pick(self.probabilities),
            points1=pick(self.points1),
            moves=pick(self.moves),
        )

    @functools.cached_property
    def keypoints0(self) -> np.ndarray:
        """(N0,2) float64 valid keypoints of frame 0 in the caller's pixels (what ``pairs[:, 0]`` indexes)."""
        return self.features0.valid_keypoints().numpy()

    @functools.cached_property
    def keypoints1(self) -> np.ndarray:
        """(N1,2) float64 valid keypoints of frame 1 in the caller's pixels (what ``pairs[:, 1]`` indexes)."""
        return self.features1.valid_keypoints().numpy()

    @property
    def points0(self) -> np.ndarray:
        """(L,2) float64 frame-0 positions of the matches in the caller's pixels."""
        return self.keypoints0[self.pairs[:, 0]]

    def sites(self) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
        """Working-frame positions (L,2) and light directions (L,2) of both keypoints of each match, as
        matched (before any refinement): ``((p0, d0), (p1, d1))``."""
        return _sites(self.features0, self.pairs[:, 0]), _sites(self.features1, self.pairs[:, 1])

    def frame_pixels(self, working_px: float) -> float:
        """:func:`frame_pixels` of this pair's features."""
        return frame_pixels(self.features0, self.features1, working_px)


def frame_pixels(f0: CoffeeFeatures, f1: CoffeeFeatures, working_px: float) -> float:
    """A distance in working-frame pixels (where the keypoints were found) in a pair's own pixels: divided
    by the two frames' mean working scale (batches of one)."""
    return float(working_px) / (0.5 * float(f0.frame.scale[0] + f1.frame.scale[0]))


def _sites(f: CoffeeFeatures, column: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Working-frame positions (L,2) and light directions (L,2) of valid keypoints ``column`` (L,)."""
    index = torch.nonzero(f.mask[0]).squeeze(1)[torch.from_numpy(column).to(f.mask.device)]
    return f.keypoints[0][index], f.detections.directions[0][index]


class Coffee(ModelLayers, nn.Module):
    """COFFEE's :class:`~coffee.model.CoffeeModel` and the robust relative pose, as one module.

    Every stage runs through the model's ``extract`` / ``match`` / ``select_matches`` (the same calls as
    training, validation and evaluation), here under ``torch.inference_mode``; keypoints go back to the
    caller's pixels and the pose solver uses the caller's ``K``. ``detector``, ``descriptor`` and
    ``matcher`` are the model's layers (e.g. ``coffee.detector.max_keypoints`` sets the keypoint budget).

    Args:
        model: the two-view model (detector, descriptor, matcher, match rule, working scale).
        pose_method: backend of `coffee.geometry.estimate_relative_pose` ("magsac", "poselib", ...).
        pose_threshold_px: RANSAC inlier threshold in pixels of the model's working frame (the frames it
            was trained at); converted to each pair's own pixels (:meth:`Matches.frame_pixels`).
        pose_refine: polish the solver's pose on its inliers (`coffee.geometry.estimate_relative_pose`'s
            ``refine``); on refined matches it lowers the error.
        refiner: a `coffee.matching.MatchRefiner` that moves each match's frame-1 position, in the working
            frame, before the pose solver, and weighs the matches' scores by its confidence in the move;
            None: the keypoints as matched.
        pose_trials: runs of the robust solver, the pose that explains the matches best kept
            (`coffee.geometry.estimate_relative_pose`'s ``trials``).
        pose_min_inliers: the fewest inliers a pose may rest on, else no pose (``min_inliers``; the
            five-point solver's 5 by default).
        retry_matches: the second look. A pair whose match rule gives fewer matches than this is
            matched again with both frames detected at the detector's ``fallback_edge_threshold`` (more,
            weaker shadow edges), and the attempt with more matches is kept. Few matches is what a wrong
            pose looks like before it is solved. 0, or a detector without a fallback threshold: one look.
        pose_check: when a found pose counts as determined (`coffee.geometry.PoseCheck`: its inlier
            ratio and its agreement over resamples of the matches); one that is not is "no pose" with the
            reason. ``PoseCheck()``: every pose the solver finds.
        covariance_scale, covariance_floor_deg: the reported covariance is ``scale^2`` times the solver's
            plus ``floor^2`` on every axis (`coffee.geometry.PoseCovariance.inflated`): the matches' errors
            are larger than their residuals show, and partly systematic.
    """

    def __init__(
        self,
        model: CoffeeModel,
        pose_method: str = "magsac",
        pose_threshold_px: float = 1.0,
        pose_refine: bool = True,
        refiner: MatchRefiner | None = None,
        pose_trials: int = 3,
        pose_min_inliers: int = MIN_MATCHES,
        retry_matches: int = RETRY_MATCHES,
        pose_check: PoseCheck = POSE_CHECK,
        covariance_scale: float = COVARIANCE_SCALE,
        covariance_floor_deg: float = COVARIANCE_FLOOR_DEG,
    ) -> None:
        super().__init__()
        if not isinstance(model, CoffeeModel):
            raise TypeError(f"Coffee wraps a CoffeeModel, got {type(model).__name__}")
        if refiner is not None and not isinstance(refiner, MatchRefiner):
            raise TypeError(f"refiner must be a MatchRefiner or None, got {type(refiner).__name__}")
        self.model = model
        self.refiner = refiner
        self.pose_method = pose_method
        self.pose_threshold_px = float(pose_threshold_px)
        self.pose_refine = bool(pose_refine)
        self.pose_trials = check_count(pose_trials, "pose_trials")
        self.pose_min_inliers = check_count(pose_min_inliers, "pose_min_inliers", MIN_MATCHES)
        self.retry_matches = check_count(retry_matches, "retry_matches", 0)
        if not isinstance(pose_check, PoseCheck):
            raise TypeError(f"pose_check must be a PoseCheck, got {type(pose_check).__name__}")
        if not (covariance_scale > 0 and covariance_floor_deg >= 0):
            raise ValueError(
                "covariance_scale must be positive and covariance_floor_deg non-negative, got "
                f"{covariance_scale} and {covariance_floor_deg}"
            )
        self.pose_check = pose_check
        self.covariance_scale = float(covariance_scale)
        self.covariance_floor_deg = float(covariance_floor_deg)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path | None = None,
        map_location: str | torch.device = "cpu",
        refiner: str | Path | None = "auto",
        runtime: str = "auto",
        onnx_dir: str | Path | None = None,
        **kwargs,
    ) -> Coffee:
        """Load a weights file of :meth:`save_pretrained` or a checkpoint of ``python -m coffee.train``.

        Args:
            path: a ``.pt`` weights file or a Lightning ``.ckpt`` (converted on the fly; no Lightning
                needed); None or ``"reference"`` loads the reference model shipped with the package,
                ``"fast"`` the shipped model with the narrow matcher (a tracking step faster than SIFT's
                at 512 px, its poses farther than the reference's).
            map_location: device to load onto.
            refiner: a match-refiner file (``python -m coffee.lit.refiner``); ``"auto"``: the one shipped
                in the package when it fits these weights (:func:`fitting_refiner`: trained on a model with
                the same detector and working scale), else none; None: no refinement.
            runtime: ``"onnx"``: the matcher and the refiner run as ONNX graphs under ONNX Runtime on the
                CPU (``coffee.onnx``), the same poses up to float rounding in about 0.6x the time. Its files
                are ``onnx_dir``, else a folder shipped beside the weights (``NAME.onnx/``), else the
                cache's (``$COFFEE_CACHE`` or ``~/.cache/coffee``), exported there on first use (about
                15 s). ``"int8"``: ``"onnx"`` with the matcher's layers' matrices in int8 (dynamic
                quantization; a folder of its own, ``NAME.int8.onnx/`` or the cache's): faster where the
                CPU has VNNI, slower where it has AVX2 alone. ``"bf16"``: PyTorch, with the matcher's
                layers and the refiner's network in bfloat16 (weights converted once at load;
                ``TorchKernels``, ``MatchRefiner.inference_dtype``): faster than float32 where the CPU
                multiplies in bfloat16 (AVX-512 BF16 or AMX), far slower where it does not. ``"torch"``:
                PyTorch in float32 throughout. int8 and bfloat16 poses differ from float32's by rounding
                and are level with them pair by pair on the validation sets, but the not-determined rule
                passes a few wrong poses that it turns down in float32 (docs/onnx.md). ``"auto"``
                (default): ``"onnx"`` for the shipped weights on the CPU (with ``onnx_dir``, that folder as
                it was exported; PyTorch when ONNX Runtime cannot run them, with a warning), ``"torch"`` for
                other weights (whose exports would pile up in the cache) and other devices; never a reduced
                precision. The log says which it chose, and so does :attr:`runtime`. ONNX, int8 and
                bfloat16 run CPU tensors only: after ``.to("cuda")`` the pipeline runs PyTorch in float32.
            onnx_dir: an export folder of these weights (``python -m coffee.export onnx OUT_DIR``).
            kwargs: passed to `Coffee` (pose_method, pose_threshold_px, pose_refine, pose_trials,
                pose_min_inliers, retry_matches, pose_check, covariance_scale, covariance_floor_deg).
        """
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {', '.join(map(repr, RUNTIMES))}, got {runtime!r}")
        if onnx_dir is not None and runtime in ("torch", "bf16"):
            raise ValueError("onnx_dir is for runtime 'onnx', 'int8' or 'auto'")
        shipped = path is None or (isinstance(path, str) and path in SHIPPED_WEIGHTS)
        weights = weights_path(path or "reference")
        if shipped and not weights.is_file():
            raise FileNotFoundError(
                f"no model is shipped at {weights}. Train one with "
                "`python -m coffee.train +experiment=quickstart` and pass the printed checkpoint path "
                "to Coffee.from_pretrained(path)."
            )
        model = load_weights(weights, map_location)  # first: a missing or bad file says so itself
        if isinstance(refiner, str) and refiner == "auto":
            refiner = fitting_refiner(model)
        refine = None if refiner is None else load_refiner(refiner, map_location)
        coffee = cls(model, refiner=refine, **kwargs).eval()
        cpu = torch.device(map_location).type == "cpu"
        if runtime in ("onnx", "int8", "bf16") and not cpu:
            raise ValueError(f"runtime={runtime!r} runs on the CPU, got map_location={map_location!r}")
        chosen = runtime == "auto"
        if chosen:  # float32 always: int8 and bfloat16 return wrong poses that float32 declares not found
            runtime = "onnx" if cpu and (onnx_dir is not None or is_shipped(weights)) else "torch"
        if runtime == "bf16":
            coffee.model.matcher.runtime = TorchKernels(coffee.model.matcher, torch.bfloat16)
            if coffee.refiner is not None:
                coffee.refiner.inference_dtype = torch.bfloat16
        elif runtime in ("onnx", "int8"):
            try:
                from coffee.onnx import onnx_folder, read_manifest, use_onnx  # onnxruntime loads when asked

                quantize = "int8" if runtime == "int8" else None
                if chosen and onnx_dir is not None:  # the folder named is what runs, quantized or not
                    quantize = read_manifest(onnx_dir).get("quantize")
                use_onnx(coffee, onnx_folder(coffee, onnx_dir, weights, quantize))
            except (ImportError, RuntimeError, OSError) as err:
                if not chosen:
                    raise
                log.warning("runtime='auto': ONNX Runtime cannot run these weights (%s): PyTorch runs", err)
        log.info("Coffee.from_pretrained: runtime %s", coffee.runtime)
        return coffee

    @property
    def runtime(self) -> str:
        """What runs the matcher's inference (:meth:`from_pretrained`'s ``runtime``): ``"onnx"`` (ONNX
        graphs), ``"int8"`` (ONNX graphs with int8 layers), ``"bf16"`` (PyTorch in bfloat16) or ``"torch"``
        (PyTorch in the weights' dtype)."""
        kernels = self.model.matcher.runtime
        if kernels is None:
            return "torch"
        if isinstance(kernels, TorchKernels):
            return "bf16" if kernels.dtype == torch.bfloat16 else "torch"
        return "int8" if getattr(kernels, "quantize", None) == "int8" else "onnx"

    def save_pretrained(self, path: str | Path) -> Path:
        """Write the model's config and weights to ``path`` (a plain ``torch.save``; see coffee.weights)."""
        return save_weights(self.model, path)

    # -- stages -------------------------------------------------------------------------------------------

    @torch.inference_mode()
    def extract(
        self, image: ArrayLike, K: ArrayLike, sun: ArrayLike, timings: dict[str, float] | None = None
    ) -> CoffeeFeatures:
        """Detect and describe one frame: image (H,W) | (1,H,W) | (1,1,H,W) (floats in [0,1], or uint8 /
        uint16; RGB (H,W,3) | (3,H,W) | (1,3,H,W) is turned grey), K (3,3), sun (3,).

        Raises:
            ValueError: bad input, or no body in the frame (``NoBodyError``).
        """
        p = next(self.model.descriptor.parameters())
        img = _as_image(image, p.device, p.dtype)
        K_ = _as_batch(K, (3, 3), "K", p.device, p.dtype)
        sun_ = _as_batch(sun, (3,), "sun", p.device, p.dtype)
        return self.model.extract(img, K_, sun_, timings=timings)

    @torch.inference_mode()
    def match(
        self,
        f0: CoffeeFeatures,
        f1: CoffeeFeatures,
        *,
        second_look: bool = True,
        pairs: np.ndarray | None = None,
        output: MatcherOutput | None = None,
        timings: dict[str, float] | None = None,
    ) -> Matches:
        """The matches of two frames (batch of one each) that :meth:`relative_pose` solves on.

        The matcher and the model's match rule; with ``second_look``, a pair with fewer than
        :attr:`retry_matches` matches is matched again with both frames detected at the detector's fallback
        edge threshold (each frame not already detected at it), and the attempt with more matches is kept.
        Then the refiner, once, on the look kept: each frame-1 position moved, each score weighed by its
        confidence, the matches re-sorted best first.

        Args:
            f0, f1: features of :meth:`extract`.
            second_look: allow the second look (the features of the result are then the frames detected
                again).
            pairs: (L,2) matches among the frames' valid keypoints to refine in place of the matcher's
                (ground truth's or another method's): their probabilities are ones, and they keep their
                order.
            output: the matcher's output on ``(f0, f1)`` when already computed: the rule is applied to it
                (the first look's matcher pass is saved).
            timings: seconds of ``match`` (matcher and rule), ``redetect`` and ``refine`` are added.
        """
        if pairs is not None:
            pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
            return self._refine(f0, f1, pairs, np.ones(len(pairs)), timings, rank=False)
        with stage(timings, "match"):
            found = self._select(self.model.match(f0, f1) if output is None else output, f0, f1)
        threshold = self.detector.fallback_edge_threshold
        if second_look and len(found[0]) < self.retry_matches and threshold is not None:
            with stage(timings, "redetect"):
                g0, g1 = self.model.redetect(f0, threshold), self.model.redetect(f1, threshold)
            # Both frames already detected at that threshold (the keypoint floor's): no new match to find.
            if not (g0 is f0 and g1 is f1) and g0.mask.any() and g1.mask.any():
                with stage(timings, "match"):
                    again = self._select(self.model.match(g0, g1), g0, g1)
                if len(again[0]) > len(found[0]):
                    f0, f1, found = g0, g1, again
        return self._refine(f0, f1, *found, timings)

    def _select(
        self, output: MatcherOutput, f0: CoffeeFeatures, f1: CoffeeFeatures
    ) -> tuple[np.ndarray, np.ndarray]:
        """The model's match rule on a matcher output, as numpy pairs among the valid keypoints."""
        ((pairs, scores),) = self.model.select_matches(output, f0, f1)
        pos0, pos1 = f0.mask[0].cumsum(0) - 1, f1.mask[0].cumsum(0) - 1  # padded rows -> valid positions
        pairs = torch.stack([pos0[pairs[:, 0]], pos1[pairs[:, 1]]], 1)
        return pairs.cpu().numpy().astype(np.int64), scores.double().cpu().numpy()

    def _refine(
        self,
        f0: CoffeeFeatures,
        f1: CoffeeFeatures,
        pairs: np.ndarray,
        probabilities: np.ndarray,
        timings: dict[str, float] | None,
        rank: bool = True,
    ) -> Matches:
        """The rule's matches as the solver gets them: moved by the refiner and, with ``rank``, re-sorted by
        their probabilities weighed by its confidence."""
        points1, moves = f1.valid_keypoints().numpy()[pairs[:, 1]], np.zeros((len(pairs), 2))
        scores = probabilities
        if self.refiner is not None and len(pairs):
            if f0.image is None or f1.image is None:
                raise ValueError("refining matches needs the features' working frames (CoffeeFeatures.image)")
            with stage(timings, "refine"):
                (p0, d0), (p1, d1) = _sites(f0, pairs[:, 0]), _sites(f1, pairs[:, 1])
                moved = self.refiner.refine(f0.image, f1.image, p0, p1, d0, d1)
                points1 = f1.frame.to_image(moved[None])[0].double().cpu().numpy()
                moves = (moved - p1).double().cpu().numpy()
                if self.refiner.confidence_scale is not None:
                    scores = probabilities * self.refiner.confidence(torch.from_numpy(moves)).numpy()
        order = np.argsort(-scores, kind="stable") if rank else np.arange(len(pairs))
        rows = (pairs, scores, probabilities, points1, moves)
        return Matches(f0, f1, *(a[order] for a in rows))

    def solve(
        self,
        matches: Matches,
        K0: ArrayLike,
        K1: ArrayLike | None = None,
        range_m: float | None = None,
        timings: dict[str, float] | None = None,
    ) -> PoseEstimate:
        """The pose solver on matches of :meth:`match` (or a subset of them), in the caller's pixels.

        Args:
            matches: what :meth:`match` gave, e.g. ``matches[:100]`` for the best hundred.
            K0, K1: (3,3) intrinsics of the caller's frames (``K1`` defaults to ``K0``).
            range_m: see :meth:`relative_pose`.
            timings: stage times so far (``pose`` and ``total`` are added).
        """
        timings = {} if timings is None else timings
        K0 = np.asarray(K0, dtype=np.float64)
        K1 = K0 if K1 is None else np.asarray(K1, dtype=np.float64)
        if len(matches) < MIN_MATCHES:
            return PoseEstimate.no_pose(
                f"too few matches ({len(matches)}, need {MIN_MATCHES})", timings, matches
            )
        with stage(timings, "pose"):
            pose = estimate_relative_pose(
                matches.points0,
                matches.points1,
                K0,
                K1,
                method=self.pose_method,
                threshold_px=matches.frame_pixels(self.pose_threshold_px),
                range_m=range_m,
                refine=self.pose_refine,
                trials=self.pose_trials,
                min_inliers=self.pose_min_inliers,
            )
            threshold = matches.frame_pixels(self.pose_threshold_px)
            pose, agreement = self.check_pose(pose, matches.points0, matches.points1, K0, K1, threshold)
        return PoseEstimate.of(pose, timings, matches, agreement)

    def check_pose(
        self,
        pose: RelativePose,
        points0: np.ndarray,
        points1: np.ndarray,
        K0: np.ndarray,
        K1: np.ndarray,
        threshold_px: float,
        method: str | None = None,
        refine: bool | None = None,
    ) -> tuple[RelativePose, float]:
        """A solver's pose on the matches ``points0`` / ``points1`` (N,2) through this pipeline's covariance
        model and not-determined rule (:attr:`pose_check`): the pose with its reported covariance, or "no
        pose" with the reason, and its agreement (`coffee.geometry.determine_pose`). ``method`` and
        ``refine`` are the solver's settings (default: the pipeline's own)."""
        method = self.pose_method if method is None else method
        refine = self.pose_refine if refine is None else refine
        if pose.ok:
            floor = np.radians(self.covariance_floor_deg)
            pose.covariance = pose.covariance.inflated(self.covariance_scale, floor, pose.t)
        return determine_pose(
            pose, points0, points1, K0, K1, threshold_px, self.pose_check, method=method, refine=refine
        )

    def _pose(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, K0, K1, range_m: float | None, timings: dict[str, float]
    ) -> PoseEstimate:
        if not (f0.mask.any() and f1.mask.any()):
            n0, n1 = int(f0.mask.sum()), int(f1.mask.sum())
            empty = self._refine(f0, f1, np.zeros((0, 2), np.int64), np.zeros(0), None)
            return PoseEstimate.no_pose(f"no keypoints ({n0} in frame 0, {n1} in frame 1)", timings, empty)
        return self.solve(self.match(f0, f1, timings=timings), K0, K1, range_m, timings)

    def _extract_or_reason(self, image, K, sun, timings: dict[str, float], key: str) -> CoffeeFeatures | str:
        try:
            with stage(timings, key):
                return self.extract(image, K, sun)
        except ValueError as err:  # bad input or no body: a "no pose" result with the reason, never a crash
            timings.pop(key, None)
            return f"{key}: {err}"

    def relative_pose(
        self,
        image0: ArrayLike,
        image1: ArrayLike,
        K: ArrayLike,
        sun0: ArrayLike,
        sun1: ArrayLike,
        K1: ArrayLike | None = None,
        range_m: float | None = None,
        *,
        dist0: ArrayLike | None = None,
        dist1: ArrayLike | None = None,
    ) -> PoseEstimate:
        """The pose of camera 1 relative to camera 0 (``X1 = R @ X0 + t``) from two frames.

        Args:
            image0, image1: (H,W), (1,H,W) or (1,1,H,W), numpy or torch, floats in [0, 1] or unsigned
                8/16-bit integers (divided by their full scale), any size (each is resampled to the model's
                working scale; the results are in these frames' pixels). RGB frames, (H,W,3) as image
                files read or (3,H,W) / (1,3,H,W), are turned grey by their luminance first
                (``coffee.data.photometric.RGB_LUMINANCE``). Frames must be linear in radiance, as
                sensors give them: decode an sRGB-encoded file with ``coffee.data.srgb_to_linear``.
            K: (3,3) intrinsics of frame 0 (and of frame 1 unless ``K1`` is given).
            sun0, sun1: (3,) unit vectors towards the sun, in each frame's camera coordinates.
            K1: (3,3) intrinsics of frame 1 when they differ.
            range_m: distance to the target along the optical axis at frame 0 (from a range sensor): scales
                the unit translation to metric. None keeps t a unit vector.
            dist0, dist1: (4,) or (5,) lens distortion of each frame's camera, OpenCV's ``k1 k2 p1 p2 [k3]``
                (``coffee.geometry.distortion``); ``dist1`` defaults to ``dist0``; None: a pinhole camera.
                A distorted frame is resampled to the pinhole camera with its ``K`` before the detector
                (so that the sun's vanishing point holds in it); the keypoints come back in the frame's
                own, distorted pixels, the pose from the undistorted ones.

        Returns:
            A `PoseEstimate`; ``ok`` is False with a ``reason`` when no pose can be had (bad input, no body
            in a frame, no keypoints, too few matches, degenerate geometry).
        """
        K1 = K if K1 is None else K1
        dist1 = dist0 if dist1 is None else dist1
        if dist0 is not None or dist1 is not None:
            return self._relative_pose_distorted(image0, image1, K, K1, sun0, sun1, range_m, dist0, dist1)
        timings: dict[str, float] = {}
        f0 = self._extract_or_reason(image0, K, sun0, timings, "extract0")
        if isinstance(f0, str):
            return PoseEstimate.no_pose(f0, timings)
        f1 = self._extract_or_reason(image1, K1, sun1, timings, "extract1")
        if isinstance(f1, str):
            return PoseEstimate.no_pose(f1, timings)
        return self._pose(f0, f1, K, K1, range_m, timings)

    def _relative_pose_distorted(
        self, image0, image1, K0, K1, sun0, sun1, range_m, dist0, dist1
    ) -> PoseEstimate:
        """:meth:`relative_pose` of frames through distorted cameras: each is undistorted to its pinhole
        camera first, and the keypoints go back to its recorded pixels after the pose."""
        from coffee.geometry.distortion import distort_points, undistort_image

        timings: dict[str, float] = {}
        ideal: list[ArrayLike] = []
        cams = []
        for key, image, K, dist in (("undistort0", image0, K0, dist0), ("undistort1", image1, K1, dist1)):
            if dist is None:
                ideal.append(image)
                cams.append(None)
                continue
            try:
                K_ = _as_batch(K, (3, 3), "K", "cpu", torch.float64)
                d_ = as_tensor(dist, torch.float64).reshape(1, -1)
                with stage(timings, key):
                    img = undistort_image(_as_image(image, torch.device("cpu"), torch.float64), K_, d_)
                    img = img.clamp_(0.0, 1.0)  # bicubic overshoot at the limb
            except ValueError as err:
                return PoseEstimate.no_pose(f"{key}: {err}", timings)
            ideal.append(img)
            cams.append((K_, d_))
        est = self.relative_pose(ideal[0], ideal[1], K0, sun0, sun1, K1=K1, range_m=range_m)
        est.timings = {**timings, **est.timings}
        est.timings["total"] = total(est.timings)

        def back(points: np.ndarray, cam) -> np.ndarray:
            if cam is None or len(points) == 0:
                return points
            return distort_points(torch.from_numpy(points)[None].double(), *cam)[0].numpy()

        est.keypoints0 = back(est.keypoints0, cams[0])
        est.keypoints1 = back(est.keypoints1, cams[1])
        est.points1 = back(est.points1, cams[1])
        return est

    def track(
        self,
        frames: Sequence[ArrayLike],
        K: ArrayLike,
        suns: Sequence[ArrayLike],
        ranges_m: Sequence[float] | None = None,
    ) -> list[PoseEstimate]:
        """Relative poses between successive frames of a sequence, describing every frame once.

        Returns ``len(frames) - 1`` estimates; estimate i maps camera i into camera i+1.
        """
        if len(frames) != len(suns):
            raise ValueError(f"got {len(frames)} frames but {len(suns)} sun vectors")
        results: list[PoseEstimate] = []
        prev: CoffeeFeatures | str | None = None
        for i, (frame, sun) in enumerate(zip(frames, suns)):
            timings: dict[str, float] = {}
            feats = self._extract_or_reason(frame, K, sun, timings, "extract1")
            if prev is not None:
                if isinstance(prev, str) or isinstance(feats, str):
                    results.append(PoseEstimate.no_pose(prev if isinstance(prev, str) else feats, timings))
                else:
                    r = None if ranges_m is None else ranges_m[i - 1]
                    results.append(self._pose(prev, feats, K, K, r, timings))
            prev = feats
        return results

    def track_sequence(
        self,
        frames: Sequence[ArrayLike],
        K: ArrayLike,
        suns: Sequence[ArrayLike],
        options: SequenceOptions | None = None,
    ) -> SequenceEstimate:
        """Every frame's attitude and the body's spin state: keyframes, loop closures and a pose graph.

        Each frame is described once (:meth:`extract`) and pairs of frames go through :meth:`match` and
        :meth:`solve`, as in :meth:`relative_pose`; :func:`coffee.sequence.track_sequence` does the rest.

        Args:
            frames: N (H,W) float arrays in [0, 1].
            K: (3,3) intrinsics of every frame.
            suns: N (3,) vectors towards the sun, each frame's camera coordinates.
            options: a `coffee.sequence.SequenceOptions` (defaults if None).

        Returns:
            A `coffee.sequence.SequenceEstimate`: ``rotations`` (N,3,3) camera 0 into camera i,
            ``translations`` (N,3) up to one scale, ``ok`` (N,), ``spin_axis`` (3,) in camera frame 0,
            ``spin_rate`` radians a frame, ``loop_closures`` [(i, j)].

        Raises:
            ValueError: bad input (fewer than 2 frames, K not (3,3), not one sun vector a frame).
        """
        from coffee.sequence import CoffeeFrontend
        from coffee.sequence import track_sequence as _track

        return _track(CoffeeFrontend(self), frames, K, suns, options)


def _as_image(image: ArrayLike, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """A frame as the model takes it: (1,1,H,W) float in [0, 1] (grey; integers by their full scale)."""
    img = as_tensor(image)
    if img.dim() == 3 and img.shape[0] not in (1, 3) and img.shape[-1] in (1, 3):
        img = img.permute(2, 0, 1)  # (H,W,C) as image files read (cv2, PIL, imageio) -> (C,H,W)
    if img.dim() == 2:
        img = img[None, None]
    elif img.dim() == 3:
        img = img[None]
    if img.dim() != 4 or img.shape[0] != 1 or img.shape[1] not in (1, 3):
        raise ValueError(
            "image must be grey (H,W), (1,H,W), (1,1,H,W) or RGB (H,W,3), (3,H,W), (1,3,H,W), "
            f"got {tuple(np.shape(image))}"
        )
    if img.dtype in (torch.uint8, torch.uint16, torch.uint32):
        # A frame as read from an 8- or 16-bit file: its full scale is 1 (as skimage's img_as_float).
        # Up to 16 bits, float32 holds every level and the quotient exactly as float64 rounds it (checked
        # for all 65536): the division runs in the model's float32 then, not in float64.
        exact = img.dtype != torch.uint32 and dtype in (torch.float32, torch.float64)
        img = img.to(dtype if exact else torch.float64) / float(torch.iinfo(img.dtype).max)
    elif not img.is_floating_point():
        raise ValueError(
            f"image must be float in [0, 1] or unsigned 8/16-bit, got dtype {img.dtype} (scale it to "
            "[0, 1] by its full range)"
        )
    if img.shape[1] == 3:
        img = (img * img.new_tensor(RGB_LUMINANCE)[:, None, None]).sum(1, keepdim=True)
    return img.to(device=device, dtype=dtype)


def _as_batch(x: ArrayLike, shape: tuple[int, ...], name: str, device, dtype) -> torch.Tensor:
    t = as_tensor(x, dtype, device)
    if tuple(t.shape) == shape:
        t = t[None]
    if tuple(t.shape[1:]) != shape or t.shape[0] != 1:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    return t
