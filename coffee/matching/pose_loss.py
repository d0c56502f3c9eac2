"""Pose-aware loss: fine-tune the matcher (and what feeds it) on the relative pose its matches give.

Two terms, both weighted by the matcher's confidences of its top-k candidate pairs (the row-wise maximum of
``exp(log_assignment[:, :-1, :-1])``):

- ``epipolar``: the confidence-weighted mean of the pixel Sampson error of each candidate pair under the
  ground-truth essential matrix of ``T_0to1``, capped at ``max_epipolar_px`` and divided by it (so in [0, 1]).
  Its gradient moves confidence from pairs that break the true epipolar geometry to pairs that keep it.
- ``pose``: a weighted least-squares Nister five-point fit (:func:`_nister_candidates` on the
  confidence-weighted epipolar design rows, built on kornia's public polynomial helpers: kornia's
  ``find_essential`` ignores weights and its weighted solver is private), the
  candidate with the lowest weighted Sampson error, the cheirality check of
  ``kornia.geometry.epipolar.motion_from_essential_choose_solution``, and its rotation plus
  translation-direction error (radians) against ``T_0to1``.

Degenerate samples (fewer than ``min_matches`` pairs with positive confidence, everything masked out,
identical points, a solver with no real root) get a zero loss with a zero gradient: their inputs are swapped
for a fixed well-posed problem before the solver (so no NaN is born in the backward pass either), the result
is discarded with ``torch.where``, and gradient hooks turn any non-finite gradient of the solver into zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.geometry.epipolar import motion_from_essential_choose_solution
from kornia.geometry.solvers import (
    determinant_to_polynomial,
    multiply_deg_one_poly,
    multiply_deg_two_one_poly,
)
from torch import nn

from coffee.checks import check_shape
from coffee.geometry.camera import check_intrinsics
from coffee.geometry.epipolar import essential_from_pose, fundamental_from_essential, sampson_error
from coffee.geometry.pose import rotation_error, translation_angle_error
from coffee.matching.losses import LossOutput

__all__ = ["PoseAwareLoss", "pose_aware_loss"]

POSE_LOSS_MODES = ("both", "epipolar", "pose")
# A sample needs at least the five-point solver's minimum of pairs, whatever ``min_matches`` says.
_FIVE_POINT = 5
# Rows of the epipolar design: zero rows are appended up to this many (see :func:`_essential_candidates`).
_DESIGN_ROWS = 9
# Spread test of each confidence-weighted point cloud, by the eigenvalues ev0 <= ev1 of its 2x2 covariance
# (normalised image units squared, computed in float64): collinear points leave ev0 / ev1 at rounding level
# (about 1e-16), so the ratio's bound keeps four orders of magnitude above it; the absolute bound on ev1 is a
# spread of 1e-7 normalised units (1e-4 px at a focal length of 1000 px), far below any real keypoint cloud.
_MIN_EIG_RATIO = 1e-12
_MIN_EIG = 1e-14
# A root of Nister's degree-ten polynomial counts as real when its imaginary part is below this fraction of
# its modulus (at least 1): the companion matrix's eigenvalues carry float64 rounding, about 1e-15 relative.
_REAL_ROOT_TOL = 1e-10
# Guards of divisions by weights that may all be zero (the result is then discarded).
_TINY_WEIGHT = 1e-30
# The essential matrix of a unit translation along z without rotation: a well-posed stand-in for samples
# without a solution, so that the cheirality step sees finite input (its result is discarded).
_FALLBACK_E = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def _normalise(points: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    h = torch.cat([points, torch.ones_like(points[..., :1])], -1) @ torch.linalg.inv(K).transpose(-1, -2)
    return h[..., :2] / h[..., 2:]


def _zero_nonfinite_grad(x: torch.Tensor) -> torch.Tensor:
    if x.requires_grad:
        x.register_hook(lambda g: torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0))
    return x


def _safe_problem(k: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """A fixed, well-posed set of ``k`` normalised correspondences: a random cloud seen from two poses."""
    g = torch.Generator().manual_seed(0)
    X = torch.cat([torch.rand(k, 2, generator=g) - 0.5, 2 + torch.rand(k, 1, generator=g)], -1).double()
    c, s = torch.cos(torch.tensor(0.1)).item(), torch.sin(torch.tensor(0.1)).item()
    R = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)
    X1 = X @ R.T + torch.tensor([0.3, 0.05, 0.1], dtype=torch.float64)
    x0, x1 = X[:, :2] / X[:, 2:], X1[:, :2] / X1[:, 2:]
    return x0.to(device, dtype), x1.to(device, dtype)


def _check_inputs(log_assignment, kpts0, kpts1, K0, K1, T_0to1, mode: str) -> None:
    if mode not in POSE_LOSS_MODES:
        raise ValueError(f"mode must be one of {POSE_LOSS_MODES}, got {mode!r}")
    check_shape(log_assignment, ["B", "N1", "M1"], "log_assignment")
    check_shape(kpts0, ["B", "N", "2"], "kpts0")
    check_shape(kpts1, ["B", "M", "2"], "kpts1")
    check_intrinsics(K0, "K0")
    check_intrinsics(K1, "K1")
    check_shape(T_0to1, ["B", "4", "4"], "T_0to1")
    B, N, M = kpts0.shape[0], kpts0.shape[1], kpts1.shape[1]
    if log_assignment.shape != (B, N + 1, M + 1):
        raise ValueError(
            f"log_assignment must be (B,N+1,M+1) = {(B, N + 1, M + 1)}, got {log_assignment.shape}"
        )


@dataclass
class _Pairs:
    """The top-k candidate pairs of a batch and their confidences.

    Attributes:
        p0, p1: (B,k,2) xy pixels (zero where not finite).
        w: (B,k) confidences, zero on unusable pairs.
        enough: (B,) the sample has enough usable pairs and weight.
        wsum: (B,) the sum of ``w``, 1 where not ``enough`` (a safe divisor).
    """

    p0: torch.Tensor
    p1: torch.Tensor
    w: torch.Tensor
    enough: torch.Tensor
    wsum: torch.Tensor


def _top_k_pairs(
    log_assignment: torch.Tensor,
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    mask0: torch.Tensor,
    mask1: torch.Tensor,
    top_k: int,
    min_matches: int,
) -> _Pairs:
    """Each row's best column, for the ``top_k`` most confident rows (ties: :func:`torch.topk`'s order)."""
    dtype = kpts0.dtype
    finite0 = torch.isfinite(kpts0).all(-1) & mask0
    finite1 = torch.isfinite(kpts1).all(-1) & mask1
    P = torch.nan_to_num(log_assignment[:, :-1, :-1].to(dtype), nan=-torch.inf).exp()
    P = torch.where(finite0[:, :, None] & finite1[:, None, :], P, torch.zeros_like(P))
    conf, col = P.max(dim=2)  # (B,N): each row's best column and its probability
    k = min(top_k, kpts0.shape[1])
    idx = conf.detach().topk(k, dim=1).indices  # (B,k)
    w = conf.gather(1, idx)
    j = col.gather(1, idx)
    safe0 = torch.nan_to_num(kpts0, nan=0.0, posinf=0.0, neginf=0.0)
    safe1 = torch.nan_to_num(kpts1, nan=0.0, posinf=0.0, neginf=0.0)
    p0 = safe0.gather(1, idx[..., None].expand(-1, -1, 2))
    p1 = safe1.gather(1, j[..., None].expand(-1, -1, 2))
    pair_ok = finite0.gather(1, idx) & finite1.gather(1, j) & (w > 0)
    w = torch.where(pair_ok, w, torch.zeros_like(w))
    wsum = w.sum(1)
    enough = (pair_ok.sum(1) >= max(min_matches, _FIVE_POINT)) & (wsum > torch.finfo(dtype).eps)
    return _Pairs(p0, p1, w, enough, torch.where(enough, wsum, torch.ones_like(wsum)))


def _epipolar_term(
    pairs: _Pairs, K0: torch.Tensor, K1: torch.Tensor, T_0to1: torch.Tensor, max_epipolar_px: float
) -> torch.Tensor:
    """(B,) confidence-weighted, capped and normalised Sampson error (pixels) under the true geometry."""
    F_gt = fundamental_from_essential(essential_from_pose(T_0to1), K0, K1)
    err_px = sampson_error(pairs.p0, pairs.p1, F_gt, squared=False)
    err = torch.clamp(err_px, max=max_epipolar_px) / max_epipolar_px
    return torch.where(pairs.enough, (pairs.w * err).sum(1) / pairs.wsum, torch.zeros_like(pairs.wsum))


def _spread(x0: torch.Tensor, x1: torch.Tensor, w: torch.Tensor, wsum: torch.Tensor) -> torch.Tensor:
    """(B,) bool: neither weighted cloud is (nearly) identical points or collinear (a design of rank < 8)."""
    ok = torch.ones(w.shape[0], dtype=torch.bool, device=w.device)
    for x in (x0, x1):
        c = x - (w[..., None] * x).sum(1, keepdim=True) / wsum[:, None, None]
        cov = (w[..., None, None] * c[..., :, None] * c[..., None, :]).sum(1) / wsum[:, None, None]
        ev = torch.linalg.eigvalsh(cov.detach().double())
        ok &= ev[:, 0] > _MIN_EIG_RATIO * ev[:, 1].clamp(min=_TINY_WEIGHT)
        ok &= ev[:, 1] > _MIN_EIG
    return ok


def _essential_candidates(x0: torch.Tensor, x1: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Nister candidates (B,10,3,3) of the weighted least-squares fit to (B,k,2) normalised points.

    ``w`` (B,k) weights the epipolar design rows; a slot without a real root is NaN.
    """
    B, k = w.shape
    h0 = torch.cat([x0, torch.ones_like(x0[..., :1])], -1)
    h1 = torch.cat([x1, torch.ones_like(x1[..., :1])], -1)
    design = (h1[..., :, None] * h0[..., None, :]).reshape(B, k, 9) * w[..., None]
    if (
        k < _DESIGN_ROWS
    ):  # zero rows leave the least-squares null space unchanged; the SVD then has all 9 vectors
        design = torch.cat([design, design.new_zeros(B, _DESIGN_ROWS - k, 9)], 1)
    design = _zero_nonfinite_grad(design)
    return _zero_nonfinite_grad(_nister_candidates(design).to(x0.dtype))


def _hidden_variable_matrix(basis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nister's (B,3,13) hidden-variable matrix of the essential matrices in the span of ``basis`` (B,9,4).

    Rows hold the coefficients of x, y (cubics in z) and 1 (a quartic), highest degree first, the layout of
    ``kornia.geometry.solvers.determinant_to_polynomial``. Also (B,) bool: the elimination is singular.
    """
    B = basis.shape[0]
    E = basis.reshape(B, 3, 3, 4)  # entries of E as linear forms in (x, y, z, 1)
    m1, m2 = multiply_deg_one_poly, multiply_deg_two_one_poly

    def e(i: int, j: int) -> torch.Tensor:
        return E[:, i, j]

    det = (
        m2(m1(e(0, 1), e(1, 2)) - m1(e(0, 2), e(1, 1)), e(2, 0))
        + m2(m1(e(0, 2), e(1, 0)) - m1(e(0, 0), e(1, 2)), e(2, 1))
        + m2(m1(e(0, 0), e(1, 1)) - m1(e(0, 1), e(1, 0)), e(2, 2))
    )
    EEt = [[sum(m1(e(i, k), e(j, k)) for k in range(3)) for j in range(3)] for i in range(3)]
    half_trace = 0.5 * (EEt[0][0] + EEt[1][1] + EEt[2][2])
    for i in range(3):
        EEt[i][i] = EEt[i][i] - half_trace
    trace = [sum(m2(EEt[i][k], e(k, j)) for k in range(3)) for i in range(3) for j in range(3)]
    coeffs = torch.stack([*trace, det], 1)  # (B,10,20), monomials in multiply_deg_two_one_poly's order
    # Gauss-Jordan: each row becomes its leading monomial plus G @ (the ten trailing monomials). A singular
    # elimination (no solution) is swapped for the identity, so that nothing overflows; its slots are NaN.
    lead = coeffs[..., :10]
    singular = torch.linalg.lu_factor_ex(lead.detach())[2] > 0
    lead = torch.where(singular[:, None, None], torch.eye(10, dtype=lead.dtype, device=lead.device), lead)
    G = torch.linalg.solve(lead, coeffs[..., 10:])
    # Rows (x^2 z, x^2), (y^2 z, y^2), (x y z, x y): row - z * next row has no monomial of degree 2 in x, y
    # left; its coefficients of x, y (cubics in z) and 1 (a quartic), highest degree first.
    a, b = G[:, 4::2], G[:, 5::2]  # (B,3,10): trailing xz^2, xz, x, yz^2, yz, y, z^3, z^2, z, 1
    hidden = torch.cat(
        [
            -b[..., 0:1], a[..., 0:1] - b[..., 1:2], a[..., 1:2] - b[..., 2:3], a[..., 2:3],
            -b[..., 3:4], a[..., 3:4] - b[..., 4:5], a[..., 4:5] - b[..., 5:6], a[..., 5:6],
            -b[..., 6:7], a[..., 6:9] - b[..., 7:10], a[..., 9:10],
        ],
        -1,
    )  # fmt: skip
    return hidden, singular


def _nister_candidates(design: torch.Tensor) -> torch.Tensor:
    """Nister's essential matrices (B,10,3,3) in the least-squares null space of (B,R,9) design rows, R >= 9.

    Rows are ``vec(x1 x0^T)`` of correspondences (row-major ``E``, ``x1^T E x0 = 0``), weighted by the caller.
    The four right singular vectors of least singular value span ``E = x X + y Y + z Z + W``; the cubic
    constraints ``det E = 0`` and ``2 E E^T E - tr(E E^T) E = 0`` (kornia's polynomial helpers), Gauss-Jordan
    on their first ten monomials, Nister's 3x13 hidden-variable matrix and its determinant give a degree-ten
    polynomial in ``z``. Its roots are the eigenvalues of the companion matrix (no gradient); one Newton step
    on the differentiable polynomial polishes each and gives its derivative (implicit function theorem).
    ``x`` and ``y`` span the null vector of the hidden-variable matrix at ``z``. Solved in float64; candidates
    have unit Frobenius norm, and a slot without a real root (or a sample whose elimination is singular) is
    NaN.
    """
    B = design.shape[0]
    basis = torch.linalg.svd(design.double(), full_matrices=False)[2].mT[..., -4:]  # (B,9,4): X, Y, Z, W
    hidden, singular = _hidden_variable_matrix(basis)
    cs = determinant_to_polynomial(hidden)  # (B,11), z^0 first
    # Roots: eigenvalues of the companion matrix, on the host-side float64 LAPACK path; a vanishing or
    # non-finite leading coefficient has none (a zero companion matrix keeps eigvals finite).
    lead_c = cs[:, 10:].detach()
    has_poly = (lead_c.abs() > 0).squeeze(1) & torch.isfinite(cs.detach()).all(1) & ~singular
    comp = torch.zeros(B, 10, 10, dtype=cs.dtype, device=cs.device)
    comp[:, 1:, :-1] = torch.eye(9, dtype=cs.dtype, device=cs.device)
    comp[:, :, -1] = torch.where(
        has_poly[:, None], -cs[:, :10].detach() / lead_c.where(has_poly[:, None], 1), 0
    )
    lam = torch.linalg.eigvals(comp)  # (B,10)
    real = (lam.imag.abs() <= _REAL_ROOT_TOL * lam.abs().clamp(min=1)) & has_poly[:, None]
    z = lam.real
    powers = z.unsqueeze(-1) ** torch.arange(11, dtype=z.dtype, device=z.device)  # (B,10,11)
    p = (cs.unsqueeze(1) * powers).sum(-1)
    slope = (cs[:, None, 1:] * torch.arange(1, 11, dtype=z.dtype, device=z.device) * powers[..., :10]).sum(-1)
    simple = slope.detach() != 0  # no derivative at a multiple root: no step there
    z = z - torch.where(simple, p, 0) / torch.where(simple, slope, 1)
    # The hidden-variable matrix at z (B,10,3,3) times (x, y, 1) is zero: (x, y, 1) is the cross product of
    # two of its rows.
    zp = z.unsqueeze(-1) ** torch.arange(4, -1, -1, dtype=z.dtype, device=z.device)  # z^4 .. 1
    h = hidden.unsqueeze(1)
    M = torch.stack(
        [
            (h[..., 0:4] * zp[:, :, None, 1:]).sum(-1),
            (h[..., 4:8] * zp[:, :, None, 1:]).sum(-1),
            (h[..., 8:13] * zp[:, :, None, :]).sum(-1),
        ],
        -1,
    )
    v = torch.linalg.cross(M[..., 0, :], M[..., 1, :], dim=-1)
    real = real & (v[..., 2].detach() != 0)
    v2 = torch.where(real, v[..., 2], 1)
    xyz1 = torch.stack([v[..., 0] / v2, v[..., 1] / v2, z, torch.ones_like(z)], -1)  # (B,10,4)
    cand = (xyz1.unsqueeze(-2) * basis.unsqueeze(1)).sum(-1)  # (B,10,9)
    cand = cand / cand.norm(dim=-1, keepdim=True).where(real.unsqueeze(-1), 1)
    cand = torch.where(real.unsqueeze(-1), cand, torch.full_like(cand, float("nan")))
    return cand.reshape(B, 10, 3, 3).to(design.dtype)


def _pose_term(
    pairs: _Pairs, K0: torch.Tensor, K1: torch.Tensor, T_0to1: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotation and translation-direction errors (B,) of the weighted five-point fit, and (B,) bool: solved.

    Unsolvable samples are swapped for :func:`_safe_problem` before the solver, so that nothing non-finite is
    created; their errors are zero.
    """
    w, enough = pairs.w, pairs.enough
    B, k = w.shape
    dtype, device = w.dtype, w.device
    zero = torch.zeros(B, dtype=dtype, device=device)
    x0, x1 = _normalise(pairs.p0, K0), _normalise(pairs.p1, K1)
    solvable = enough & _spread(x0, x1, w, pairs.wsum)
    sx0, sx1 = _safe_problem(k, dtype, device)
    use = solvable[:, None, None]
    x0s = torch.where(use, x0, sx0.expand(B, -1, -1))
    x1s = torch.where(use, x1, sx1.expand(B, -1, -1))
    ws = torch.where(
        solvable[:, None], w / torch.amax(w, 1, keepdim=True).clamp(min=_TINY_WEIGHT), torch.ones_like(w)
    )
    cands = _essential_candidates(x0s, x1s, ws)
    # Choose the candidate with the lowest weighted Sampson error (a discrete, detached choice).
    real = torch.isfinite(cands).flatten(2).all(-1)  # (B,10)
    c_safe = torch.where(real[..., None, None], cands, torch.eye(3, dtype=dtype, device=device))
    cost = torch.stack(
        [(ws * sampson_error(x0s, x1s, c_safe[:, s])).sum(1) for s in range(cands.shape[1])], 1
    ).detach()
    cost = torch.where(real, cost, torch.full_like(cost, torch.inf))
    best = cost.argmin(1)
    pose_ok = solvable & real.any(1)
    E = c_safe[torch.arange(B, device=device), best]
    E = torch.where(pose_ok[:, None, None], E, torch.tensor(_FALLBACK_E, dtype=dtype, device=device))
    eye = torch.eye(3, dtype=dtype, device=device).expand(B, 3, 3)
    R, t, _, _ = motion_from_essential_choose_solution(E, eye, eye, x0s, x1s, mask=ws > 0)
    R, t = _zero_nonfinite_grad(R), _zero_nonfinite_grad(t)
    rot = rotation_error(R, T_0to1[:, :3, :3])
    tra = translation_angle_error(t.reshape(B, 3), T_0to1[:, :3, 3])
    rot_err = torch.where(pose_ok & torch.isfinite(rot), rot, zero)
    trans_err = torch.where(pose_ok & torch.isfinite(tra), tra, zero)
    return rot_err, trans_err, pose_ok


def pose_aware_loss(
    log_assignment: torch.Tensor,
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    T_0to1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
    top_k: int = 256,
    mode: str = "both",
    epipolar_weight: float = 1.0,
    pose_weight: float = 1.0,
    max_epipolar_px: float = 10.0,
    min_matches: int = 8,
) -> LossOutput:
    """Differentiable pose loss of a matcher's soft assignment.

    Args:
        log_assignment: (B,N+1,M+1) log assignment with dustbins (LightGlue's output).
        kpts0: (B,N,2) xy pixels of image 0.
        kpts1: (B,M,2) xy pixels of image 1.
        K0: (B,3,3) intrinsics of camera 0.
        K1: (B,3,3) intrinsics of camera 1.
        T_0to1: (B,4,4) ground-truth relative pose, ``X1 = R X0 + t``.
        mask0: (B,N) bool, False at padded keypoints of image 0.
        mask1: (B,M) bool, False at padded keypoints of image 1.
        top_k: candidate pairs per sample (the most confident rows).
        mode: ``"both"``, ``"epipolar"`` (the Sampson term only) or ``"pose"`` (the solver term only).
        epipolar_weight: weight of the epipolar term in ``"both"``.
        pose_weight: weight of the pose term in ``"both"``.
        max_epipolar_px: cap of the Sampson error (pixels); also its normaliser.
        min_matches: a sample needs this many pairs with positive confidence, else its loss is 0.

    Returns:
        ``LossOutput(per_sample (B,), total ())`` with ``terms``: ``epipolar``, ``rotation``, ``translation``
        (radians) and ``valid`` (1.0 where the sample had a usable problem), each (B,).
    """
    _check_inputs(log_assignment, kpts0, kpts1, K0, K1, T_0to1, mode)
    B, N, M = kpts0.shape[0], kpts0.shape[1], kpts1.shape[1]
    dtype, device = kpts0.dtype, kpts0.device
    mask0 = torch.ones(B, N, dtype=torch.bool, device=device) if mask0 is None else mask0.bool()
    mask1 = torch.ones(B, M, dtype=torch.bool, device=device) if mask1 is None else mask1.bool()
    K0, K1, T_0to1 = K0.to(dtype), K1.to(dtype), T_0to1.to(dtype)

    zero = torch.zeros(B, dtype=dtype, device=device)
    if N == 0 or M == 0:
        total = log_assignment.sum() * 0.0  # keeps the graph, zero gradient
        terms = {"epipolar": zero, "rotation": zero, "translation": zero, "valid": zero}
        return LossOutput(per_sample=zero + total, total=total, terms=terms)

    pairs = _top_k_pairs(log_assignment, kpts0, kpts1, mask0, mask1, top_k, min_matches)
    epipolar = _epipolar_term(pairs, K0, K1, T_0to1, max_epipolar_px)
    rot_err, trans_err, pose_ok = zero, zero, pairs.enough
    if mode in ("both", "pose"):
        rot_err, trans_err, pose_ok = _pose_term(pairs, K0, K1, T_0to1)

    pose_term = rot_err + trans_err
    if mode == "epipolar":
        per_sample = epipolar
    elif mode == "pose":
        per_sample = pose_term
    else:
        per_sample = epipolar_weight * epipolar + pose_weight * pose_term
    per_sample = torch.where(torch.isfinite(per_sample), per_sample, zero)
    # Keep the graph connected (zero gradient) when every sample is degenerate.
    per_sample = per_sample + 0.0 * log_assignment.sum(dim=(1, 2)).nan_to_num(0.0, 0.0, 0.0).to(dtype)
    valid = (pose_ok if mode != "epipolar" else pairs.enough).to(dtype)
    terms = {"epipolar": epipolar.detach(), "rotation": rot_err.detach(), "translation": trans_err.detach()}
    terms["valid"] = valid
    return LossOutput(per_sample=per_sample, total=per_sample.mean(), terms=terms)


class PoseAwareLoss(nn.Module):
    """Module twin of :func:`pose_aware_loss` holding its settings (see there for the arguments)."""

    def __init__(
        self,
        top_k: int = 256,
        mode: str = "both",
        epipolar_weight: float = 1.0,
        pose_weight: float = 1.0,
        max_epipolar_px: float = 10.0,
        min_matches: int = 8,
    ) -> None:
        super().__init__()
        if mode not in POSE_LOSS_MODES:
            raise ValueError(f"mode must be one of {POSE_LOSS_MODES}, got {mode!r}")
        self.top_k, self.mode = top_k, mode
        self.epipolar_weight, self.pose_weight = epipolar_weight, pose_weight
        self.max_epipolar_px, self.min_matches = max_epipolar_px, min_matches

    def forward(self, log_assignment, kpts0, kpts1, K0, K1, T_0to1, mask0=None, mask1=None) -> LossOutput:
        return pose_aware_loss(
            log_assignment,
            kpts0,
            kpts1,
            K0,
            K1,
            T_0to1,
            mask0,
            mask1,
            top_k=self.top_k,
            mode=self.mode,
            epipolar_weight=self.epipolar_weight,
            pose_weight=self.pose_weight,
            max_epipolar_px=self.max_epipolar_px,
            min_matches=self.min_matches,
        )
