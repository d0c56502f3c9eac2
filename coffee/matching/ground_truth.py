"""Ground-truth correspondences from depth maps and the relative pose (the paper's matrix G).

A keypoint of view 0 is lifted with depth 0, moved by ``T_0to1``, projected into view 1 and checked
against depth 1 for occlusion; the nearest keypoint of view 1 within ``threshold`` pixels is its
candidate. The same runs from view 1 into view 0 with the inverse pose, and only mutual candidates are
matches. Labels follow glue-factory: ``j >= 0`` matched, ``-1`` unmatched (certainly no counterpart:
out of view, occluded, or no keypoint near its reprojection), ``-2`` unknown (ignored by the losses:
no valid depth, near a depth discontinuity, two keypoints within the threshold, an inconsistent
reprojection, or padding).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from coffee.checks import check_finite, check_same_batch, check_shape
from coffee.geometry.camera import check_intrinsics, project, transform_points, unproject

__all__ = ["GroundTruth", "GroundTruthMatcher", "ground_truth_matches", "reproject", "sample_depth"]

UNMATCHED = -1
IGNORE = -2
# Pixel centres are integers: an image of width W spans [-0.5, W - 0.5].
_HALF_PIXEL = 0.5


@dataclass
class GroundTruth:
    """Ground-truth correspondences of a batch of pairs.

    Attributes:
        matches0: (B,N) long, index into view 1, -1 unmatched, -2 unknown (ignore).
        matches1: (B,M) long, index into view 0, -1, -2.
        assignment: (B,N,M) bool, the paper's G (True for mutual matches only).
        projected0: (B,N,2) keypoints of view 0 reprojected into view 1 (NaN where depth is unknown).
        projected1: (B,M,2) keypoints of view 1 reprojected into view 0.
        reproj_error0: (B,N) pixel distance from ``projected0`` to the nearest keypoint of view 1
            (inf where there is none or the depth is unknown).
        reproj_error1: (B,M).
        visible0: (B,N) bool, the reprojection lands in view 1 on the visible surface.
        visible1: (B,M) bool.
    """

    matches0: torch.Tensor
    matches1: torch.Tensor
    assignment: torch.Tensor
    projected0: torch.Tensor
    projected1: torch.Tensor
    reproj_error0: torch.Tensor
    reproj_error1: torch.Tensor
    visible0: torch.Tensor
    visible1: torch.Tensor

    @property
    def num_matches(self) -> torch.Tensor:
        """(B,) number of ground-truth matches per pair."""
        return self.assignment.sum((-1, -2))


def _in_image(x: torch.Tensor, y: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Whether xy pixels lie on an (h, w) image, its border pixels' outer halves included."""
    return (x >= -_HALF_PIXEL) & (x <= w - _HALF_PIXEL) & (y >= -_HALF_PIXEL) & (y <= h - _HALF_PIXEL)


def sample_depth(
    depth: torch.Tensor, points: torch.Tensor, tolerance: float = 0.02, mode: str = "bilinear"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample a depth map at sub-pixel points, flagging samples that cannot be trusted.

    A sample is valid when the four pixels around the point all hold depth (> 0) and agree within
    ``tolerance`` (relative): where they disagree the point straddles a silhouette or an occluding edge
    and an interpolated depth would belong to neither surface.

    Args:
        depth: (B,1,H,W) camera z, 0 where there is no surface.
        points: (B,N,2) xy pixels; points outside [0, W-1] x [0, H-1] by more than half a pixel are invalid.
        tolerance: relative disagreement allowed between the four neighbours.
        mode: "bilinear" (interpolate the four) or "nearest" (the closest pixel).

    Returns:
        (B,N) depth (0 where invalid) and (B,N) bool validity.
    """
    check_shape(depth, ["B", "1", "H", "W"], "depth")
    check_shape(points, ["B", "N", "2"], "points")
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"mode must be 'bilinear' or 'nearest', got {mode!r}")
    b, _, h, w = depth.shape
    n = points.shape[1]
    if n == 0:
        return points.new_zeros((b, 0)), torch.zeros((b, 0), dtype=torch.bool, device=points.device)
    x, y = points[..., 0], points[..., 1]
    finite = torch.isfinite(x) & torch.isfinite(y)
    inside = finite & _in_image(x, y, h, w)
    # Within half a pixel of the border, use the border pixels (nearest-edge support).
    xc = x.nan_to_num(0.0).clamp(0, w - 1)
    yc = y.nan_to_num(0.0).clamp(0, h - 1)
    x0 = xc.floor().clamp(max=max(w - 2, 0))
    y0 = yc.floor().clamp(max=max(h - 2, 0))
    fx, fy = xc - x0, yc - y0
    x0l, y0l = x0.long(), y0.long()
    x1l, y1l = (x0l + 1).clamp(max=w - 1), (y0l + 1).clamp(max=h - 1)
    flat = depth.reshape(b, h * w).to(points.dtype)

    def at(yy: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
        return flat.gather(1, yy * w + xx)

    d00, d01, d10, d11 = at(y0l, x0l), at(y0l, x1l), at(y1l, x0l), at(y1l, x1l)
    corners = torch.stack([d00, d01, d10, d11], -1)
    dmin, dmax = corners.min(-1).values, corners.max(-1).values
    valid = inside & (dmin > 0) & (dmax <= dmin * (1 + tolerance))
    if mode == "bilinear":
        val = (d00 * (1 - fx) + d01 * fx) * (1 - fy) + (d10 * (1 - fx) + d11 * fx) * fy
    else:
        xn, yn = xc.round().long(), yc.round().long()
        val = at(yn, xn)
    return torch.where(valid, val, torch.zeros_like(val)), valid


def reproject(
    points: torch.Tensor,
    depth0: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    T_0to1: torch.Tensor,
    depth_tolerance: float = 0.02,
    sampling: str = "bilinear",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where points of view 0 land in view 1: lift with view 0's depth, move by ``T_0to1``, project.

    The one depth reprojection of the project (ground truth, pixel errors): depth is read by
    :func:`sample_depth`, so points at a silhouette or an occluding edge have none.

    Args:
        points: (B,N,2) xy pixels in view 0.
        depth0: (B,1,H,W) camera z of view 0, 0 where there is no surface.
        K0, K1: (B,3,3) intrinsics.
        T_0to1: (B,4,4) pose, ``X1 = R @ X0 + t``.
        depth_tolerance, sampling: as in :func:`sample_depth`.

    Returns:
        (B,N,2) xy pixels in view 1, (B,N) their depth in camera 1, and (B,N) bool: view 0's depth is valid
        (where it is not, the projection is meaningless).
    """
    z0, valid = sample_depth(depth0, points, depth_tolerance, sampling)
    p01, z01 = project(transform_points(T_0to1, unproject(points, z0, K0)), K1)
    return p01, z01, valid


def _one_way(
    kpts0, kpts1, depth0, depth1, K0, K1, T, mask0, mask1, threshold, ignore_threshold, tol, mode, margin
):
    """Candidates of view 0 in view 1: (B,N) index / -1 / -2, projections, errors, visibility."""
    b, n, m = kpts0.shape[0], kpts0.shape[1], kpts1.shape[1]
    h1, w1 = depth1.shape[-2:]
    p01, z01, ok0 = reproject(kpts0, depth0, K0, K1, T, tol, mode)
    in_front = z01 > 0
    x, y = p01[..., 0], p01[..., 1]
    in_view = in_front & _in_image(x, y, h1, w1)
    z1, ok1 = sample_depth(depth1, torch.where(in_view[..., None], p01, torch.zeros_like(p01)), tol, mode)
    occluded = in_view & ok1 & (z01 > z1 * (1 + tol))
    visible = in_view & ok1 & ((z01 - z1).abs() <= z1 * tol)
    # In view but on background, at an edge, or in front of the visible surface: cannot be decided.
    undecided = in_view & ~visible & ~occluded

    if m > 0:
        dist = torch.cdist(p01, kpts1)
        dist = dist.masked_fill(~mask1[:, None, :], float("inf"))
        k = min(2, m)
        near = dist.topk(k, dim=-1, largest=False)
        d1st, j1st = near.values[..., 0], near.indices[..., 0]
        d2nd = near.values[..., 1] if k > 1 else torch.full_like(d1st, float("inf"))
    else:
        d1st = p01.new_full((b, n), float("inf"))
        d2nd = d1st
        j1st = torch.zeros((b, n), dtype=torch.long, device=kpts0.device)
    band = threshold if ignore_threshold is None else max(ignore_threshold, threshold)

    lab = torch.full((b, n), UNMATCHED, dtype=torch.long, device=kpts0.device)
    hit = visible & (d1st <= threshold)
    lab = torch.where(hit, j1st, lab)
    # Shadow keypoints lie on curves about a pixel apart, so a second keypoint within reach is the rule, not
    # the exception: only a near tie between the two nearest is ambiguous; otherwise the nearest counts.
    lab = torch.where(visible & (d2nd <= band) & (d2nd - d1st <= margin), IGNORE, lab)
    lab = torch.where(visible & ~hit & (d1st <= band), IGNORE, lab)  # in the ignore band
    lab = torch.where(~ok0 | undecided | ~mask0, IGNORE, lab)
    err = torch.where(ok0 & in_front, d1st, torch.full_like(d1st, float("inf")))
    proj = torch.where(ok0[..., None], p01, torch.full_like(p01, float("nan")))
    return lab, proj, err, visible & ok0 & mask0


def ground_truth_matches(
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    depth0: torch.Tensor,
    depth1: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    T_0to1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
    threshold: float = 1.0,
    depth_tolerance: float = 0.02,
    ignore_threshold: float | None = None,
    sampling: str = "bilinear",
    ambiguity_margin: float = 0.25,
) -> GroundTruth:
    """Ground-truth matches between two keypoint sets from depth and the relative pose.

    Args:
        kpts0: (B,N,2) xy pixels in view 0.
        kpts1: (B,M,2) xy pixels in view 1.
        depth0: (B,1,H,W) camera z of view 0, 0 where there is no surface.
        depth1: (B,1,H',W') camera z of view 1.
        K0: (B,3,3) intrinsics of view 0.
        K1: (B,3,3) intrinsics of view 1.
        T_0to1: (B,4,4) pose, ``X1 = R @ X0 + t``.
        mask0: (B,N) bool, False for padding (labelled -2), or None.
        mask1: (B,M) bool, or None.
        threshold: reprojection distance in pixels under which two keypoints correspond (the paper: 1).
        depth_tolerance: relative depth tolerance of the occlusion test and of the discontinuity test
            in :func:`sample_depth`.
        ignore_threshold: if set (> threshold), a nearest keypoint between ``threshold`` and this
            distance gives -2 instead of -1 (glue-factory's ignore band); None: no band (the paper).
        sampling: depth interpolation, "bilinear" or "nearest".
        ambiguity_margin: a reprojection whose second-nearest keypoint is also within ``threshold`` and no
            more than this many pixels farther than the nearest is ambiguous (-2); a clear nearest
            neighbour is kept (the authors' unique nearest neighbour). ``>= threshold``: any second
            keypoint within ``threshold`` makes it ambiguous.

    Returns:
        :class:`GroundTruth`.
    """
    b = _check_inputs(kpts0, kpts1, depth0, depth1, K0, K1, T_0to1, threshold, ambiguity_margin)
    n, m = kpts0.shape[1], kpts1.shape[1]
    mask0 = _mask_or_all(mask0, b, n, kpts0.device, "mask0")
    mask1 = _mask_or_all(mask1, b, m, kpts0.device, "mask1")
    dt = kpts0.dtype if kpts0.is_floating_point() else torch.float32
    kpts0, kpts1 = kpts0.to(dt), kpts1.to(dt)
    K0, K1, T = K0.to(dt), K1.to(dt), T_0to1.to(dt)
    T_inv = torch.linalg.inv(T)

    with torch.no_grad():
        args = (threshold, ignore_threshold, depth_tolerance, sampling, ambiguity_margin)
        f0, p0, e0, v0 = _one_way(kpts0, kpts1, depth0, depth1, K0, K1, T, mask0, mask1, *args)
        f1, p1, e1, v1 = _one_way(kpts1, kpts0, depth1, depth0, K1, K0, T_inv, mask1, mask0, *args)
        m0, m1, assignment = _mutual(f0, f1, mask0, mask1)
    return GroundTruth(
        matches0=m0,
        matches1=m1,
        assignment=assignment,
        projected0=p0,
        projected1=p1,
        reproj_error0=e0,
        reproj_error1=e1,
        visible0=v0,
        visible1=v1,
    )


def _check_inputs(kpts0, kpts1, depth0, depth1, K0, K1, T_0to1, threshold, ambiguity_margin) -> int:
    """Shapes, intrinsics, a finite pose, one batch size (returned) and the thresholds' ranges."""
    check_shape(kpts0, ["B", "N", "2"], "kpts0")
    check_shape(kpts1, ["B", "M", "2"], "kpts1")
    check_shape(depth0, ["B", "1", "H", "W"], "depth0")
    check_shape(depth1, ["B", "1", "H", "W"], "depth1")
    check_shape(T_0to1, ["B", "4", "4"], "T_0to1")
    check_intrinsics(K0, "K0")
    check_intrinsics(K1, "K1")
    check_finite(T_0to1, "T_0to1")
    b = check_same_batch(
        ("kpts0", kpts0), ("kpts1", kpts1), ("depth0", depth0), ("depth1", depth1),
        ("K0", K0), ("K1", K1), ("T_0to1", T_0to1),
    )  # fmt: skip
    if threshold <= 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    if ambiguity_margin < 0:
        raise ValueError(f"ambiguity_margin must be non-negative, got {ambiguity_margin}")
    return b


def _mask_or_all(mask: torch.Tensor | None, b: int, n: int, device: torch.device, name: str) -> torch.Tensor:
    """(b,n) bool ``mask`` (checked), or all True when None."""
    if mask is None:
        return torch.ones((b, n), dtype=torch.bool, device=device)
    check_shape(mask, [str(b), str(n)], name)
    return mask.bool()


def _mutual(
    f0: torch.Tensor, f1: torch.Tensor, mask0: torch.Tensor, mask1: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mutual candidates of both ways -> labels (B,N), (B,M) and the (B,N,M) bool assignment.

    ``f0`` (B,N) and ``f1`` (B,M) are the one-way labels of :func:`_one_way`.
    """
    (b, n), m = f0.shape, f1.shape[1]
    dev = f0.device
    # Mutual: i -> j and j -> i.
    back0 = f1.gather(1, f0.clamp(min=0)) if m > 0 else torch.full_like(f0, UNMATCHED)
    mutual0 = (f0 >= 0) & (back0 == torch.arange(n, device=dev)[None])
    assignment = torch.zeros((b, n, m), dtype=torch.bool, device=dev)
    if n > 0 and m > 0:
        assignment.scatter_(2, f0.clamp(min=0)[..., None], mutual0[..., None])
    matched0, matched1 = assignment.any(2), assignment.any(1)

    # A candidate that is not confirmed the other way round is inconsistent: ignore both ends.
    claimed0 = torch.zeros((b, n), dtype=torch.bool, device=dev)  # some j points at i, unconfirmed
    claimed1 = torch.zeros((b, m), dtype=torch.bool, device=dev)
    if n > 0 and m > 0:
        claimed0 = _claimed(f1, matched1, n)
        claimed1 = _claimed(f0, matched0, m)
    m0 = f0  # where matched, f0 is the mutual partner
    m0 = torch.where(~matched0 & ((f0 >= 0) | claimed0), IGNORE, m0)
    m1 = f1
    m1 = torch.where(~matched1 & ((f1 >= 0) | claimed1), IGNORE, m1)
    m0 = torch.where(mask0, m0, IGNORE)
    m1 = torch.where(mask1, m1, IGNORE)
    return m0, m1, assignment


def _claimed(f_other: torch.Tensor, matched_other: torch.Tensor, size: int) -> torch.Tensor:
    """(B,size) bool: some point of the other view has this one as an unconfirmed candidate."""
    b = f_other.shape[0]
    src = ((f_other >= 0) & ~matched_other).to(torch.int64)
    out = torch.zeros((b, size), dtype=torch.int64, device=f_other.device)
    out.scatter_add_(1, f_other.clamp(min=0), src)
    return out > 0


class GroundTruthMatcher(nn.Module):
    """Module twin of :func:`ground_truth_matches`, holding its thresholds."""

    def __init__(
        self,
        threshold: float = 1.0,
        depth_tolerance: float = 0.02,
        ignore_threshold: float | None = None,
        sampling: str = "bilinear",
        ambiguity_margin: float = 0.25,
    ) -> None:
        super().__init__()
        self.ambiguity_margin = ambiguity_margin
        self.threshold = threshold
        self.depth_tolerance = depth_tolerance
        self.ignore_threshold = ignore_threshold
        self.sampling = sampling

    def forward(self, kpts0, kpts1, depth0, depth1, K0, K1, T_0to1, mask0=None, mask1=None) -> GroundTruth:
        """See :func:`ground_truth_matches`."""
        return ground_truth_matches(
            kpts0, kpts1, depth0, depth1, K0, K1, T_0to1, mask0, mask1,
            threshold=self.threshold, depth_tolerance=self.depth_tolerance,
            ignore_threshold=self.ignore_threshold, sampling=self.sampling,
            ambiguity_margin=self.ambiguity_margin,
        )  # fmt: skip
