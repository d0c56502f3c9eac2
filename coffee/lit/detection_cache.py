"""``DetectionCache``: what a frozen detector gives each training pair, computed once per run.

While the detector is frozen (the paper trains descriptor and matcher only), its keypoints, shadow sizes,
scores and light directions for a pair never change, nor the edge sites of a descriptor with edge
support, and neither do the ground-truth correspondences between them: all are pure functions of the
pair's frames. Caching them per pair (keyed by the split and the sample's ``index``) takes the detector
and the ground truth out of every epoch but the first. Pairs are stored without their padding and padded
again for whichever batch they land in; a pair's rows are the same whatever batch it is in, because the
detector and the ground truth treat the samples of a batch independently (tests/lit/test_detection_cache.py
checks it against the uncached pass).

The cache lives in the process's memory (mostly the dense (n, m) assignment: about 70 kB a pair at
220 keypoints a frame, some 90 MB for the 1280 reference pairs) and dies with it; it is never written
into a checkpoint, so a resumed run starts with an empty cache and refills it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch

from coffee.feature.shadow import ShadowKeypoints
from coffee.matching.ground_truth import IGNORE, GroundTruth

__all__ = ["CachedPair", "DetectionCache", "pad_detections", "pad_ground_truth"]

# What a padding row holds in each GroundTruth field (as ground_truth_matches leaves it).
_GT_FILL: dict[str, float | int | bool] = {
    "matches0": IGNORE,
    "matches1": IGNORE,
    "projected0": float("nan"),
    "projected1": float("nan"),
    "reproj_error0": float("inf"),
    "reproj_error1": float("inf"),
    "visible0": False,
    "visible1": False,
}


@dataclass
class CachedPair:
    """One pair's detections (unpadded, batch of one) and their ground truth, (1,n) / (1,n,m) rows, and
    the frames' edge sites when the descriptor convolves over them (else None); ``lookup`` returns a
    batch's, padded, in the same form."""

    detections0: ShadowKeypoints
    detections1: ShadowKeypoints
    ground_truth: GroundTruth
    support0: ShadowKeypoints | None = None
    support1: ShadowKeypoints | None = None


def _unpad_detections(d: ShadowKeypoints, b: int) -> ShadowKeypoints:
    n = int(d.mask[b].sum())  # padding rows come last (the detector sorts them there)

    def rows(name: str) -> torch.Tensor | None:
        x = getattr(d, name)
        if x is None:
            return None
        return (x[b : b + 1] if name in ShadowKeypoints.PER_FRAME else x[b : b + 1, :n]).detach().clone()

    return ShadowKeypoints(**{f.name: rows(f.name) for f in fields(ShadowKeypoints)})


def _unpad_ground_truth(gt: GroundTruth, b: int, n: int, m: int) -> GroundTruth:
    # Fields of view 1 end in "1"; the assignment is (B,N,M).
    rows = {
        f.name: getattr(gt, f.name)[b : b + 1, : m if f.name.endswith("1") else n]
        for f in fields(GroundTruth)
    }
    rows["assignment"] = rows["assignment"][..., :m]
    return GroundTruth(**{k: v.clone() for k, v in rows.items()})


def _pad_rows(tensors: Sequence[torch.Tensor], fill: float | int | bool) -> torch.Tensor:
    """(1,n_i,...) tensors -> (B,max n_i,...), padded with ``fill``."""
    size = max(t.shape[1] for t in tensors)
    first = tensors[0]
    out = first.new_full((len(tensors), size, *first.shape[2:]), fill)
    for i, t in enumerate(tensors):
        out[i, : t.shape[1]] = t[0]
    return out


def pad_detections(items: Sequence[ShadowKeypoints]) -> ShadowKeypoints:
    """Stack single-frame detections (each (1,n_i,...)) into one padded batch, padding rows last.

    Padding rows are zero and masked out, as the detector leaves them.
    """
    if not items:
        raise ValueError("pad_detections needs at least one set of detections")

    def stack(name: str) -> torch.Tensor | None:
        values = [getattr(d, name) for d in items]
        if name in ShadowKeypoints.PER_FRAME:
            return None if any(v is None for v in values) else torch.cat(values)
        return _pad_rows(values, False if name == "mask" else 0)

    return ShadowKeypoints(**{f.name: stack(f.name) for f in fields(ShadowKeypoints)})


def pad_ground_truth(items: Sequence[GroundTruth]) -> GroundTruth:
    """Stack single-pair ground truths (each (1,n_i) / (1,n_i,m_i)) into one padded batch."""
    if not items:
        raise ValueError("pad_ground_truth needs at least one ground truth")
    out = {name: _pad_rows([getattr(g, name) for g in items], fill) for name, fill in _GT_FILL.items()}
    n, m = out["matches0"].shape[1], out["matches1"].shape[1]
    assignment = items[0].assignment.new_zeros((len(items), n, m))
    for i, g in enumerate(items):
        assignment[i, : g.assignment.shape[1], : g.assignment.shape[2]] = g.assignment[0]
    return GroundTruth(assignment=assignment, **out)


class DetectionCache:
    """Per-pair detections and ground truth of a frozen detector, keyed by ``(split, index)``.

    ``lookup`` answers for a whole batch or not at all (one missing pair means the batch is computed and
    then ``store``-d), so that a batch always runs either the detector on every frame or on none.
    """

    def __init__(self) -> None:
        self._pairs: dict[tuple[str, int], CachedPair] = {}

    def __len__(self) -> int:
        return len(self._pairs)

    def clear(self) -> None:
        self._pairs.clear()

    def lookup(self, split: str, indices: Sequence[int]) -> CachedPair | None:
        """The padded detections of both frames and the ground truth of a batch, or None if any is missing."""
        pairs = [self._pairs.get((split, int(i))) for i in indices]
        if not pairs or any(p is None for p in pairs):
            return None

        def support(name: str) -> ShadowKeypoints | None:
            items = [getattr(p, name) for p in pairs]
            return None if any(s is None for s in items) else pad_detections(items)

        return CachedPair(
            pad_detections([p.detections0 for p in pairs]),
            pad_detections([p.detections1 for p in pairs]),
            pad_ground_truth([p.ground_truth for p in pairs]),
            support("support0"),
            support("support1"),
        )

    def store(
        self,
        split: str,
        indices: Sequence[int],
        detections0: ShadowKeypoints,
        detections1: ShadowKeypoints,
        ground_truth: GroundTruth,
        support0: ShadowKeypoints | None = None,
        support1: ShadowKeypoints | None = None,
    ) -> None:
        """Keep each pair of a computed batch, without its padding (tensors detached)."""
        for b, index in enumerate(indices):
            d0, d1 = _unpad_detections(detections0, b), _unpad_detections(detections1, b)
            gt = _unpad_ground_truth(ground_truth, b, d0.mask.shape[1], d1.mask.shape[1])
            s0, s1 = (None if s is None else _unpad_detections(s, b) for s in (support0, support1))
            self._pairs[(split, int(index))] = CachedPair(d0, d1, gt, s0, s1)
