"""The sun-aware shadow keypoint detector (paper, "Keypoint Detection").

Walking along the image direction in which light travels (:func:`coffee.geometry.light_direction`), a drop
from lit to dark (a *negative* edge) is where geometry starts to cast a shadow: that point belongs to the
body and is a keypoint. The next rise (a *positive* edge) is the shadow's far end, which moves with the sun
and is never a keypoint; its distance from the keypoint, the shadow size, is the keypoint's feature.

Pipeline (selection is discrete, every value is differentiable w.r.t. the image):

1. Gaussian smoothing (learnable ``sigma``) and central-difference gradients.
2. Candidates: pixels whose directional derivative along the light is below ``-edge_threshold``, that are
   maxima of that response along the ray (non-max suppression at +-1 px along the ray) and whose lit side
   (``lit_distance`` px back along the ray) is brighter than ``lit_threshold``, so that dark-to-darker
   noise inside shadows is ignored. Then a 2D non-max suppression over ``nms_radius`` px keeps one
   keypoint per stretch of a casting edge: without it the edge's pixels are keypoints a pixel apart, and
   a 1 px correspondence between two views becomes ambiguous (the paper's ground truth cannot tell them
   apart: on rendered 256 px pairs about half of the keypoints have no unique counterpart at radius 0,
   about a fifth at radius 1, the default). The ``max_keypoints`` strongest are kept.
3. For the kept sites only: sub-pixel refinement along the ray (parabola through the response at -1, 0,
   +1 px), the soft score ``sigmoid((r - edge_threshold) / temperature) * sigmoid((lit - lit_threshold) /
   lit_temperature)``, and a march of at most ``max_shadow_length`` px along the ray to the first positive
   edge, where the smoothed brightness rises back through the level halfway between the lit side and the
   shadow (linear interpolation between march samples): the shadow size in pixels, capped at
   ``max_shadow_length`` when no positive edge is found inside the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from coffee.checks import check_same_batch, check_shape
from coffee.geometry.camera import check_intrinsics
from coffee.geometry.light import check_sun, light_direction_at

__all__ = ["ShadowKeypointDetector", "ShadowKeypoints", "detect_shadow_keypoints"]

Scalar = float | torch.Tensor

# Image values may leave [0, 1] by rounding (a converted or resampled image): tolerated up to this much.
_RANGE_TOLERANCE = 1e-6
# A learnable ``sigma`` must stay positive (the kernel divides by it); at 0.25 px the 3-tap kernel's side
# weights are 3e-4 of its centre, no smoothing at all, so nothing smaller is of use.
_MIN_SIGMA = 0.25
# The Gaussian kernel is cut at this many sigmas: the tails beyond hold 0.27 % of its weight.
_KERNEL_SIGMAS = 3.0
# The parabola through the response at -1, 0, +1 px must open downwards (a peak); a flat or convex triple
# gets this curvature instead of a division by zero (its offset then clamps to +-0.5 px).
_MAX_CURVATURE = -1e-9
# Rounds of the parallel greedy NMS between two (synchronising) checks for undecided candidates.
_NMS_ROUNDS_PER_CHECK = 4
# March samples read bilinearly, in the gather that reads the lit side and the shadow (the first pass of
# :func:`_march`, where most shadows end); the rest of the march reads the nearest pixel.
_NEAR_SAMPLES = 16
# Learnable temperatures must stay positive: the score divides by them.
_MIN_TEMPERATURE = 1e-6
# Division guard of the interpolation between the two march samples around the far end (their difference
# is positive at a rise; a flat pair clamps the fraction instead).
_MIN_RISE = 1e-12


@dataclass
class ShadowKeypoints:
    """Detected shadow-casting keypoints, best first, padded across the batch.

    Attributes:
        keypoints: (B,N,2) xy pixels (origin at the top-left pixel centre), sub-pixel along the ray.
        shadow_size: (B,N) pixels from the keypoint to the shadow's far end (raw, not encoded).
        scores: (B,N) soft scores in (0, 1).
        mask: (B,N) bool, False on padding rows (whose other fields are zero).
        directions: (B,N,2) unit image direction in which light travels at each keypoint's site (the ray
            the detector walked): a repeatable orientation for describing the keypoint, since it turns
            with the camera and the sun, not with the image axes. Zero on padding rows.
        edge_threshold: (B,) the edge threshold each frame was detected at (a keypoint floor's fallback
            threshold for the frames it detected again), detached; None when the keypoints were not found
            by the detector (built by hand).
    """

    keypoints: torch.Tensor
    shadow_size: torch.Tensor
    scores: torch.Tensor
    mask: torch.Tensor
    directions: torch.Tensor
    edge_threshold: torch.Tensor | None = None

    # The fields with one value per frame; every other field has one row per keypoint.
    PER_FRAME: ClassVar[tuple[str, ...]] = ("edge_threshold",)

    def to(self, *args, **kwargs) -> ShadowKeypoints:
        """Move/cast every field like ``Tensor.to`` (the mask stays bool)."""
        kp = self.keypoints.to(*args, **kwargs)
        return ShadowKeypoints(
            kp,
            self.shadow_size.to(*args, **kwargs),
            self.scores.to(*args, **kwargs),
            self.mask.to(device=kp.device),
            self.directions.to(*args, **kwargs),
            None if self.edge_threshold is None else self.edge_threshold.to(*args, **kwargs),
        )


def _check_image(image: torch.Tensor) -> None:
    check_shape(image, ["B", "1", "H", "W"], "image")
    if not image.is_floating_point():
        raise ValueError(f"image must be a float tensor in [0, 1], got dtype {image.dtype}")
    if image.shape[-2] < 4 or image.shape[-1] < 4:
        raise ValueError(f"image must be at least 4x4 pixels, got {tuple(image.shape[-2:])}")
    # One pass: NaN and inf show in the extremes.
    lo, hi = (float(v) for v in torch.aminmax(image.detach()))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("image contains NaN or infinite values")
    if lo < -_RANGE_TOLERANCE or hi > 1 + _RANGE_TOLERANCE:
        raise ValueError(f"image values must lie in [0, 1], got range [{lo:.4g}, {hi:.4g}]")


def _as_tensor(x: Scalar, like: torch.Tensor) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=like.device, dtype=like.dtype).reshape(())
    return torch.tensor(float(x), device=like.device, dtype=like.dtype)


def _kernel_radius(sigma: torch.Tensor) -> tuple[torch.Tensor, int]:
    """The clamped smoothing scale (0-dim) and the radius in pixels at which its kernel is cut."""
    sigma = sigma.clamp(min=_MIN_SIGMA)
    return sigma, max(1, math.ceil(_KERNEL_SIGMAS * float(sigma.detach())))


def _gaussian_blur(image: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of (B,1,H,W), differentiable w.r.t. ``sigma`` (a 0-dim tensor).

    Written as a weighted sum of shifted slices, not ``kornia.filters.gaussian_blur2d`` (same kernel,
    replicate border; the same values on rendered frames): a single channel gains nothing from
    ``conv2d``'s channel-blocked kernels. Whole detections with kornia's blur took 1.18x as long at 512 px
    (two runs) and 1.06x to 1.21x at 1024 px, one thread on a shared 2-core x86_64 CPU, from
    ``python -m coffee.bench detector --sizes 512 1024 --filters own kornia-blur`` (it prints both).
    """
    sigma, radius = _kernel_radius(sigma)
    x = torch.arange(-radius, radius + 1, device=image.device, dtype=image.dtype)
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    w = w / w.sum()
    W, H = image.shape[-1], image.shape[-2]
    w = w.unbind()
    # Replicate padding: a lit border must not look like an edge. One pad on both axes: the horizontal
    # pass over the padded rows is the vertical padding of its own result, so no second pad is needed.
    p = F.pad(image, (radius, radius, radius, radius), mode="replicate")
    out = p[..., :W] * w[0]
    for i in range(1, 2 * radius + 1):
        out = out.addcmul_(p[..., i : i + W], w[i])
    p = out
    out = p[..., :H, :] * w[0]
    for i in range(1, 2 * radius + 1):
        out = out.addcmul_(p[..., i : i + H, :], w[i])
    return out


def _differences(smooth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Twice the central differences of (B,1,H,W) along x and y, one-sided at the borders, flattened.

    The factor 1/2 of the gradient is applied to the few values read back (exact in floating point), not
    to the whole image, and the two maps stay apart: a stacked (B*H*W, 2) map would cost two more passes.
    Hand-written rather than ``kornia.filters.spatial_gradient(mode="diff", normalized=False)``, which gives
    the same values bit for bit but made whole detections 1.23x as long at 512 px and 3.0x to 3.5x at
    1024 px (one thread on a shared 2-core x86_64 CPU; ``python -m coffee.bench detector --sizes 512 1024
    --filters own kornia-diff``).
    """
    p = F.pad(smooth, (1, 1, 1, 1), mode="replicate")
    dx = p[..., 1:-1, 2:] - p[..., 1:-1, :-2]
    dy = p[..., 2:, 1:-1] - p[..., :-2, 1:-1]
    return dx.reshape(-1), dy.reshape(-1)


def _corners(
    b: torch.Tensor, pts: torch.Tensor, H: int, W: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bilinear footprint of (…,2) xy points of batch ``b`` (…,), clamped to the image.

    Returns (4,…) linear pixel indices (top-left, top-right, bottom-left, bottom-right) and the (…,) x and
    y weights of the right and bottom pixels; see :func:`_lerp`. Corners come first so that each
    corner's values are contiguous in memory for the blend.
    """
    x = pts[..., 0].clamp(0, W - 1)
    y = pts[..., 1].clamp(0, H - 1)
    x0 = x.detach().floor().clamp_(max=W - 2)
    y0 = y.detach().floor().clamp_(max=H - 2)
    i00 = torch.add(x0.long(), y0.long(), alpha=W).add_(b, alpha=H * W)
    step = torch.tensor([0, 1, W, W + 1], device=pts.device).view(4, *([1] * i00.dim()))
    return i00 + step, x - x0, y - y0


def _lerp(v: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor) -> torch.Tensor:
    """Bilinear blend of (4,…) corner values (order of :func:`_corners`) with weights broadcastable to (…)."""
    v = v.unflatten(0, (2, 2))  # (top, bottom) x (left, right)
    rows = v[:, 0] * (1 - wx) + v[:, 1] * wx
    return rows[0] * (1 - wy) + rows[1] * wy


def _sample(flat: torch.Tensor, b: torch.Tensor, pts: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Bilinear samples of a map stored as ``flat`` (B*H*W,) at (…,2) xy points of batch ``b`` (…,).

    One gather for the four corners of every point (backward: one ``index_add``); returns (…).
    """
    idx, wx, wy = _corners(b, pts, H, W)
    return _lerp(flat.index_select(0, idx.reshape(-1)).view(idx.shape), wx, wy)


def _sample_nearest(flat: torch.Tensor, b: torch.Tensor, pts: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Nearest-pixel samples of ``flat`` (B*H*W,) at (…,2) xy points: for the discrete choices only."""
    x = pts[..., 0].round().clamp_(0, W - 1).long()
    y = pts[..., 1].round().clamp_(0, H - 1).long()
    return flat[torch.add(x, y, alpha=W).add_(b, alpha=H * W)]


def _parabola_offset(minus: torch.Tensor, centre: torch.Tensor, plus: torch.Tensor) -> torch.Tensor:
    """Sub-sample offset of a peak through three equally spaced samples, in [-0.5, 0.5]."""
    den = (minus - 2 * centre + plus).clamp(max=_MAX_CURVATURE)
    return (0.5 * (minus - plus) / den).clamp(-0.5, 0.5)


@torch.no_grad()
def _greedy_nms(
    b: torch.Tensor, x: torch.Tensor, y: torch.Tensor, r: torch.Tensor, B: int, H: int, W: int, radius: int
) -> torch.Tensor:
    """Greedy 2D non-max suppression of sparse candidates -> (M,) bool keep.

    Candidates are given by (M,) batch indices ``b``, integer pixel coordinates ``x``, ``y`` and responses
    ``r``. Same result as visiting them strongest first and dropping every one within a square window of
    ``radius`` px of one already kept, computed in parallel rounds: with states kept = 1, undecided = 0
    and dropped = -1, a candidate's next state is minus the largest state among its stronger window
    neighbours (kept once all of them are dropped, dropped once one is kept). States only ever go from
    undecided to final, and the strongest undecided candidate is decided in the next round, so the rounds
    stop once none is undecided. A single max-pool pass would instead keep one point per monotone stretch
    of an edge.
    """
    M = r.numel()
    device = r.device
    # Candidate ids on a grid with a ``radius`` border, so that window neighbours off the image need no
    # bounds test. Only the cells that are read are written (M: no candidate there; then the ids), not
    # the whole grid.
    Hp, Wp = H + 2 * radius, W + 2 * radius
    at = torch.add(x + radius, y + radius, alpha=Wp).add_(b, alpha=Hp * Wp)
    window = [oy * Wp + ox for oy in range(-radius, radius + 1) for ox in range(-radius, radius + 1)]
    window.remove(0)
    around = at + torch.tensor(window, device=device).unsqueeze(1)  # (K,M), K = window - 1
    ids = torch.empty(B * Hp * Wp, dtype=torch.int32, device=device)
    ids[around] = M
    ids[at] = torch.arange(M, dtype=torch.int32, device=device)
    nb = ids.take(around).long()
    # Only stronger neighbours matter (strength order, ties to the lower index): keep just those.
    r_nb = torch.cat([r, r.new_full((1,), -math.inf)]).take(nb)
    lower = nb < torch.arange(M, device=device)
    nb = torch.where((r_nb > r) | ((r_nb == r) & lower), nb, M)
    state = torch.zeros(M + 1, dtype=torch.int8, device=device)
    state[M] = -1  # padding counts as a dropped neighbour
    decided = state[:M]
    while True:
        for _ in range(_NMS_ROUNDS_PER_CHECK):  # extra rounds change nothing
            torch.amax(state.take(nb), 0, out=decided).neg_()
        if not bool((decided == 0).any()):
            return decided == 1


def _nonzero_above(x: torch.Tensor, thr: float, block: int = 64) -> torch.Tensor:
    """Ascending indices where the flat ``x`` exceeds ``thr``: ``(x > thr).nonzero()``, often faster.

    A full-size comparison and ``nonzero`` cost as much as several passes of a maximum over blocks of
    ``block`` values; where few blocks hold a candidate (edges are sparse), only those blocks are compared.
    NaN compares false either way.
    """
    nb = x.numel() // block
    head = x[: nb * block].view(nb, block)
    blocks = (head.amax(1) > thr).nonzero().squeeze(1)
    if 2 * blocks.numel() > nb:  # busy image: the plain pass is cheaper
        return (x > thr).nonzero().squeeze(1)
    k, j = (head.index_select(0, blocks) > thr).nonzero().unbind(1)
    idx = blocks.index_select(0, k) * block + j
    tail = (x[nb * block :] > thr).nonzero().squeeze(1) + nb * block
    return torch.cat([idx, tail]) if tail.numel() > 0 else idx


@torch.no_grad()
def _select_sites(
    diff: tuple[torch.Tensor, torch.Tensor],
    smooth_flat: torch.Tensor,
    v_h: torch.Tensor,
    thr: float,
    lit_thr: float,
    lit_distance: float,
    max_keypoints: int,
    nms_radius: int,
    shape: tuple[int, int, int],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Discrete choice of keypoint pixels, strongest first.

    Returns (B,N) linear pixel indices, (B,N) validity and (B,N,2) the unit light direction there.
    """
    B, H, W = shape
    device, dtype = smooth_flat.device, smooth_flat.dtype
    v = v_h.to(dtype).view(B, 3, 1, 1)
    # Response r = -(grad . d) on the whole image, d from the vanishing point, in few passes: the light
    # direction's x part varies along rows only and its y part along columns only, so only its norm is a
    # 2-D map; the gradient's factor 1/2 goes into the divisor (a power of two: the same values as with
    # the gradient itself).
    neg_dx = v[:, 2] * torch.arange(W, device=device, dtype=dtype).view(1, 1, W) - v[:, 0]  # (B,1,W)
    neg_dy = v[:, 2] * torch.arange(H, device=device, dtype=dtype).view(1, H, 1) - v[:, 1]  # (B,H,1)
    den_x, den_y = 4 * neg_dx * neg_dx, 4 * neg_dy * neg_dy
    den = (den_x + den_y).sqrt_()
    tiny = 2 * torch.finfo(dtype).tiny
    if float(den_x.amin() + den_y.amin()) < tiny:  # the vanishing point on a pixel: a pass to guard it
        den = den.clamp_(min=tiny)
    response = diff[0].view(B, H, W) * neg_dx
    response = response.add_(diff[1].view(B, H, W) * neg_dy).div_(den)
    response_flat = response.view(-1)
    lin = _nonzero_above(response_flat, thr)  # NaN-free: r = 0 where d vanishes
    r = response_flat.index_select(0, lin)
    b = lin // (H * W)
    x = lin % W
    y = (lin - b * (H * W)) // W
    p = torch.stack([x, y], -1).to(dtype)
    d = light_direction_at(v_h[b].to(dtype), p.unsqueeze(1)).squeeze(1)
    # The lit side, a coarse yes/no, before the costlier test along the ray: both must hold.
    lit = _sample_nearest(smooth_flat, b, p - lit_distance * d, H, W)
    keep = (lit > lit_thr).nonzero().squeeze(1)
    b, x, y, lin, r, p, d = (t.index_select(0, keep) for t in (b, x, y, lin, r, p, d))
    # Non-max suppression along the ray (ties go to the first pixel met by the light).
    # Bilinear, not nearest: rounding p +- d can land beside the ray, on the same edge, and tie.
    r_pm = _sample(response_flat, b.unsqueeze(1), p.unsqueeze(1) + torch.stack([d, -d], 1), H, W)
    keep = ((r >= r_pm[:, 0]) & (r > r_pm[:, 1])).nonzero().squeeze(1)
    b, x, y, lin, r, d = (t.index_select(0, keep) for t in (b, x, y, lin, r, d))
    if nms_radius > 0 and r.numel() > 0:
        keep = _greedy_nms(b, x, y, r, B, H, W, nms_radius).nonzero().squeeze(1)
        b, lin, r, d = (t.index_select(0, keep) for t in (b, lin, r, d))
    # Strongest first within each image, then top-k per image, all vectorised.
    order = torch.argsort(r, descending=True, stable=True)
    order = order[torch.argsort(b[order], stable=True)]
    counts = torch.bincount(b, minlength=B)
    starts = torch.cumsum(counts, 0) - counts
    b = b[order]
    rank = torch.arange(b.numel(), device=device) - starts[b]
    top = rank < max_keypoints
    b, rank, keep = b[top], rank[top], order[top]
    lin, d = lin[keep], d[keep]
    N = int(counts.clamp(max=max_keypoints).max()) if B > 0 else 0
    site = torch.zeros(B, N, dtype=torch.long, device=device)
    mask = torch.zeros(B, N, dtype=torch.bool, device=device)
    direction = torch.zeros(B, N, 2, dtype=dtype, device=device)
    direction[..., 0] = 1.0  # padding rows: any unit vector (their values are zeroed)
    site[b, rank] = lin - b * (H * W)
    mask[b, rank] = True
    direction[b, rank] = d
    return site, mask, direction


@torch.no_grad()
def _march(
    smooth_flat: torch.Tensor,
    b: torch.Tensor,
    start: torch.Tensor,
    d: torch.Tensor,
    level: torch.Tensor,
    q_near: torch.Tensor,
    bright_near: torch.Tensor,
    steps: int,
    step: float,
    H: int,
    W: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """First march index ``i >= 1`` where brightness rises back through ``level`` (sample i-1 below it).

    Two passes: the first samples ``k = 0 .. k1-1`` of every row, read bilinearly by the caller (by the
    edge, rounding to a pixel can step back onto the lit side) and given as their (M,k1,2) points
    ``q_near`` and (M,k1) values ``bright_near``; then, for the rows that neither crossed nor left the
    image there, all the remaining samples at once, read at the nearest pixel (one gather, not four; the
    caller settles those crossings bilinearly). Most shadows end in the first pass, and two passes cost
    far fewer ops than a loop of short chunks. A ray leaves the rectangle once and for all, so samples
    past its exit never count. Returns (M,) long indices (1 where not found) and (M,) bool found.
    """
    dtype = start.dtype

    def within(q: torch.Tensor) -> torch.Tensor:
        x, y = q[..., 0], q[..., 1]
        return (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)

    k1 = q_near.shape[1]  # >= 2: steps >= 1
    inside = within(q_near)
    below = (bright_near < level.unsqueeze(1)) & inside
    rise = below[:, :-1] & ~below[:, 1:] & inside[:, 1:]  # at k = 1 .. k1-1: nothing is below before 0
    found = rise.any(1)
    i1 = torch.where(found, rise.int().argmax(1) + 1, 1)
    rows = (~found & inside[:, -1]).nonzero().squeeze(1)
    if steps + 1 > k1 and rows.numel() > 0:
        ks = (torch.arange(k1, steps + 1, device=start.device) * step).to(dtype).view(1, -1, 1)
        q = start[rows].unsqueeze(1) + ks * d[rows].unsqueeze(1)
        inside = within(q)
        bq = b[rows].unsqueeze(1).expand(-1, ks.shape[1])
        far = (_sample_nearest(smooth_flat, bq, q, H, W) < level[rows].unsqueeze(1)) & inside
        before = torch.cat([below[rows, -1:], far[:, :-1]], 1)
        rise = before & ~far & inside
        hit = rise.any(1)
        i1[rows] = torch.where(hit, rise.int().argmax(1) + k1, 1)
        found[rows] = hit
    return i1, found


def detect_shadow_keypoints(
    image: torch.Tensor,
    K: torch.Tensor,
    sun: torch.Tensor,
    max_keypoints: int = 2048,
    sigma: Scalar = 1.0,
    edge_threshold: Scalar = 0.05,
    temperature: Scalar = 0.02,
    lit_threshold: Scalar = 0.25,
    lit_temperature: Scalar = 0.05,
    lit_distance: float = 3.0,
    max_shadow_length: float = 64.0,
    march_step: float = 1.0,
    nms_radius: int = 1,
    sites: torch.Tensor | None = None,
    min_keypoints: int = 0,
    fallback_edge_threshold: Scalar | None = None,
) -> ShadowKeypoints:
    """Detect the points that cast shadows, and the size of each shadow.

    Args:
        image: (B,1,H,W) float in [0, 1].
        K: (B,3,3) intrinsics.
        sun: (B,3) vector from the scene towards the sun, camera frame (normalised here).
        max_keypoints: at most this many keypoints per image, strongest edges first.
        sigma: Gaussian smoothing scale in pixels (float or 0-dim tensor, differentiable).
        edge_threshold: minimal drop of the smoothed brightness per pixel along the light (negative edge)
            and rise (positive edge, the shadow's far end).
        temperature: softness of the score's edge term.
        lit_threshold: smoothed brightness that the lit side, ``lit_distance`` px before the edge, must
            exceed.
        lit_temperature: softness of the score's lit term.
        lit_distance: pixels back along the ray at which the lit side is read.
        max_shadow_length: march length and cap on the shadow size, pixels.
        march_step: pixels between samples of the march.
        nms_radius: 2D non-max suppression radius in pixels (0: off, every pixel of an edge may be kept).
        sites: optional (B,N,2) integer xy pixels that replace the discrete selection (all rows valid,
            order kept): measures sub-pixel position, score and shadow size there. Training uses it to
            fix the selection; so does gradcheck.
        min_keypoints: a frame that gives fewer keypoints than this (counted without a smaller
            ``max_keypoints``: a budget is not a shortfall) is detected again, alone, at
            ``fallback_edge_threshold``, and keeps that pass's keypoints: a frame with few or soft shadow
            edges (a smooth body, a high sun, blurred optics) still gets enough to match. 0 (default): one
            pass. Not with ``sites``.
        fallback_edge_threshold: the second pass's ``edge_threshold`` (a lower one); required with
            ``min_keypoints``.

    Returns:
        :class:`ShadowKeypoints`, N = the largest count in the batch (N = 0 when no image has a shadow).

    Raises:
        ValueError: bad image (shape, dtype, NaN, range, smaller than 4x4), K or sun, or batch mismatch.
    """
    sun = _check_arguments(image, K, sun, max_keypoints, max_shadow_length, march_step, nms_radius)
    if int(min_keypoints) != min_keypoints or min_keypoints < 0:
        raise ValueError(f"min_keypoints must be a non-negative integer, got {min_keypoints}")
    if min_keypoints > 0:
        if fallback_edge_threshold is None or not float(fallback_edge_threshold) > 0:
            raise ValueError(
                f"min_keypoints={min_keypoints} needs a positive fallback_edge_threshold, got "
                f"{fallback_edge_threshold}"
            )
        if sites is not None:
            raise ValueError("min_keypoints chooses the sites again: it cannot be used with sites")
        settings = dict(
            max_keypoints=max_keypoints, sigma=sigma, temperature=temperature, lit_threshold=lit_threshold,
            lit_temperature=lit_temperature, lit_distance=lit_distance, max_shadow_length=max_shadow_length,
            march_step=march_step, nms_radius=nms_radius,
        )  # fmt: skip
        first = detect_shadow_keypoints(image, K, sun, edge_threshold=edge_threshold, **settings)
        counts = first.mask.sum(1)
        if max_keypoints < min_keypoints:  # a budget under the floor: count the frame's keypoints uncapped
            uncapped = {**settings, "max_keypoints": int(min_keypoints)}
            counts = detect_shadow_keypoints(
                image, K, sun, edge_threshold=edge_threshold, **uncapped
            ).mask.sum(1)
        few = (counts < min_keypoints).nonzero().squeeze(1).tolist()
        if not few:
            return first
        again = detect_shadow_keypoints(
            image[few], K[few], sun[few], edge_threshold=fallback_edge_threshold, **settings
        )
        return _replace_frames(first, again, few)
    B, _, H, W = image.shape
    dtype, device = image.dtype, image.device
    sigma_t, thr_t, temp_t = (_as_tensor(v, image) for v in (sigma, edge_threshold, temperature))
    lit_t, lit_temp_t = _as_tensor(lit_threshold, image), _as_tensor(lit_temperature, image)
    thr, lit_thr = float(thr_t.detach()), float(lit_t.detach())
    v_h = (K.to(dtype) @ (-sun.to(dtype)).unsqueeze(-1)).squeeze(-1)  # (B,3) homogeneous vanishing point

    smooth = _gaussian_blur(image, sigma_t)
    smooth_flat = smooth.reshape(-1)
    diff = _differences(smooth)

    if sites is not None:
        site, mask, direction = _given_sites(sites, v_h, H, W)
    else:
        site, mask, direction = _select_sites(
            diff, smooth_flat, v_h, thr, lit_thr, lit_distance, int(max_keypoints), int(nms_radius), (B, H, W)
        )
    N = site.shape[1]
    if N == 0:
        empty = image.new_zeros(B, 0)
        zero = image.new_zeros(B, 0, 2)
        return ShadowKeypoints(zero, empty, empty.clone(), mask, zero.clone(), image.new_full((B,), thr))

    # ---- differentiable values at the kept sites ---------------------------------------------------
    bb = torch.arange(B, device=device).repeat_interleave(N)  # (B*N,)
    d = direction.reshape(-1, 2)
    kp, r0 = _refine_along_ray(diff, bb, site.reshape(-1), d, H, W)
    # The lit side and the shadow, as far before and after the edge: the score and the march's level.
    # One gather serves both and the march's first, bilinear samples (k = 0 is the keypoint, see
    # :func:`_shadow_size`).
    steps = math.ceil(max_shadow_length / march_step)
    near = min(_NEAR_SAMPLES, steps + 1)
    ks = (torch.arange(near, device=device) * march_step).to(dtype)
    offsets = torch.cat([torch.tensor([-lit_distance, lit_distance], device=device, dtype=dtype), ks])
    q = kp.unsqueeze(1) + offsets.view(1, -1, 1) * d.unsqueeze(1)  # (BN,2+near,2)
    bright = _sample(smooth_flat, bb.unsqueeze(1).expand(-1, q.shape[1]), q, H, W)
    lit, dark = bright[:, 0], bright[:, 1]
    score = torch.sigmoid((r0 - thr_t) / temp_t.clamp(min=_MIN_TEMPERATURE)) * torch.sigmoid(
        (lit - lit_t) / lit_temp_t.clamp(min=_MIN_TEMPERATURE)
    )
    level = 0.5 * (lit + dark)
    size = _shadow_size(
        smooth_flat, bb, kp, d, level, q[:, 2:], bright[:, 2:], steps, march_step, max_shadow_length, H, W
    )
    return _best_first(kp, size, score, d, mask, image.new_full((B,), thr), ordered=sites is None)


def _check_arguments(
    image: torch.Tensor,
    K: torch.Tensor,
    sun: torch.Tensor,
    max_keypoints: int,
    max_shadow_length: float,
    march_step: float,
    nms_radius: int,
) -> torch.Tensor:
    """The checks of :func:`detect_shadow_keypoints`; returns the normalised ``sun``."""
    _check_image(image)
    check_intrinsics(K)
    sun = check_sun(sun)
    check_same_batch(("image", image), ("K", K), ("sun", sun))
    if int(max_keypoints) < 0:
        raise ValueError(f"max_keypoints must be >= 0, got {max_keypoints}")
    if not (max_shadow_length > 0 and march_step > 0):
        raise ValueError("max_shadow_length and march_step must be positive")
    if int(nms_radius) != nms_radius or nms_radius < 0:
        raise ValueError(f"nms_radius must be a non-negative integer, got {nms_radius}")
    return sun


def _given_sites(
    sites: torch.Tensor, v_h: torch.Tensor, H: int, W: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B,N,2) integer xy pixels -> (B,N) linear pixel indices, (B,N) all-True mask, (B,N,2) light direction.

    Raises:
        ValueError: bad shape, batch size, or a site outside the image.
    """
    B = v_h.shape[0]
    check_shape(sites, ["B", "N", "2"], "sites")
    if sites.shape[0] != B:
        raise ValueError(f"sites must have batch size {B}, got {sites.shape[0]}")
    sx, sy = sites[..., 0].long(), sites[..., 1].long()
    if bool(((sx < 0) | (sx >= W) | (sy < 0) | (sy >= H)).any()):
        raise ValueError("sites must lie inside the image")
    mask = torch.ones(B, sites.shape[1], dtype=torch.bool, device=v_h.device)
    return sy * W + sx, mask, light_direction_at(v_h, torch.stack([sx, sy], -1).to(v_h.dtype))


def _refine_along_ray(
    diff: tuple[torch.Tensor, torch.Tensor],
    bb: torch.Tensor,
    site: torch.Tensor,
    d: torch.Tensor,
    H: int,
    W: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sub-pixel keypoints (M,2) and their responses (M,) at the (M,) linear pixel ``site`` of batch ``bb``.

    The response ``-(grad . d)`` at the site and, bilinearly, one pixel before and after it along the
    (M,2) ray ``d``, with one gather per difference map for all nine pixels; a parabola through the
    three places the peak.
    """
    M = site.numel()
    p = torch.stack([site % W, site // W], -1).to(d.dtype)
    site_lin = bb * (H * W) + site
    idx, wx, wy = _corners(bb.unsqueeze(1), p.unsqueeze(1) + torch.stack([d, -d], 1), H, W)  # (4,M,2)
    idx = torch.cat([site_lin, idx.reshape(-1)])
    (g0x, gx), (g0y, gy) = ((0.5 * m.index_select(0, idx)).split([M, 8 * M]) for m in diff)
    g_pm = torch.stack([_lerp(g.view(4, -1, 2), wx, wy) for g in (gx, gy)], -1)  # (M,2,2): +d, -d
    r0 = -(torch.stack([g0x, g0y], -1) * d).sum(-1)
    r_pm = -(g_pm * d.unsqueeze(1)).sum(-1)
    return p + _parabola_offset(r_pm[:, 1], r0, r_pm[:, 0]).unsqueeze(-1) * d, r0


def _shadow_size(
    smooth_flat: torch.Tensor,
    bb: torch.Tensor,
    kp: torch.Tensor,
    d: torch.Tensor,
    level: torch.Tensor,
    q_near: torch.Tensor,
    bright_near: torch.Tensor,
    steps: int,
    march_step: float,
    max_shadow_length: float,
    H: int,
    W: int,
) -> torch.Tensor:
    """Shadow sizes (M,) in pixels: march from the (M,2) keypoints along their rays to the shadow's far end.

    The far end is the first rise of the smoothed brightness back through ``level`` (M,), halfway between
    the lit side and the shadow (read as far past the edge as the lit side is before it). A level crossing,
    not the peak of the derivative: where the ray meets the far edge at a grazing angle (near a shadow's
    corner) the derivative is a broad plateau whose peak wanders, while the half level stays put.
    ``q_near`` (M,k1,2) and ``bright_near`` (M,k1) are the march's first, bilinear samples (see
    :func:`_march`). Capped at ``max_shadow_length``, which is also the size where no far end is found.
    """
    dtype, device = kp.dtype, kp.device
    i1, found = _march(
        smooth_flat, bb, kp.detach(), d.detach(), level.detach(), q_near.detach(), bright_near.detach(),
        steps, march_step, H, W,
    )  # fmt: skip
    # Bilinear samples at march indices i1-3 .. i1+1 settle the crossings that the march found on
    # nearest-pixel reads (the first rise in that window). The two around the crossing carry the gradient:
    # the one at the crossing from that window, the one before it a step back from there (read along, one
    # gather for all).
    ks = (i1.unsqueeze(1) + torch.arange(-3, 2, device=device)).clamp(min=0)  # (M,5)
    q = kp.unsqueeze(1) + (ks * march_step).to(dtype).unsqueeze(-1) * d.unsqueeze(1)
    q = torch.cat([q, q[:, 1:] - march_step * d.unsqueeze(1)], 1)  # (M,9,2)
    bright = _sample(smooth_flat, bb.unsqueeze(1).expand(-1, 9), q, H, W)
    with torch.no_grad():
        below = bright[:, :5] < level.unsqueeze(1)
        rise = below[:, :-1] & ~below[:, 1:] & (ks[:, 1:] >= 1)
        settle = rise.any(1) & found & (i1 >= q_near.shape[1])
        first = torch.where(settle, rise.int().argmax(1), 2).unsqueeze(1)  # 2: keep i1 = ks[:, 3]
        i1 = ks.gather(1, first + 1).squeeze(1)
    b1 = bright.gather(1, first + 1).squeeze(1)
    b0 = bright.gather(1, first + 5).squeeze(1)
    frac = ((level - b0) / (b1 - b0).clamp(min=_MIN_RISE)).clamp(0, 1)
    size = march_step * ((i1 - 1).to(dtype) + frac)
    return torch.where(found, size.clamp(max=max_shadow_length), torch.full_like(size, max_shadow_length))


def _replace_frames(first: ShadowKeypoints, again: ShadowKeypoints, frames: list[int]) -> ShadowKeypoints:
    """``first`` with the frames ``frames`` replaced by the rows of ``again`` (in that order), padded to the
    larger keypoint count."""
    N = max(first.mask.shape[1], again.mask.shape[1])

    def pad(x: torch.Tensor) -> torch.Tensor:
        extra = N - x.shape[1]
        return x if extra == 0 else torch.cat([x, x.new_zeros(x.shape[0], extra, *x.shape[2:])], 1)

    out = {}
    for f in fields(ShadowKeypoints):
        per_frame = f.name in ShadowKeypoints.PER_FRAME
        x = getattr(first, f.name)
        out[f.name] = x.clone() if per_frame else pad(x).clone()
        out[f.name][frames] = getattr(again, f.name) if per_frame else pad(getattr(again, f.name))
    return ShadowKeypoints(**out)


def _best_first(
    kp: torch.Tensor,
    size: torch.Tensor,
    score: torch.Tensor,
    d: torch.Tensor,
    mask: torch.Tensor,
    threshold: torch.Tensor,
    ordered: bool,
) -> ShadowKeypoints:
    """(B*N,…) values and the frames' (B,) edge threshold -> :class:`ShadowKeypoints` with padding rows
    zeroed and, if ``ordered``, best first by the final score (padding last)."""
    B, N = mask.shape
    m = mask.reshape(-1)
    zero = torch.zeros((), dtype=kp.dtype, device=kp.device)
    score = torch.where(m, score, zero).view(B, N)
    size = torch.where(m, size, zero).view(B, N)
    kp = torch.where(m.unsqueeze(-1), kp, zero).view(B, N, 2)
    d = torch.where(m.unsqueeze(-1), d.detach(), zero).view(B, N, 2)
    if not ordered:
        return ShadowKeypoints(kp, size, score, mask, d, threshold)
    order = torch.argsort(torch.where(mask, score.detach(), -1.0), dim=1, descending=True, stable=True)
    order2 = order.unsqueeze(-1).expand(-1, -1, 2)
    return ShadowKeypoints(
        keypoints=kp.gather(1, order2),
        shadow_size=size.gather(1, order),
        scores=score.gather(1, order),
        mask=mask.gather(1, order),
        directions=d.gather(1, order2),
        edge_threshold=threshold,
    )


class ShadowKeypointDetector(nn.Module):
    """Module twin of :func:`detect_shadow_keypoints` whose continuous settings are parameters.

    Args:
        max_keypoints: at most this many keypoints per image.
        sigma: initial smoothing scale (px).
        edge_threshold: initial edge threshold (brightness per px).
        temperature: initial softness of the score's edge term.
        lit_threshold: initial brightness the lit side must exceed.
        lit_temperature: initial softness of the score's lit term.
        lit_distance: px back along the ray at which the lit side is read (fixed).
        max_shadow_length: cap on the shadow size and march length, px (fixed).
        march_step: px between march samples (fixed).
        nms_radius: 2D non-max suppression radius, px (fixed; 0 turns it off).
        trainable: whether the parameters start with ``requires_grad`` (see :meth:`freeze`).
        min_keypoints: a frame with fewer keypoints is detected again at ``fallback_edge_threshold``
            (fixed; 0: one pass). ``coffee.model.CoffeeModel`` sets 150 and 0.025 unless told otherwise.
        fallback_edge_threshold: the second pass's edge threshold (fixed).
    """

    def __init__(
        self,
        max_keypoints: int = 2048,
        sigma: float = 1.0,
        edge_threshold: float = 0.05,
        temperature: float = 0.02,
        lit_threshold: float = 0.25,
        lit_temperature: float = 0.05,
        lit_distance: float = 3.0,
        max_shadow_length: float = 64.0,
        march_step: float = 1.0,
        nms_radius: int = 1,
        trainable: bool = True,
        min_keypoints: int = 0,
        fallback_edge_threshold: float | None = None,
    ) -> None:
        super().__init__()
        self.max_keypoints = int(max_keypoints)
        self.min_keypoints = int(min_keypoints)
        self.fallback_edge_threshold = (
            None if fallback_edge_threshold is None else float(fallback_edge_threshold)
        )
        if self.min_keypoints < 0 or (self.min_keypoints > 0 and not (self.fallback_edge_threshold or 0) > 0):
            raise ValueError(
                f"min_keypoints must be >= 0, and a positive fallback_edge_threshold goes with it; got "
                f"{min_keypoints}, {fallback_edge_threshold}"
            )
        self.lit_distance = float(lit_distance)
        self.max_shadow_length = float(max_shadow_length)
        self.march_step = float(march_step)
        self.nms_radius = int(nms_radius)
        self.sigma = nn.Parameter(torch.tensor(float(sigma)))
        self.edge_threshold = nn.Parameter(torch.tensor(float(edge_threshold)))
        self.temperature = nn.Parameter(torch.tensor(float(temperature)))
        self.lit_threshold = nn.Parameter(torch.tensor(float(lit_threshold)))
        self.lit_temperature = nn.Parameter(torch.tensor(float(lit_temperature)))
        self.freeze(not trainable)

    def freeze(self, frozen: bool = True) -> ShadowKeypointDetector:
        """Stop (or, with ``frozen=False``, restart) learning the continuous settings."""
        for p in self.parameters():
            p.requires_grad_(not frozen)
        return self

    def forward(
        self, image: torch.Tensor, K: torch.Tensor, sun: torch.Tensor, edge_threshold: float | None = None
    ) -> ShadowKeypoints:
        """(B,1,H,W) image, (B,3,3) K, (B,3) sun -> :class:`ShadowKeypoints`.

        ``edge_threshold``: one pass at this threshold instead of the detector's own (and its keypoint
        floor); ``coffee.pipeline.Coffee``'s second look at a pair it could hardly match.
        """
        if edge_threshold is not None:
            nms = self.nms_radius
            return self._detect(image, K, sun, self.max_keypoints, nms, edge_threshold=edge_threshold)
        return self._detect(image, K, sun, self.max_keypoints, self.nms_radius, self.min_keypoints)

    @torch.no_grad()
    def edge_sites(
        self,
        image: torch.Tensor,
        K: torch.Tensor,
        sun: torch.Tensor,
        max_sites: int,
        edge_threshold: float | torch.Tensor | None = None,
    ) -> ShadowKeypoints:
        """Every lit-to-dark edge site (no 2D non-max suppression), strongest first, with its shadow size.

        The paper's sparse representation, the continuous curves the keypoints are picked from: a
        descriptor built with ``support="edges"`` convolves over them. Same settings as :meth:`forward`
        but ``nms_radius=0`` and ``max_sites``, and no keypoint floor; no gradient (the sites are the
        descriptor's context).

        Args:
            edge_threshold: the threshold the sites are found at: one for every frame (a float), one per
                frame (a (B,) tensor: the keypoints' ``ShadowKeypoints.edge_threshold``, so that the
                frames a keypoint floor detected again give their sites at its threshold too), or None
                for the detector's own.
        """
        if not isinstance(edge_threshold, torch.Tensor) or edge_threshold.dim() == 0:
            threshold = None if edge_threshold is None else float(edge_threshold)
            return self._detect(image, K, sun, max_sites, 0, edge_threshold=threshold)
        if tuple(edge_threshold.shape) != (image.shape[0],):
            raise ValueError(
                f"edge_threshold must be a float or one per frame ({image.shape[0]},), "
                f"got shape {tuple(edge_threshold.shape)}"
            )
        frames: dict[float, list[int]] = {}
        for b, value in enumerate(edge_threshold.tolist()):
            frames.setdefault(value, []).append(b)
        # The most common threshold over the whole batch, then the other frames at theirs.
        common, *others = sorted(frames, key=lambda v: -len(frames[v]))
        sites = self._detect(image, K, sun, max_sites, 0, edge_threshold=common)
        for value in others:
            idx = frames[value]
            again = self._detect(image[idx], K[idx], sun[idx], max_sites, 0, edge_threshold=value)
            sites = _replace_frames(sites, again, idx)
        return sites

    def _detect(
        self,
        image: torch.Tensor,
        K: torch.Tensor,
        sun: torch.Tensor,
        max_keypoints: int,
        nms_radius: int,
        min_keypoints: int = 0,
        edge_threshold: float | None = None,
    ) -> ShadowKeypoints:
        """:func:`detect_shadow_keypoints` with this detector's settings (``edge_threshold``: another
        than its own)."""
        return detect_shadow_keypoints(
            image,
            K,
            sun,
            max_keypoints=max_keypoints,
            sigma=self.sigma,
            edge_threshold=self.edge_threshold if edge_threshold is None else edge_threshold,
            temperature=self.temperature,
            lit_threshold=self.lit_threshold,
            lit_temperature=self.lit_temperature,
            lit_distance=self.lit_distance,
            max_shadow_length=self.max_shadow_length,
            march_step=self.march_step,
            nms_radius=nms_radius,
            min_keypoints=min_keypoints,
            fallback_edge_threshold=self.fallback_edge_threshold,
        )

    def extra_repr(self) -> str:
        return (
            f"max_keypoints={self.max_keypoints}, lit_distance={self.lit_distance}, "
            f"max_shadow_length={self.max_shadow_length}, march_step={self.march_step}, "
            f"nms_radius={self.nms_radius}, min_keypoints={self.min_keypoints}, "
            f"fallback_edge_threshold={self.fallback_edge_threshold}"
        )
