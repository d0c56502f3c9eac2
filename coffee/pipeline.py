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
and pose come back in the caller's pixels and camera. ``Coffee.model`` is the
:class:`~coffee.model.CoffeeModel` that training, validation and the evaluation run too;
``Coffee.save_pretrained`` / ``from_pretrained`` read and write its weights file.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from coffee.checks import as_tensor, check_count
from coffee.data.photometric import RGB_LUMINANCE
from coffee.geometry.pose import MIN_MATCHES, RelativePose, estimate_relative_pose
from coffee.geometry.rotation import pose_matrix
from coffee.matching.glue import MatcherOutput
from coffee.matching.refine import MatchRefiner, load_refiner, refiner_metadata
from coffee.model import (
    CoffeeFeatures,
    CoffeeModel,
    ModelLayers,
    keypoints_digest,
    load_weights,
    save_weights,
    weights_digest,
)

__all__ = [
    "RETRY_MATCHES",
    "Coffee",
    "CoffeeFeatures",
    "PoseEstimate",
    "default_checkpoint",
    "fitting_refiner",
    "weights_path",
]

ArrayLike = np.ndarray | torch.Tensor

# Coffee.retry_matches: a pair the rule gives fewer matches is matched again at the detector's fallback edge
# threshold. Chosen on the 215 validation pairs through relative_pose (docs/pose.md, "A second look").
RETRY_MATCHES = 80


# The weights files shipped in the package, by the names ``Coffee.from_pretrained`` takes (provenance: the
# .json beside each). "fast": the narrow LighterGlue matcher, for a tracking step faster than SIFT's.
SHIPPED_WEIGHTS: dict[str, str] = {"reference": "coffee-reference.pt", "fast": "coffee-fast.pt"}


def default_checkpoint(name: str = "reference") -> Path:
    """A shipped weights file inside the package, by its name in ``SHIPPED_WEIGHTS`` (default the reference).

    Args:
        name: ``"reference"`` or ``"fast"``.

    Returns:
        The path of the weights file (its provenance: the same path with ``.json``).

    Raises:
        ValueError: a name that is not shipped.
    """
    if name not in SHIPPED_WEIGHTS:
        raise ValueError(f"no shipped weights named {name!r}: choose one of {sorted(SHIPPED_WEIGHTS)}")
    return Path(__file__).resolve().parent / "weights" / SHIPPED_WEIGHTS[name]


def weights_path(path: str | Path) -> Path:
    """The file a weights argument names: a name in ``SHIPPED_WEIGHTS`` (``"reference"``, ``"fast"``) is the
    shipped file (:func:`default_checkpoint`), anything else a path (``~`` expanded). What
    ``Coffee.from_pretrained``, ``ckpt=`` and ``model.teacher=`` take."""
    if isinstance(path, str) and path in SHIPPED_WEIGHTS:
        return default_checkpoint(path)
    return Path(path).expanduser()


def default_refiner() -> Path:
    """The match refiner shipped for the reference model (its provenance: the .json beside it)."""
    return default_checkpoint().with_name("coffee-refiner.pt")


def fitting_refiner(model: CoffeeModel, weights: str | Path | None = None) -> Path | None:
    """The shipped match refiner when it fits ``model``, else None (``Coffee.from_pretrained``'s "auto").

    It fits any model whose keypoints come out as those of the model it was trained on (its provenance
    names their `coffee.model.keypoints_digest`: the same detector and working scale, as after a fine-tune
    of the descriptor or the matcher), or as those of the other detectors its provenance lists, each
    measured with it (a list of digests: the shipped refiner also fits the detector with the keypoint
    floor). A refiner file from before that digest names only the weights it was trained on, by their
    sha256: then ``weights``, their file, must be those.
    """
    refiner = default_refiner()
    if not refiner.is_file():
        return None
    meta = refiner_metadata(refiner)
    if "keypoints" in meta:
        fits = meta["keypoints"]
        return refiner if keypoints_digest(model) in ([fits] if isinstance(fits, str) else fits) else None
    named = weights is not None and f"sha256 {weights_digest(weights)}" in str(meta.get("model_weights", ""))
    return refiner if named else None


@dataclass
class PoseEstimate:
    """The relative pose between two frames, ``X1 = R @ X0 + t``, and how it was found.

    ``ok`` is False when there is no pose, with the reason in ``reason``; R is then the identity and t zero.
    ``matches`` holds index pairs (M,2) into ``keypoints0`` / ``keypoints1``, best first, and
    ``match_scores`` (M,) their scores (:meth:`Coffee.match`); ``inliers`` (M,) flags the RANSAC inliers
    among them. ``points1`` (M,2) are the frame-1 positions the solver was given: the
    matched keypoints, moved by the model's match refiner when it has one. ``timings`` gives seconds per
    stage.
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

    @property
    def T_0to1(self) -> np.ndarray:
        """(4,4) homogeneous form of ``(R, t)``."""
        return pose_matrix(self.R, self.t)


def _total(timings: dict[str, float]) -> dict[str, float]:
    timings["total"] = sum(v for k, v in timings.items() if k != "total")
    return timings


def _estimate(
    pose: RelativePose,
    timings: dict[str, float],
    kpts0=None,
    kpts1=None,
    matches=None,
    scores=None,
    points1=None,
) -> PoseEstimate:
    """A :class:`PoseEstimate` of the solver's result (``timings`` get their ``total``)."""
    return PoseEstimate(
        R=pose.R,
        t=pose.t,
        ok=pose.ok,
        reason=pose.reason,
        keypoints0=np.zeros((0, 2)) if kpts0 is None else kpts0,
        keypoints1=np.zeros((0, 2)) if kpts1 is None else kpts1,
        matches=np.zeros((0, 2), dtype=np.int64) if matches is None else matches,
        match_scores=np.zeros(0) if scores is None else scores,
        inliers=np.asarray(pose.inliers, dtype=bool),
        timings=_total(timings),
        points1=np.zeros((0, 2)) if points1 is None else points1,
    )


def _no_pose(
    reason: str, timings: dict[str, float], kpts0=None, kpts1=None, matches=None, scores=None
) -> PoseEstimate:
    """No pose, and why (:meth:`RelativePose.failure`: R = I, t = 0, no inliers)."""
    num_matches = 0 if matches is None else len(matches)
    return _estimate(RelativePose.failure(reason, num_matches), timings, kpts0, kpts1, matches, scores)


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
            was trained at); converted to each pair's own pixels by :meth:`pose_threshold`.
        pose_refine: polish the solver's pose on its inliers (`coffee.geometry.estimate_relative_pose`'s
            ``refine``). On by default: on refined matches it lowers the error on every split measured in
            docs/pose.md.
        refiner: a `coffee.matching.MatchRefiner` that moves each match's frame-1 position, in the working
            frame, before the pose solver (:meth:`match_points`), and weighs the matches' scores by its
            confidence in the move (:meth:`refine_matches`); None: the keypoints as matched.
        pose_trials: runs of the robust solver, the pose that explains the matches best kept
            (`coffee.geometry.estimate_relative_pose`'s ``trials``; docs/pose.md).
        pose_min_inliers: the fewest inliers a pose may rest on, else no pose (``min_inliers``; the
            five-point solver's 5 by default). A pair the matcher cannot match still hands the solver the
            rule's 16 best guesses, and a pose on a handful of them is noise: 10 turns those into "no
            pose", at the price of more pairs without one (docs/pose.md).
        retry_matches: the second look. A pair whose match rule gives fewer matches than this is
            matched again with both frames detected at the detector's ``fallback_edge_threshold`` (the
            keypoint floor's, 0.025 as shipped: more, weaker shadow edges), and the attempt with more
            matches is kept (:meth:`match_pair`). Few matches is what a wrong pose looks like before it is
            solved: on the 215 validation pairs every pair with fewer than 80 had a rotation error over
            5 degrees (docs/pose.md, "A second look"). 0, or a detector without a fallback threshold:
            one look.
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

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path | None = None,
        map_location: str | torch.device = "cpu",
        refiner: str | Path | None = "auto",
        **kwargs,
    ) -> Coffee:
        """Load a weights file of :meth:`save_pretrained` or a checkpoint of ``python -m coffee.train``.

        Args:
            path: a ``.pt`` weights file or a Lightning ``.ckpt`` (converted on the fly; no Lightning
                needed); None or ``"reference"`` loads the reference model shipped with the package,
                ``"fast"`` the shipped model with the narrow matcher (a tracking step faster than SIFT's
                at 512 px, its poses farther than the reference's: docs/training.md).
            map_location: device to load onto.
            refiner: a match-refiner file (``python -m coffee.lit.refiner``); ``"auto"``: the one shipped
                in the package when it fits these weights (:func:`fitting_refiner`: trained on them, or
                on a model with the same detector and working scale, such as the one a fine-tune of the
                matcher started from), else none; None: no refinement.
            kwargs: passed to `Coffee` (pose_method, pose_threshold_px, pose_refine, pose_trials,
                pose_min_inliers, retry_matches).
        """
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
            refiner = fitting_refiner(model, weights)
        refine = None if refiner is None else load_refiner(refiner, map_location)
        return cls(model, refiner=refine, **kwargs).eval()

    def save_pretrained(self, path: str | Path) -> Path:
        """Write the model's config and weights to ``path`` (a plain ``torch.save``; see coffee.model)."""
        return save_weights(self.model, path)

    # -- stages -------------------------------------------------------------------------------------------

    @staticmethod
    def _as_image(image: ArrayLike, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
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

    @staticmethod
    def _as_batch(x: ArrayLike, shape: tuple[int, ...], name: str, device, dtype) -> torch.Tensor:
        t = as_tensor(x, dtype, device)
        if tuple(t.shape) == shape:
            t = t[None]
        if tuple(t.shape[1:]) != shape or t.shape[0] != 1:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
        return t

    def _param(self) -> torch.Tensor:
        return next(self.model.descriptor.parameters())

    @torch.inference_mode()
    def extract(
        self, image: ArrayLike, K: ArrayLike, sun: ArrayLike, timings: dict[str, float] | None = None
    ) -> CoffeeFeatures:
        """Detect and describe one frame: image (H,W) | (1,H,W) | (1,1,H,W) (floats in [0,1], or uint8 /
        uint16; RGB (H,W,3) | (3,H,W) | (1,3,H,W) is turned grey), K (3,3), sun (3,).

        Raises:
            ValueError: bad input, or no body in the frame (``NoBodyError``).
        """
        p = self._param()
        img = self._as_image(image, p.device, p.dtype)
        K_ = self._as_batch(K, (3, 3), "K", p.device, p.dtype)
        sun_ = self._as_batch(sun, (3,), "sun", p.device, p.dtype)
        return self.model.extract(img, K_, sun_, timings=timings)

    @torch.inference_mode()
    def match(self, f0: CoffeeFeatures, f1: CoffeeFeatures) -> tuple[np.ndarray, np.ndarray]:
        """The selected matches of two frames (batch of one each): the matcher, the model's rule, then the
        refiner's confidence in them (:meth:`refine_matches`), as ``relative_pose`` ranks them. One look:
        :meth:`match_pair` adds the second look at a pair with few matches.

        Returns:
            (L,2) int64 index pairs into the frames' valid keypoints (:meth:`keypoints`), best first, and
            their (L,) scores: the matcher's probabilities, times the refiner's confidence when it has one.
        """
        pairs, scores, _ = self.match_and_refine(f0, f1)
        return pairs, scores

    @torch.inference_mode()
    def match_and_refine(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, timings: dict[str, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`match` and the matches' frame-1 positions (:meth:`match_points`) at once, the refiner run
        once: ``(pairs, scores, points1)`` (:meth:`refine_matches`). ``timings``: seconds of ``match``
        (matcher and rule) and, with a refiner, ``refine`` are added."""
        pairs, scores = self._timed_select(f0, f1, timings)
        return self._timed_refine(f0, f1, pairs, scores, timings)

    def _timed_select(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, timings: dict[str, float] | None
    ) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        pairs, scores = self.select(self.model.match(f0, f1), f0, f1)
        if timings is not None:
            timings["match"] = timings.get("match", 0.0) + time.perf_counter() - t0
        return pairs, scores

    def _timed_refine(
        self,
        f0: CoffeeFeatures,
        f1: CoffeeFeatures,
        pairs: np.ndarray,
        scores: np.ndarray,
        timings: dict[str, float] | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        out = self.refine_matches(f0, f1, pairs, scores)
        if timings is not None and self.refiner is not None:
            timings["refine"] = timings.get("refine", 0.0) + time.perf_counter() - t0
        return out

    @torch.inference_mode()
    def match_pair(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, timings: dict[str, float] | None = None
    ) -> tuple[CoffeeFeatures, CoffeeFeatures, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`match_and_refine` with the second look (:attr:`retry_matches`): what ``relative_pose``
        solves on. Returns ``(f0, f1, pairs, scores, points1)``: the features the matches index (those
        given, or both frames at the detector's fallback edge threshold when that attempt found more
        matches: each frame not already detected at it is detected again, ``CoffeeModel.redetect``) and
        :meth:`match_and_refine` of them. The refiner runs once, on the look kept (which look is kept
        depends on the rule's match counts only). ``timings``: as :meth:`match_and_refine`'s, with
        ``redetect`` when the second look ran.
        """
        pairs, scores = self._timed_select(f0, f1, timings)
        threshold = self.detector.fallback_edge_threshold
        if len(pairs) < self.retry_matches and threshold is not None:
            t0 = time.perf_counter()
            g0, g1 = self.model.redetect(f0, threshold), self.model.redetect(f1, threshold)
            if timings is not None:
                timings["redetect"] = time.perf_counter() - t0
            # Both frames already detected at that threshold (the keypoint floor's): no new match to find.
            if not (g0 is f0 and g1 is f1) and g0.mask.any() and g1.mask.any():
                again = self._timed_select(g0, g1, timings)
                if len(again[0]) > len(pairs):
                    f0, f1, (pairs, scores) = g0, g1, again
        return f0, f1, *self._timed_refine(f0, f1, pairs, scores, timings)

    def select(
        self, output: MatcherOutput, f0: CoffeeFeatures, f1: CoffeeFeatures
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`match`'s second half: the model's match rule on a matcher output, as numpy pairs."""
        ((pairs, scores),) = self.model.select_matches(output, f0, f1)
        # Rows of the padded batch -> positions among the valid keypoints.
        pos0, pos1 = f0.mask[0].cumsum(0) - 1, f1.mask[0].cumsum(0) - 1
        pairs = torch.stack([pos0[pairs[:, 0]], pos1[pairs[:, 1]]], 1)
        return pairs.cpu().numpy().astype(np.int64), scores.double().cpu().numpy()

    @staticmethod
    def matched_sites(
        f0: CoffeeFeatures, f1: CoffeeFeatures, pairs: np.ndarray
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], ...]:
        """Working-frame positions (L,2) and light directions (L,2) of both keypoints of each match (L,2)
        of :meth:`match` (positions among the valid keypoints): ``((p0, d0), (p1, d1))``."""
        out = []
        for f, column in ((f0, 0), (f1, 1)):  # positions among the valid keypoints -> padded rows
            index = torch.nonzero(f.mask[0]).squeeze(1)[torch.from_numpy(pairs[:, column]).to(f.mask.device)]
            out.append((f.keypoints[0][index], f.detections.directions[0][index]))
        return tuple(out)

    @torch.inference_mode()
    def match_points(self, f0: CoffeeFeatures, f1: CoffeeFeatures, pairs: np.ndarray) -> np.ndarray:
        """(L,2) float64 frame-1 positions, in the caller's pixels, of matches (L,2) of :meth:`match`.

        The matched keypoints of frame 1; with a :attr:`refiner`, each moved to where the refiner puts the
        surface point of its frame-0 partner (in the working frames, whose images the features carry).
        """
        return self.refinement(f0, f1, pairs)[0]

    @torch.inference_mode()
    def refine_matches(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, pairs: np.ndarray, scores: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rule's matches (:meth:`select`) as the pose solver gets them: ``(pairs, scores, points1)``.

        ``points1`` (L,2) are :meth:`match_points`. When the :attr:`refiner` has a confidence
        (``MatchRefiner.confidence_scale``), each score is multiplied by its confidence in the move it made
        (a match whose frame-1 keypoint it must move far is less often the truly corresponding keypoint),
        and the three are re-sorted best first. The set of matches is the rule's either way.
        """
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        if len(scores) != len(pairs):
            raise ValueError(f"got {len(pairs)} matches but {len(scores)} scores")
        points1, moves = self.refinement(f0, f1, pairs)
        if self.refiner is None or self.refiner.confidence_scale is None or len(pairs) == 0:
            return pairs, scores, points1
        scores = scores * self.refiner.confidence(torch.from_numpy(moves)).numpy()
        order = np.argsort(-scores, kind="stable")
        return pairs[order], scores[order], points1[order]

    @torch.inference_mode()
    def refinement(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, pairs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where the :attr:`refiner` puts matches (L,2) of :meth:`match`: ``(points1, moves)``.

        ``points1`` (L,2) float64 frame-1 positions in the caller's pixels (:meth:`match_points`);
        ``moves`` (L,2) float64 vectors each was moved by, in working-frame pixels (zeros without a
        refiner), which its confidence reads.
        """
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if self.refiner is None or len(pairs) == 0:
            return self.keypoints(f1)[pairs[:, 1]], np.zeros((len(pairs), 2))
        if f0.image is None or f1.image is None:
            raise ValueError("refining matches needs the features' working frames (CoffeeFeatures.image)")
        (p0, d0), (p1, d1) = self.matched_sites(f0, f1, pairs)
        moved = self.refiner.refine(f0.image, f1.image, p0, p1, d0, d1)
        points1 = f1.frame.to_image(moved[None])[0].double().cpu().numpy()
        return points1, (moved - p1).double().cpu().numpy()

    @staticmethod
    def keypoints(f: CoffeeFeatures) -> np.ndarray:
        """(N,2) float64 valid keypoints of a frame (batch of one) in the caller's pixels."""
        return f.image_keypoints[0][f.mask[0]].double().cpu().numpy()

    def pose_threshold(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, threshold_px: float | None = None
    ) -> float:
        """The pose solver's inlier threshold in the caller's pixels for this pair.

        ``threshold_px`` (default: :attr:`pose_threshold_px`) is in working-frame pixels, where the
        keypoints were localised; divided by the pair's mean working scale it is the same in input pixels.
        """
        thr = self.pose_threshold_px if threshold_px is None else float(threshold_px)
        scale = 0.5 * float(f0.frame.scale[0] + f1.frame.scale[0])
        return thr / scale

    def _pose_from(
        self, f0: CoffeeFeatures, f1: CoffeeFeatures, K0, K1, range_m: float | None, timings: dict[str, float]
    ) -> PoseEstimate:
        if not (f0.mask.any() and f1.mask.any()):
            n0, n1 = int(f0.mask.sum()), int(f1.mask.sum())
            kpts0, kpts1 = self.keypoints(f0), self.keypoints(f1)
            return _no_pose(f"no keypoints ({n0} in frame 0, {n1} in frame 1)", timings, kpts0, kpts1)
        f0, f1, pairs, scores, points1 = self.match_pair(f0, f1, timings)
        return self.pose_from_matches(f0, f1, pairs, scores, K0, K1, range_m, timings, points1)

    def pose_from_matches(
        self,
        f0: CoffeeFeatures,
        f1: CoffeeFeatures,
        pairs: np.ndarray,
        scores: np.ndarray,
        K0: ArrayLike,
        K1: ArrayLike,
        range_m: float | None = None,
        timings: dict[str, float] | None = None,
        points1: np.ndarray | None = None,
    ) -> PoseEstimate:
        """The pose solver on selected matches (:meth:`match`), in the caller's pixels and intrinsics.

        Args:
            f0, f1: the frames' features; pairs (L,2) and scores (L,) from :meth:`match`.
            K0, K1: (3,3) intrinsics of the caller's frames.
            range_m: see :meth:`relative_pose`.
            timings: stage times so far (``pose`` and ``total`` are added).
            points1: (L,2) frame-1 positions of the matches when already refined (:meth:`refine_matches`);
                None: :meth:`match_points` of them.
        """
        timings = {} if timings is None else timings
        kpts0, kpts1 = self.keypoints(f0), self.keypoints(f1)
        if len(pairs) < 5:
            return _no_pose(f"too few matches ({len(pairs)}, need 5)", timings, kpts0, kpts1, pairs, scores)
        t0 = time.perf_counter()
        if points1 is None:
            points1 = self.match_points(f0, f1, pairs)
            if self.refiner is not None:
                timings["refine"] = time.perf_counter() - t0
        elif len(points1) != len(pairs):
            raise ValueError(f"got {len(pairs)} matches but {len(points1)} frame-1 points")
        t1 = time.perf_counter()
        pose = estimate_relative_pose(
            kpts0[pairs[:, 0]],
            points1,
            np.asarray(K0, dtype=np.float64),
            np.asarray(K1, dtype=np.float64),
            method=self.pose_method,
            threshold_px=self.pose_threshold(f0, f1),
            range_m=range_m,
            refine=self.pose_refine,
            trials=self.pose_trials,
            min_inliers=self.pose_min_inliers,
        )
        timings["pose"] = time.perf_counter() - t1
        return _estimate(pose, timings, kpts0, kpts1, pairs, scores, points1)

    def _timed_extract(self, image, K, sun, timings: dict[str, float], key: str) -> CoffeeFeatures | str:
        t0 = time.perf_counter()
        try:
            feats = self.extract(image, K, sun)
        except ValueError as err:  # bad input or no body: a "no pose" result with the reason, never a crash
            return f"{key}: {err}"
        timings[key] = timings.get(key, 0.0) + time.perf_counter() - t0
        return feats

    def relative_pose(
        self,
        image0: ArrayLike,
        image1: ArrayLike,
        K: ArrayLike,
        sun0: ArrayLike,
        sun1: ArrayLike,
        K1: ArrayLike | None = None,
        range_m: float | None = None,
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

        Returns:
            A `PoseEstimate`; ``ok`` is False with a ``reason`` when no pose can be had (bad input, no body
            in a frame, no keypoints, too few matches, degenerate geometry).
        """
        K1 = K if K1 is None else K1
        timings: dict[str, float] = {}
        f0 = self._timed_extract(image0, K, sun0, timings, "extract0")
        if isinstance(f0, str):
            return _no_pose(f0, timings)
        f1 = self._timed_extract(image1, K1, sun1, timings, "extract1")
        if isinstance(f1, str):
            return _no_pose(f1, timings)
        return self._pose_from(f0, f1, K, K1, range_m, timings)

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
            feats = self._timed_extract(frame, K, sun, timings, "extract1")
            if prev is not None:
                if isinstance(prev, str) or isinstance(feats, str):
                    results.append(_no_pose(prev if isinstance(prev, str) else feats, timings))
                else:
                    r = None if ranges_m is None else ranges_m[i - 1]
                    results.append(self._pose_from(prev, feats, K, K, r, timings))
            prev = feats
        return results
