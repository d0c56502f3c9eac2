"""CoffeeGlue: agreement with kornia's LightGlue, padding, empty sets, gradients, train/eval."""

from __future__ import annotations

import pytest
import torch
from kornia.feature import LightGlue
from kornia.feature.lightglue import normalize_keypoints as kornia_normalize

from coffee.matching import (
    CoffeeGlue,
    FusedTransformerLayer,
    MatcherOutput,
    masked_log_double_softmax,
    normalize_keypoints,
)

DIM, LAYERS, HEADS = 64, 2, 4
SIZE = torch.tensor([[80.0, 60.0]])


def _inputs(b=2, n=20, m=16, dim=DIM, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    wh = SIZE[0].to(dtype)
    kpts0 = torch.rand(b, n, 2, generator=g, dtype=dtype) * (wh - 1)
    kpts1 = torch.rand(b, m, 2, generator=g, dtype=dtype) * (wh - 1)
    desc0 = torch.randn(b, n, dim, generator=g, dtype=dtype)
    desc1 = torch.randn(b, m, dim, generator=g, dtype=dtype)
    return kpts0, kpts1, desc0, desc1, SIZE.to(dtype).expand(b, -1)


def _pair(model, kpts0, kpts1, desc0, desc1, size):
    return model({
        "image0": {"keypoints": kpts0, "descriptors": desc0, "image_size": size},
        "image1": {"keypoints": kpts1, "descriptors": desc1, "image_size": size},
    })  # fmt: skip


@pytest.mark.parametrize("adaptive", [False, True])
def test_agrees_with_kornia_lightglue(dtype, adaptive: bool) -> None:
    dc, wc = (0.95, 0.99) if adaptive else (-1, -1)
    ref = LightGlue(features=None, descriptor_dim=DIM, n_layers=3, num_heads=HEADS, input_dim=48, flash=False,
                    depth_confidence=dc, width_confidence=wc).to(dtype).eval()  # fmt: skip
    ours = CoffeeGlue(DIM, 3, HEADS, input_dim=48, depth_confidence=dc, width_confidence=wc).to(dtype)
    assert not ours.load_state_dict(ref.state_dict()).missing_keys
    ours.eval()
    inputs = _inputs(dim=48, dtype=dtype)
    with torch.no_grad():
        want = _pair(ref, *inputs)
        got = ours(*inputs, inputs[-1])
    assert isinstance(got, MatcherOutput)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    if not adaptive:
        assert torch.allclose(got.log_assignment, want["log_assignment"], atol=tol, rtol=0)
    assert torch.equal(got.matches0, want["matches0"])
    assert torch.equal(got.matches1, want["matches1"])
    assert torch.allclose(got.scores0, want["matching_scores0"], atol=tol, rtol=0)
    assert got.stop_layer == want["stop"]


def test_keypoint_normalisation() -> None:
    kpts = torch.rand(2, 5, 2) * torch.tensor([79.0, 59.0])
    size = SIZE.expand(2, -1)
    assert torch.allclose(normalize_keypoints(kpts, size), kornia_normalize(kpts, size))
    # Augmented keypoints outside the image keep their geometry; junk is clamped, NaN zeroed.
    far = torch.tensor([[[-20.0, 70.0], [1e9, 0.0], [float("nan"), 3.0]]])
    out = normalize_keypoints(far, SIZE, bound=4.0)
    assert out[0, 0].tolist() == pytest.approx([-1.5, 1.0])
    assert out[0, 1, 0] == 4.0 and out[0, 2, 0] == 0.0
    model = CoffeeGlue(DIM, LAYERS, HEADS, DIM).eval()
    k0, k1, d0, d1, s = _inputs(b=1)
    model(k0 * 1.6 - 20, k1, d0, d1, s, s)  # no range check trips


@pytest.mark.parametrize("mode", ["train", "eval", "eval_adaptive"])
def test_padding_matches_unpadded(mode: str) -> None:
    adaptive = mode == "eval_adaptive"
    model = CoffeeGlue(DIM, 3, HEADS, DIM, depth_confidence=0.9 if adaptive else -1,
                       width_confidence=0.9 if adaptive else -1)  # fmt: skip
    model.train(mode == "train")
    k0, k1, d0, d1, s = _inputs(b=2, n=20, m=16)
    mask0 = torch.ones(2, 20, dtype=torch.bool)
    mask1 = torch.ones(2, 16, dtype=torch.bool)
    mask0[1, 13:] = False
    mask1[0, 10:] = False
    d0 = d0.clone()
    d0[1, 13:] = 1e3  # junk in the padding must not leak
    k0 = k0.clone()
    k0[1, 13:] = float("nan")
    with torch.no_grad():
        out = model(k0, k1, d0, d1, s, s, mask0, mask1)
        alone0 = model(k0[:1], k1[:1, :10], d0[:1], d1[:1, :10], s[:1], s[:1])
        alone1 = model(k0[1:, :13], k1[1:], d0[1:, :13], d1[1:], s[:1], s[:1])
    assert torch.isfinite(out.log_assignment).all()
    la = out.log_assignment
    got0 = torch.cat([la[0, :20, :10], la[0, :20, -1:]], 1)
    want0 = torch.cat([alone0.log_assignment[0, :20, :10], alone0.log_assignment[0, :20, -1:]], 1)
    assert torch.allclose(got0, want0, atol=1e-5)
    assert torch.allclose(la[0, -1, :10], alone0.log_assignment[0, -1, :10], atol=1e-5)
    got1 = torch.cat([la[1, :13, :16], la[1, :13, -1:]], 1)
    want1 = torch.cat([alone1.log_assignment[0, :13, :16], alone1.log_assignment[0, :13, -1:]], 1)
    assert torch.allclose(got1, want1, atol=1e-5)
    assert torch.equal(out.matches0[0], alone0.matches0[0])
    assert torch.equal(out.matches0[1, :13], alone1.matches0[0])
    assert (out.matches0[1, 13:] == -1).all() and (out.matches1[0, 10:] == -1).all()
    assert not (out.matches0[0] >= 10).any()  # never a padded partner
    if mode == "train":
        assert len(out.layer_log_assignments) == 3 and out.layer_log_assignments[-1] is out.log_assignment
        assert len(out.confidence_logits0) == 2 and out.confidence_logits0[0].shape == (2, 20)


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize(("n", "m"), [(0, 7), (5, 0), (0, 0)])
def test_empty_sides(n: int, m: int, train: bool) -> None:
    model = CoffeeGlue(DIM, LAYERS, HEADS, DIM).train(train)
    k0, k1, d0, d1, s = _inputs(b=2, n=n, m=m)
    d0.requires_grad_()
    out = model(k0, k1, d0, d1, s, s)
    assert out.log_assignment.shape == (2, n + 1, m + 1)
    assert torch.isfinite(out.log_assignment).all()
    assert out.matches0.shape == (2, n) and out.matches1.shape == (2, m)
    assert (out.matches0 == -1).all() and (out.matches1 == -1).all()
    assert out.scores0.shape == (2, n) and out.scores1.shape == (2, m)
    if train:
        assert len(out.layer_log_assignments) == LAYERS
        out.log_assignment.sum().backward()  # a batch without points must not break training


def test_fully_padded_sample() -> None:
    model = CoffeeGlue(DIM, LAYERS, HEADS, DIM).train()
    k0, k1, d0, d1, s = _inputs(b=2)
    d0.requires_grad_()
    mask1 = torch.ones(2, 16, dtype=torch.bool)
    mask1[1] = False  # the second pair has no keypoints in image 1
    out = model(k0, k1, d0, d1, s, s, None, mask1)
    assert (out.matches0[1] == -1).all()
    out.log_assignment[:, :-1, -1].sum().backward()
    assert torch.isfinite(d0.grad).all()


def test_gradients_reach_descriptors_and_every_layer() -> None:
    model = CoffeeGlue(DIM, 3, HEADS, input_dim=32).train()
    k0, k1, d0, d1, s = _inputs(dim=32)
    d0.requires_grad_()
    d1.requires_grad_()
    out = model(k0, k1, d0, d1, s, s)
    # Deep supervision: a loss on every layer's assignment reaches every layer and the input projection.
    loss = sum(-la[:, :-1, :].logsumexp(-1).mean() - la.diagonal(dim1=1, dim2=2).mean()
               for la in out.layer_log_assignments)  # fmt: skip
    loss.backward()
    assert d0.grad is not None and float(d0.grad.abs().sum()) > 0
    assert d1.grad is not None and float(d1.grad.abs().sum()) > 0
    for i in range(3):
        assert float(model.transformers[i].self_attn.Wqkv.weight.grad.abs().sum()) > 0
        assert float(model.transformers[i].cross_attn.to_qk.weight.grad.abs().sum()) > 0
        assert float(model.log_assignment[i].final_proj.weight.grad.abs().sum()) > 0
    assert float(model.posenc.Wr.weight.grad.abs().sum()) > 0
    assert float(model.input_proj.weight.grad.abs().sum()) > 0


def test_train_and_eval_agree_without_adaptivity() -> None:
    model = CoffeeGlue(DIM, 3, HEADS, DIM, depth_confidence=-1, width_confidence=-1)
    inputs = _inputs()
    with torch.no_grad():
        train_out = model.train()(*inputs, inputs[-1])
        eval_out = model.eval()(*inputs, inputs[-1])
    assert torch.allclose(train_out.log_assignment, eval_out.log_assignment, atol=1e-6)
    assert torch.equal(train_out.matches0, eval_out.matches0)
    assert eval_out.layer_log_assignments == [] and eval_out.stop_layer == 3


def test_log_assignment_is_log_probability() -> None:
    model = CoffeeGlue(DIM, LAYERS, HEADS, DIM).eval()
    with torch.no_grad():
        inputs = _inputs()
        la = model(*inputs, inputs[-1]).log_assignment.double()
    assert (la <= 1e-6).all()
    # Double softmax with matchability sigma: each real row (column), dustbin included, sums to <= 1, and
    # a row's dustbin is log(1 - sigma_i), so that the matched mass never exceeds sigma_i.
    assert (la[:, :-1, :].logsumexp(-1) <= 1e-6).all()
    assert (la[:, :, :-1].logsumexp(-2) <= 1e-6).all()
    sigma0 = 1 - la[:, :-1, -1].exp()
    assert (la[:, :-1, :-1].exp().sum(-1) <= sigma0 + 1e-6).all()


def test_masked_log_double_softmax_gradcheck() -> None:
    g = torch.Generator().manual_seed(0)
    sim = torch.randn(2, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    z0 = torch.randn(2, 4, 1, generator=g, dtype=torch.float64, requires_grad=True)
    z1 = torch.randn(2, 3, 1, generator=g, dtype=torch.float64, requires_grad=True)
    mask0 = torch.tensor([[True] * 4, [True, True, False, False]])
    mask1 = torch.tensor([[True, True, False], [True] * 3])
    torch.autograd.gradcheck(lambda a, b, c: masked_log_double_softmax(a, b, c, mask0, mask1), (sim, z0, z1))
    torch.autograd.gradcheck(lambda a, b, c: masked_log_double_softmax(a, b, c), (sim, z0, z1))


def test_bad_inputs() -> None:
    model = CoffeeGlue(DIM, LAYERS, HEADS, DIM)
    k0, k1, d0, d1, s = _inputs()
    with pytest.raises(ValueError, match="channels"):
        model(k0, k1, d0[..., :10], d1[..., :10], s, s)
    with pytest.raises(ValueError, match="number of points"):
        model(k0, k1, d0[:, :5], d1, s, s)
    with pytest.raises(ValueError, match="image_size0"):
        model(k0, k1, d0, d1, torch.zeros(2, 3), s)
    with pytest.raises(ValueError, match="mask1"):
        model(k0, k1, d0, d1, s, s, None, torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="divisible"):
        CoffeeGlue(descriptor_dim=30, num_heads=4)


def test_paper_size() -> None:
    model = CoffeeGlue()  # 256 dims, 9 layers, 4 heads
    params = sum(p.numel() for p in model.parameters())
    assert 11.5e6 < params < 12.3e6, params
    ref = LightGlue(features=None, flash=False)
    assert params == sum(p.numel() for p in ref.parameters())
    k0, k1, d0, d1, s = _inputs(b=1, n=24, m=20, dim=256)
    d0.requires_grad_()
    out = model.train()(k0, k1, d0, d1, s, s)
    assert len(out.layer_log_assignments) == 9 and len(out.confidence_logits0) == 8
    out.log_assignment[:, :-1, -1].sum().backward()
    assert torch.isfinite(d0.grad).all()
    with torch.no_grad():
        ev = model.eval()(k0, k1, d0, d1, s, s)
    assert 1 <= ev.stop_layer <= 9


@pytest.mark.parametrize(("dc", "wc"), [(0.95, -1), (-1, 0.99), (0.95, 0.99)])
def test_adaptive_depth_and_width_agree_with_kornia(dc: float, wc: float) -> None:
    ref = LightGlue(features=None, descriptor_dim=DIM, n_layers=4, num_heads=HEADS, input_dim=DIM,
                    flash=False, depth_confidence=dc, width_confidence=wc).eval()  # fmt: skip
    with torch.no_grad():
        for i, tc in enumerate(ref.token_confidence):
            tc.token[0].bias.fill_(10.0 if i == 1 else -10.0)  # everything confident at layer 1 only
        for la in ref.log_assignment:
            la.matchability.bias.fill_(-4.0)  # some points fall under 1 - width_confidence
    ours = CoffeeGlue(DIM, 4, HEADS, DIM, depth_confidence=dc, width_confidence=wc)
    ours.load_state_dict(ref.state_dict())
    ours.eval()
    inputs = _inputs(b=2, n=40, m=30)
    with torch.no_grad():
        want = _pair(ref, *inputs)
        got = ours(*inputs, inputs[-1])
    assert torch.equal(got.matches0, want["matches0"]) and torch.equal(got.matches1, want["matches1"])
    assert torch.allclose(got.scores0, want["matching_scores0"], atol=1e-5)
    assert got.stop_layer == want["stop"]
    assert got.stop_layer == (2 if dc > 0 else 4)
    if dc < 0:
        assert bool((want["prune0"] < want["prune0"].max()).any())  # some points were really pruned


def test_last_layer_only_gives_the_same_assignment() -> None:
    """``layer_outputs = False`` (the paper's loss) skips the other layers' heads, not their transformers."""
    model = CoffeeGlue(DIM, LAYERS, HEADS, DIM).train()
    k0, k1, d0, d1, s = _inputs(b=2)
    full = model(k0, k1, d0, d1, s, s)
    model.layer_outputs = False
    last = model(k0, k1, d0, d1, s, s)
    assert len(full.layer_log_assignments) == LAYERS and len(full.confidence_logits0) == LAYERS - 1
    assert len(last.layer_log_assignments) == 1 and last.confidence_logits0 == []
    torch.testing.assert_close(last.log_assignment, full.log_assignment)
    assert torch.equal(last.matches0, full.matches0)


@pytest.mark.parametrize("b", [1, 2])
def test_fused_layer_equals_kornia_layer(dtype, b: int) -> None:
    model = CoffeeGlue(DIM, 1, HEADS, DIM).to(dtype).eval()
    k0, k1, d0, d1, s = _inputs(b=b, n=23, m=17, dtype=dtype)
    with torch.no_grad():
        for p in model.parameters():  # not the initial biases of zero: the folding must carry them
            p.add_(0.05 * torch.randn_like(p))
        enc0 = model.posenc(normalize_keypoints(k0, s))
        enc1 = model.posenc(normalize_keypoints(k1, s))
        layer = model.transformers[0]
        want = layer(d0, d1, enc0, enc1)
        got = FusedTransformerLayer(layer)(d0, d1, enc0, enc1)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for g, w in zip(got, want):
        assert g.shape == w.shape
        torch.testing.assert_close(g, w, atol=tol, rtol=tol)


def test_fused_layer_with_padding_equals_kornia_at_the_real_points() -> None:
    model = CoffeeGlue(DIM, 1, HEADS, DIM).double().eval()
    k0, k1, d0, d1, s = _inputs(b=3, n=19, m=14, dtype=torch.float64)
    mask0 = torch.ones(3, 19, dtype=torch.bool)
    mask1 = torch.ones(3, 14, dtype=torch.bool)
    mask0[0, 12:] = False
    mask1[1, ::2] = False
    mask1[2] = False  # a side with no real point: image 0 of that pair gets no message
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        enc0 = model.posenc(normalize_keypoints(k0, s))
        enc1 = model.posenc(normalize_keypoints(k1, s))
        layer = model.transformers[0]
        want = layer(d0, d1, enc0, enc1, mask0=mask0[:, None, :, None], mask1=mask1[:, None, :, None])
        got = FusedTransformerLayer(layer)(d0, d1, enc0, enc1, mask0, mask1)
    assert all(torch.isfinite(g).all() for g in got)
    torch.testing.assert_close(got[0][mask0], want[0][mask0], atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(got[1][mask1], want[1][mask1], atol=1e-12, rtol=1e-12)


def test_fused_layer_follows_parameter_updates() -> None:
    """The folded weights are a cache: an in-place update or a loaded state dict must reach them."""
    model = CoffeeGlue(DIM, 1, HEADS, DIM).eval()
    k0, k1, d0, d1, s = _inputs(b=1)
    enc0, enc1 = model.posenc(normalize_keypoints(k0, s)), model.posenc(normalize_keypoints(k1, s))
    layer = model.transformers[0]
    fused = FusedTransformerLayer(layer)
    with torch.inference_mode():
        before = fused(d0, d1, enc0, enc1)[0]
    with torch.no_grad():
        layer.self_attn.out_proj.weight.mul_(3.0)  # as an optimiser step: in place
        want = layer(d0, d1, enc0, enc1)[0]
        got = fused(d0, d1, enc0, enc1)[0]
    assert not torch.allclose(before, want, atol=1e-3)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    other = CoffeeGlue(DIM, 1, HEADS, DIM)
    model.load_state_dict(other.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(fused(d0, d1, enc0, enc1)[0], layer(d0, d1, enc0, enc1)[0])
    with pytest.raises(RuntimeError, match="inference"):
        fused(d0, d1, enc0, enc1)  # gradients on: the folded weights would cut them off


def test_eval_with_gradients_runs_the_kornia_layers() -> None:
    """The fused layers hold no graph: an evaluation forward that wants gradients must not use them."""
    model = CoffeeGlue(DIM, LAYERS, HEADS, DIM, depth_confidence=-1, width_confidence=-1).eval()
    k0, k1, d0, d1, s = _inputs(b=1)
    d0.requires_grad_(True)
    out = model(k0, k1, d0, d1, s, s)
    out.log_assignment[:, :-1, -1].sum().backward()
    assert d0.grad is not None and float(d0.grad.abs().sum()) > 0
    assert float(model.transformers[0].self_attn.out_proj.weight.grad.abs().sum()) > 0
    with torch.no_grad():
        fast = model(k0, k1, d0, d1, s, s)
    torch.testing.assert_close(fast.log_assignment, out.log_assignment.detach(), atol=1e-5, rtol=1e-5)
