"""COFFEE behind the baselines' :class:`~coffee.eval.baselines.FeatureMethod` interface.

The adapter runs the three trained layers of a ``coffee.lit.module.CoffeeModule`` (detector, sparse
descriptor, matcher), loaded from a Lightning checkpoint, or randomly initialised for timing (timing does
not depend on the weights). Stages are exposed one by one (``detect``, ``describe``, ``match``) so that
``python -m coffee.bench pipeline`` can time each of them.

COFFEE has no Lowe ratio: its matcher scores every pair. Its matches are the mutual nearest neighbours
of the final log-assignment (dustbins left out), scored by their probability; ``match_threshold``
(default 0: keep them all and let the evaluation's threshold sweep decide) drops the weaker ones.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coffee.eval.baselines import FeatureMethod, Features, _as_image

__all__ = ["CoffeeMethod", "mutual_matches"]


def mutual_matches(log_assignment: torch.Tensor, threshold: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of one pair's log-assignment, scored by probability.

    Args:
        log_assignment: (N+1,M+1) log-scores with the dustbin row and column last.
        threshold: minimum probability kept (0 keeps every finite mutual pair).

    Returns:
        (L,2) int64 ``(i, j)`` and (L,) float64 probabilities.
    """
    if log_assignment.dim() != 2:
        raise ValueError(f"log_assignment must be (N+1, M+1), got {tuple(log_assignment.shape)}")
    s = log_assignment[:-1, :-1]
    if s.numel() == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    best0, j = s.max(1)
    i_of_j = s.max(0).indices
    i = torch.arange(s.shape[0], device=s.device)
    prob = best0.exp()
    keep = (i_of_j[j] == i) & torch.isfinite(best0) & (prob > threshold)
    pairs = torch.stack([i[keep], j[keep]], -1).cpu().numpy().astype(np.int64)
    return pairs, prob[keep].double().cpu().numpy()


class CoffeeMethod(FeatureMethod):
    """COFFEE's detector + descriptor + matcher as a :class:`FeatureMethod`.

    Args:
        checkpoint: a ``CoffeeModule`` Lightning checkpoint; None builds the module with random weights
            (``allow_random`` must then be True) or leaves the method unavailable.
        device: where it runs.
        match_threshold: minimum match probability (0 = all mutual nearest neighbours).
        module_kwargs: ``CoffeeModule`` keyword arguments for the random build (e.g. a small matcher).
        allow_random: accept no checkpoint (random weights; for timing and tests only).
        max_keypoints: override the detector's keypoint budget (None keeps the checkpoint's).
    """

    tunable = False

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        device: str | torch.device = "cpu",
        match_threshold: float = 0.0,
        module_kwargs: Mapping[str, Any] | None = None,
        allow_random: bool = False,
        max_keypoints: int | None = None,
    ) -> None:
        self.name = "COFFEE"
        self.ratio = float("nan")
        self.device = torch.device(device)
        self.match_threshold = float(match_threshold)
        self.random_weights = checkpoint is None
        self.module = None
        if checkpoint is not None and not Path(checkpoint).is_file():
            self.unavailable = f"unavailable: checkpoint {checkpoint} not found"
            return
        if checkpoint is None and not allow_random:
            self.unavailable = "unavailable: no checkpoint"
            return
        from coffee.lit.module import CoffeeModule

        if checkpoint is None:
            module = CoffeeModule(**dict(module_kwargs or {}))
        else:
            module = CoffeeModule.load_from_checkpoint(str(checkpoint), map_location="cpu")
        self.module = module.to(self.device).eval()
        if max_keypoints is not None and hasattr(self.module.detector, "max_keypoints"):
            self.module.detector.max_keypoints = int(max_keypoints)

    # ---- stages (tensors in, tensors out), timed one by one by the pipeline benchmark ---------------

    def _inputs(self, image, K, sun) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if K is None or sun is None:
            raise ValueError("COFFEE needs the intrinsics K (3,3) and the sun vector (3,) of each image")
        img = torch.from_numpy(_as_image(image))[None, None].to(self.device)
        K = torch.as_tensor(np.asarray(K, np.float32) if not isinstance(K, torch.Tensor) else K)
        sun = torch.as_tensor(np.asarray(sun, np.float32) if not isinstance(sun, torch.Tensor) else sun)
        return img, K.float().reshape(1, 3, 3).to(self.device), sun.float().reshape(1, 3).to(self.device)

    @torch.inference_mode()
    def detect(self, image: torch.Tensor, K: torch.Tensor, sun: torch.Tensor):
        """Shadow keypoints of (1,1,H,W) image with (1,3,3) K and (1,3) sun."""
        return self.module.detector(image, K, sun)

    @torch.inference_mode()
    def describe(self, kp, image_size: tuple[int, int]) -> torch.Tensor:
        """(1,N,256) descriptors of the detector's output."""
        return self.module.descriptor(kp.keypoints, kp.shadow_size, kp.mask, image_size)

    @torch.inference_mode()
    def match_tensors(self, kp0, kp1, desc0, desc1, size0, size1):
        """The matcher's output for two described keypoint sets."""
        wh0 = torch.tensor([[size0[1], size0[0]]], dtype=desc0.dtype, device=desc0.device)
        wh1 = torch.tensor([[size1[1], size1[0]]], dtype=desc1.dtype, device=desc1.device)
        return self.module.matcher(kp0.keypoints, kp1.keypoints, desc0, desc1, wh0, wh1, kp0.mask, kp1.mask)

    # ---- the FeatureMethod interface ---------------------------------------------------------------

    def detect_and_describe(self, image, K=None, sun=None) -> Features:
        if self.module is None:
            raise RuntimeError(f"COFFEE is {self.unavailable}")
        img, Kt, st = self._inputs(image, K, sun)
        size = tuple(img.shape[-2:])
        kp = self.detect(img, Kt, st)
        desc = self.describe(kp, size)
        keep = kp.mask[0]
        # The matcher sees the padded, batched form; the evaluator the valid rows only (best first).
        return Features(
            kp.keypoints[0][keep].double().cpu().numpy(),
            desc[0][keep].float().cpu().numpy(),
            kp.scores[0][keep].double().cpu().numpy(),
            extra={"kp": kp, "desc": desc, "size": size, "index": torch.nonzero(keep).squeeze(-1)},
        )

    def match(
        self, feats0: Features, feats1: Features, ratio: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        e0, e1 = feats0.extra, feats1.extra
        if len(feats0) == 0 or len(feats1) == 0:
            return np.zeros((0, 2), np.int64), np.zeros(0)
        out = self.match_tensors(e0["kp"], e1["kp"], e0["desc"], e1["desc"], e0["size"], e1["size"])
        pairs, scores = mutual_matches(out.log_assignment[0], self.match_threshold)
        # Padded rows come last in the detector's output, so indices of valid rows are unchanged, but map
        # through the index anyway in case a detector interleaves padding.
        pos0 = torch.full((e0["kp"].mask.shape[1],), -1, dtype=torch.long)
        pos0[e0["index"].cpu()] = torch.arange(len(e0["index"]))
        pos1 = torch.full((e1["kp"].mask.shape[1],), -1, dtype=torch.long)
        pos1[e1["index"].cpu()] = torch.arange(len(e1["index"]))
        if len(pairs) == 0:
            return pairs, scores
        i, j = pos0[pairs[:, 0]].numpy(), pos1[pairs[:, 1]].numpy()
        ok = (i >= 0) & (j >= 0)
        return np.stack([i[ok], j[ok]], 1).astype(np.int64), scores[ok]
