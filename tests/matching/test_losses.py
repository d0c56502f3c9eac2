"""Matching losses: hand-computed small cases, ignoring, deep supervision, gradients."""

from __future__ import annotations

import pytest
import torch

from coffee.matching import (
    CoffeeGlue,
    GroundTruth,
    build_matching_loss,
    lightglue_nll_loss,
    paper_matching_loss,
)
from coffee.matching.losses import confidence_loss, paper_target


def _gt(matches0, matches1, assignment) -> GroundTruth:
    m0 = torch.tensor(matches0)
    m1 = torch.tensor(matches1)
    a = torch.tensor(assignment, dtype=torch.bool)
    b, n = m0.shape
    m = m1.shape[1]
    nan = torch.full((b, n, 2), float("nan"))
    return GroundTruth(m0, m1, a, nan, torch.full((b, m, 2), float("nan")), torch.zeros(b, n),
                       torch.zeros(b, m), m0 >= 0, m1 >= 0)  # fmt: skip


def _S(dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    return -torch.rand(1, 3, 3, generator=g, dtype=dtype) * 3  # any log values: the loss is linear in S


def test_paper_loss_2x2_by_hand() -> None:
    S = _S().requires_grad_()
    gt = _gt([[1, -1]], [[-1, 0]], [[[0, 1], [0, 0]]])
    out = paper_matching_loss(S, gt, noise=0.1)
    s = S.detach()[0]
    # T = 0.9 G + 0.1 * 1/2 on the 2x2 block; dustbins: row 0 -> 0, row 1 -> 0.9, col 0 -> 0.9, col 1 -> 0.
    expected = -(
        0.05 * s[0, 0] + 0.95 * s[0, 1] + 0.05 * s[1, 0] + 0.05 * s[1, 1] + 0.9 * s[1, 2] + 0.9 * s[2, 0]
    )
    assert out.per_sample.shape == (1,)
    assert torch.allclose(out.per_sample[0], expected)
    assert torch.allclose(out.total, expected)
    out.total.backward()
    T = torch.tensor([[0.05, 0.95, 0.0], [0.05, 0.05, 0.9], [0.9, 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(S.grad[0], -T)  # dL/dS = -T
    # Normalised by the target's total mass, T.sum() = 2.9.
    norm = paper_matching_loss(S.detach(), gt, noise=0.1, normalize="target")
    assert torch.allclose(norm.total, expected / 2.9)


def test_paper_loss_ignores_minus_two() -> None:
    S = _S()
    gt = _gt([[1, -2]], [[-1, 0]], [[[0, 1], [0, 0]]])
    out = paper_matching_loss(S, gt, noise=0.1)
    s = S[0]
    # Row 1 ignored: N' = 1, M' = 2, U = 1/2 on row 0 only; column dustbins 0.95 and 0.05.
    expected = -(0.05 * s[0, 0] + 0.95 * s[0, 1] + 0.95 * s[2, 0] + 0.05 * s[2, 1])
    assert torch.allclose(out.total, expected)
    S2 = S.clone()
    S2[0, 1] = -100.0  # an ignored row does not count
    assert torch.allclose(paper_matching_loss(S2, gt, noise=0.1).total, expected)


def test_paper_target_is_a_distribution_per_row_and_column() -> None:
    gt = _gt([[1, -1, 0]], [[2, 0]], [[[0, 1], [0, 0], [1, 0]]])  # N=3 > M=2
    v0, v1 = gt.matches0 != -2, gt.matches1 != -2
    for mode in ("uniform", "random"):
        T = paper_target(gt, v0, v1, noise=0.2, noise_mode=mode, generator=torch.Generator().manual_seed(0))
        assert (T >= 0).all()
        assert torch.allclose(T[0, :3].sum(-1), torch.ones(3))
        assert torch.allclose(T[0, :, :2].sum(0), torch.ones(2))
    with pytest.raises(ValueError, match="noise"):
        paper_target(gt, v0, v1, noise=1.5)


def test_lightglue_nll_2x2_by_hand() -> None:
    S = _S()
    gt = _gt([[1, -1]], [[-1, 0]], [[[0, 1], [0, 0]]])
    out = lightglue_nll_loss(S, gt)
    s = S[0]
    expected = 0.5 * -s[0, 1] + 0.5 * -(s[1, 2] + s[2, 0]) / 2
    assert torch.allclose(out.total, expected)
    assert torch.allclose(out.terms["nll_pos"][0], -s[0, 1])
    # -2 on both sides removes the negatives of row 1 and column 0.
    gt2 = _gt([[1, -2]], [[-2, 0]], [[[0, 1], [0, 0]]])
    assert torch.allclose(lightglue_nll_loss(S, gt2).total, 0.5 * -s[0, 1])


def test_deep_supervision_weighting() -> None:
    g = torch.Generator().manual_seed(1)
    la = [-torch.rand(2, 3, 4, generator=g, dtype=torch.float64) for _ in range(3)]
    gt = _gt([[2, -1], [-1, -2]], [[-1, -1, 0], [-1, -2, -1]], [[[0, 0, 1], [0, 0, 0]], [[0, 0, 0]] * 2])
    single = [lightglue_nll_loss(x, gt).per_sample for x in la]
    mean = lightglue_nll_loss(la, gt)
    assert mean.per_sample.shape == (2,)
    assert torch.allclose(mean.per_sample, sum(single) / 3)
    gamma = lightglue_nll_loss(la, gt, gamma=0.5)
    assert torch.allclose(gamma.per_sample, (0.25 * single[0] + 0.5 * single[1] + single[2]) / 1.75)
    assert torch.allclose(gamma.total, gamma.per_sample.mean())
    # Sample 1 has no positives: its loss is the negatives' term only (no division by zero).
    assert torch.isfinite(mean.per_sample).all()


def test_confidence_loss_by_hand() -> None:
    # Layer 0 agrees with the final layer on point 0 of each image and disagrees on point 1.
    final = torch.log(torch.tensor([[[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.0]]]))
    early = torch.log(torch.tensor([[[0.8, 0.1, 0.1], [0.8, 0.1, 0.1], [0.1, 0.8, 0.0]]]))
    c0, c1 = torch.tensor([[2.0, -1.0]]), torch.tensor([[0.5, 3.0]])
    v = torch.ones(1, 2, dtype=torch.bool)
    out = confidence_loss([c0], [c1], [early, final], v, v)
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    # columns: final argmax over rows incl. dustbin: col 0 -> 0, col 1 -> 1; early: col 0 -> 0, col 1 -> 2.
    want0 = bce(c0, torch.tensor([[1.0, 0.0]]))
    want1 = bce(c1, torch.tensor([[1.0, 0.0]]))
    assert torch.allclose(out, ((want0 + want1) / 2)[None])


def _padded_pair(dim: int = 32):
    torch.manual_seed(0)
    kpts0, kpts1 = torch.rand(2, 12, 2) * 60, torch.rand(2, 10, 2) * 60
    desc0 = torch.randn(2, 12, dim, requires_grad=True)
    desc1 = torch.randn(2, 10, dim, requires_grad=True)
    mask0 = torch.ones(2, 12, dtype=torch.bool)
    mask0[1, 8:] = False
    mask1 = torch.ones(2, 10, dtype=torch.bool)
    m0 = torch.full((2, 12), -1)
    m1 = torch.full((2, 10), -1)
    a = torch.zeros(2, 12, 10, dtype=torch.bool)
    for b, (i, j) in [(0, (0, 3)), (0, (5, 1)), (1, (2, 2)), (1, (7, 9))]:
        m0[b, i], m1[b, j], a[b, i, j] = j, i, True
    m0[1, 8:] = -2
    m0[0, 11] = -2
    gt = GroundTruth(m0, m1, a, torch.zeros(2, 12, 2), torch.zeros(2, 10, 2), torch.zeros(2, 12),
                     torch.zeros(2, 10), m0 >= 0, m1 >= 0)  # fmt: skip
    return kpts0, kpts1, desc0, desc1, mask0, mask1, gt


@pytest.mark.parametrize("name", ["paper", "lightglue"])
def test_losses_on_matcher_output_gradients(name: str) -> None:
    kpts0, kpts1, desc0, desc1, mask0, mask1, gt = _padded_pair()
    model = CoffeeGlue(descriptor_dim=32, n_layers=2, num_heads=2, input_dim=32).train()
    size = torch.tensor([64.0, 64.0])
    out = model(kpts0, kpts1, desc0, desc1, size, size, mask0, mask1)
    loss = build_matching_loss(name)(out, gt)
    assert loss.per_sample.shape == (2,) and loss.total.shape == ()
    assert torch.isfinite(loss.per_sample).all()
    loss.total.backward()
    for t in (desc0, desc1):
        assert t.grad is not None and torch.isfinite(t.grad).all()
    assert float(desc0.grad[0].abs().sum()) > 0
    assert float(desc0.grad[1, 8:].abs().sum()) == 0  # padding gets no gradient
    if name == "lightglue":
        assert model.log_assignment[0].final_proj.weight.grad is not None  # deep supervision
        assert model.token_confidence[0].token[0].weight.grad.abs().sum() > 0  # confidence loss


def test_build_matching_loss_unknown() -> None:
    with pytest.raises(ValueError, match="unknown matching loss"):
        build_matching_loss("focal")
    assert build_matching_loss("paper", noise=0.2).noise == 0.2


def test_shape_mismatch_raises() -> None:
    gt = _gt([[1, -1]], [[-1, 0]], [[[0, 1], [0, 0]]])
    with pytest.raises(ValueError, match="does not fit"):
        paper_matching_loss(torch.zeros(1, 4, 3), gt)
