"""Pose-aware loss: it trains a matcher towards the true geometry, and stays finite on degenerate batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from coffee.eval.bench.pose import synthetic_matches
from coffee.matching.pose_loss import PoseAwareLoss, pose_aware_loss

CLOSE = {"distance": 3.0, "focal": 1000.0, "rotation_deg": (10.0, 30.0)}


def _batch(B: int = 2, n: int = 40, dtype: torch.dtype = torch.float64):
    """B pairs of n true correspondences; image-1 keypoints shuffled so the matcher must find them."""
    k0, k1, K, T, perms = [], [], [], [], []
    for b in range(B):
        p = synthetic_matches(n, outlier_ratio=0.0, noise_px=0.3, seed=b, **CLOSE)
        perm = np.random.default_rng(b).permutation(n)
        k0.append(p["kpts0"])
        k1.append(
            p["kpts1"][perm]
        )  # kpts1[i'] with perm[i'] = i  -> match of kpts0[i] is at argsort(perm)[i]
        perms.append(np.argsort(perm))
        K.append(p["K"])
        T.append(p["T_0to1"])

    def t(x):
        return torch.tensor(np.stack(x), dtype=dtype)

    return t(k0), t(k1), t(K), t(K), t(T), torch.tensor(np.stack(perms))


def _log_assignment(logits: torch.Tensor) -> torch.Tensor:
    """(B,N,M) scores -> (B,N+1,M+1) log assignment with a fixed dustbin logit, row-normalised."""
    B, N, M = logits.shape
    full = torch.cat([logits, logits.new_zeros(B, N, 1)], 2)
    full = torch.cat([full, full.new_zeros(B, 1, M + 1)], 1)
    return full.log_softmax(-1)


@pytest.mark.parametrize("mode", ["both", "epipolar", "pose"])
def test_loss_decreases_and_gradient_reaches_the_matcher(mode: str) -> None:
    k0, k1, K0, K1, T, match = _batch()
    torch.manual_seed(0)
    # A fine-tuning start: a noisy matcher that is right more often than chance.
    init = 2.0 * torch.randn(2, 40, 40, dtype=torch.float64)
    init.scatter_add_(2, match[..., None], torch.full((2, 40, 1), 3.0, dtype=torch.float64))
    logits = torch.nn.Parameter(init)  # the "matcher"
    opt = torch.optim.Adam([logits], lr=0.3)
    losses = []
    for _ in range(8):
        opt.zero_grad()
        out = pose_aware_loss(_log_assignment(logits), k0, k1, K0, K1, T, top_k=32, mode=mode)
        out.total.backward()
        assert torch.isfinite(logits.grad).all()
        assert logits.grad.abs().sum() > 0
        losses.append(out.total.item())
        opt.step()
    assert out.per_sample.shape == (2,) and out.total.shape == ()
    assert min(losses[-3:]) < (0.5 if mode == "epipolar" else 0.9) * losses[0], losses
    assert (out.terms["valid"] == 1).all()


def test_loss_is_small_at_the_true_matches_and_pose() -> None:
    k0, k1, K0, K1, T, match = _batch()
    logits = torch.full((2, 40, 40), -20.0, dtype=torch.float64)
    logits.scatter_(2, match[..., None], 20.0)
    out = pose_aware_loss(_log_assignment(logits), k0, k1, K0, K1, T, top_k=40)
    assert out.terms["epipolar"].max() < 0.05  # 0.3 px noise, 10 px cap
    # an algebraic (unrobust, unrefined) weighted fit of 40 points: close, not exact
    assert out.terms["rotation"].max() < 0.05
    assert out.terms["translation"].max() < 0.3
    wrong = torch.randn(2, 40, 40, dtype=torch.float64) * 5
    assert pose_aware_loss(_log_assignment(wrong), k0, k1, K0, K1, T, top_k=40).total > 5 * out.total


def _degenerate_cases():
    k0, k1, K0, K1, T, _ = _batch()
    cases = {}
    cases["zero weights"] = (torch.zeros(2, 40, 40), k0, k1, K0, K1, T, None, None, "-inf")
    same = k0[:, :1].expand(-1, 40, -1).clone()
    cases["identical points"] = (torch.randn(2, 40, 40), same, same + 3.0, K0, K1, T, None, None, "")
    cases["N < 5"] = (torch.randn(2, 3, 3), k0[:, :3], k1[:, :3], K0, K1, T, None, None, "")
    none = torch.zeros(2, 40, dtype=torch.bool)
    cases["masked out"] = (torch.randn(2, 40, 40), k0, k1, K0, K1, T, none, none, "")
    nan0 = k0.clone()
    nan0[0] = float("nan")
    cases["nan keypoints"] = (torch.randn(2, 40, 40), nan0, k1, K0, K1, T, None, None, "")
    Tz = T.clone()
    Tz[:, :3, 3] = 0.0  # no translation: the translation direction has no ground truth
    cases["zero gt translation"] = (torch.randn(2, 40, 40), k0, k1, K0, K1, Tz, None, None, "")
    return cases


@pytest.mark.parametrize("case", list(_degenerate_cases()))
@pytest.mark.parametrize("mode", ["both", "pose"])
def test_finite_gradients_on_degenerate_batches(case: str, mode: str) -> None:
    scores, k0, k1, K0, K1, T, m0, m1, fill = _degenerate_cases()[case]
    logits = torch.nn.Parameter(scores.double())
    la = _log_assignment(logits)
    if fill == "-inf":  # every pair impossible: only the dustbins are left
        keep = torch.zeros_like(la, dtype=torch.bool)
        keep[:, -1, :] = True
        keep[:, :, -1] = True
        la = torch.where(keep, la, torch.full_like(la, -torch.inf))
    out = pose_aware_loss(la, k0, k1, K0, K1, T, m0, m1, top_k=32, mode=mode)
    assert torch.isfinite(out.per_sample).all() and torch.isfinite(out.total)
    out.total.backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()


def test_degenerate_sample_does_not_poison_the_batch() -> None:
    k0, k1, K0, K1, T, _ = _batch()
    m0 = torch.ones(2, 40, dtype=torch.bool)
    m0[1] = False  # sample 1 has nothing
    logits = torch.nn.Parameter(torch.randn(2, 40, 40, dtype=torch.float64))
    out = pose_aware_loss(_log_assignment(logits), k0, k1, K0, K1, T, m0, None, top_k=32)
    out.total.backward()
    assert out.terms["valid"].tolist() == [1.0, 0.0]
    assert out.per_sample[1] == 0
    assert logits.grad[0].abs().sum() > 0 and logits.grad[1].abs().sum() == 0


def test_float32_and_module_twin() -> None:
    k0, k1, K0, K1, T, _ = _batch(dtype=torch.float32)
    logits = torch.nn.Parameter(torch.randn(2, 40, 40))
    out = PoseAwareLoss(top_k=16)(_log_assignment(logits), k0, k1, K0, K1, T)
    out.total.backward()
    assert out.total.dtype == torch.float32 and torch.isfinite(logits.grad).all()


def test_bad_shapes_raise() -> None:
    k0, k1, K0, K1, T, _ = _batch()
    with pytest.raises(ValueError, match="log_assignment"):
        pose_aware_loss(torch.zeros(2, 40, 40), k0, k1, K0, K1, T)
    with pytest.raises(ValueError, match="mode"):
        pose_aware_loss(torch.zeros(2, 41, 41), k0, k1, K0, K1, T, mode="nope")


@pytest.mark.parametrize("n", [5, 9, 40])
def test_own_nister_candidates_match_kornia(n: int) -> None:
    """The weighted least-squares five-point solver against kornia's (private, so the reference only): the
    same real candidates up to sign, in any slot order; zero design rows pad n < 9 as in the loss."""
    essential = pytest.importorskip("kornia.geometry.epipolar.essential")
    if not hasattr(essential, "_least_squares_candidates"):
        pytest.skip("this kornia has no _least_squares_candidates to compare with")
    from coffee.matching.pose_loss import _essential_candidates

    x0, x1 = [], []
    for seed in range(3):
        p = synthetic_matches(n, outlier_ratio=0.0, noise_px=0.5 * seed, seed=seed, **CLOSE)
        Ki = torch.linalg.inv(torch.tensor(p["K"]))
        for pts, out in ((p["kpts0"], x0), (p["kpts1"], x1)):
            h = torch.cat([torch.tensor(pts), torch.ones(n, 1, dtype=torch.float64)], -1) @ Ki.T
            out.append(h[:, :2] / h[:, 2:])
    x0, x1 = torch.stack(x0), torch.stack(x1)
    w = torch.rand(3, n, dtype=torch.float64, generator=torch.Generator().manual_seed(n)) + 0.1
    ours = _essential_candidates(x0, x1, w)
    h0 = torch.cat([x0, torch.ones_like(x0[..., :1])], -1)
    h1 = torch.cat([x1, torch.ones_like(x1[..., :1])], -1)
    design = (h1[..., :, None] * h0[..., None, :]).reshape(3, n, 9) * w[..., None]
    design = torch.cat([design, design.new_zeros(3, max(0, 9 - n), 9)], 1)
    ref = essential._least_squares_candidates(design)
    for b in range(3):
        real_ours = ours[b][torch.isfinite(ours[b]).flatten(1).all(1)].flatten(1)
        real_ref = ref[b][torch.isfinite(ref[b]).flatten(1).all(1)].flatten(1)
        assert len(real_ours) == len(real_ref) > 0
        cos = (real_ref @ real_ours.T).abs().max(1).values  # unit Frobenius norm: |cos| = 1 for the same E
        assert float((1 - cos).max()) < 1e-10
        if b == 0:  # noise-free: five pairs fix the null space, and every candidate fits them; more pairs
            # leave one exact candidate (the others come from the three least-squares directions)
            res = torch.einsum("ni,kij,nj->kn", h1[b], real_ours.view(-1, 3, 3), h0[b]).abs().amax(1)
            assert float(res.max() if n == 5 else res.min()) < 1e-8
