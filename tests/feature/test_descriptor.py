"""SparseResNetDescriptor: one unit descriptor per keypoint, in order, from 0 to 16k keypoints."""

from __future__ import annotations

import time

import pytest
import torch
import torch.nn.functional as F

from coffee.eval.bench.descriptor import random_curve_keypoints
from coffee.feature import SparseResNetDescriptor
from coffee.feature.shadow import ShadowKeypoints
from coffee.sparse import SparseTensor


def _small(**kw) -> SparseResNetDescriptor:
    """A narrow net of the default depth (keeps CI fast); the default one is tested below too."""
    cfg = dict(stem_width=4, block_widths=(8, 16, 16, 32), decoder_widths=(16, 16, 16), descriptor_dim=32)
    return SparseResNetDescriptor(**{**cfg, **kw})


def _curves(batch: int, n: int, size: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    kps, sizes = zip(*(random_curve_keypoints(n, size, size, g) for _ in range(batch)))
    return torch.stack(kps), torch.stack(sizes)


def test_layer_counts():
    net = SparseResNetDescriptor()
    assert net.num_layers == 17  # stem + 4 bottlenecks x 3 + 4 transposed convs
    assert net.num_conv_layers == 21  # + 4 projection shortcuts
    assert len(net.blocks) == 4 and len(net.decoder) == 4
    authors = SparseResNetDescriptor.authors_layout()
    assert authors.num_conv_layers == 17 and len(authors.blocks) == 3


@pytest.mark.parametrize(("batch", "n", "size"), [(2, 0, 32), (2, 1, 32), (2, 7, 32), (1, 2048, 512)])
def test_one_unit_descriptor_per_keypoint(batch, n, size):
    net = SparseResNetDescriptor().eval()
    kp, sizes = _curves(batch, n, size)
    mask = torch.rand(batch, n) < 0.8
    if n:
        mask[:, 0] = True
    with torch.no_grad():
        d = net(kp, sizes, mask, (size, size))
    assert d.shape == (batch, n, 256)
    norms = d.norm(dim=-1)
    torch.testing.assert_close(norms[mask], torch.ones_like(norms[mask]))
    assert torch.equal(d[~mask], torch.zeros_like(d[~mask]))


@pytest.mark.slow
def test_16k_keypoints():
    net = SparseResNetDescriptor().eval()
    kp, sizes = _curves(1, 16384, 512)
    t0 = time.perf_counter()
    with torch.no_grad():
        d = net(kp, sizes, None, (512, 512))
    assert d.shape == (1, 16384, 256)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(1, 16384))
    assert time.perf_counter() - t0 < 60


def test_order_follows_input_and_duplicates_share_a_site():
    net = _small().eval()
    kp, sizes = _curves(2, 300, 64)
    kp[:, 0] = kp[:, 0].round()
    kp[:, 1] = kp[:, 0] + 0.2  # same pixel as keypoint 0
    with torch.no_grad():
        d = net(kp, sizes, None, (64, 64))
        perm = torch.randperm(300)
        dp = net(kp[:, perm], sizes[:, perm], None, (64, 64))
    torch.testing.assert_close(dp, d[:, perm], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(d[:, 0], d[:, 1])  # one site, one descriptor, given to both


def test_equals_the_network_on_hand_built_sites():
    """Quantisation, dedup (mean of atan(size)) and gather-back, checked against a by-hand version."""
    net = _small(feature_scale=4.0).eval()
    kp = torch.tensor([[[3.2, 5.0], [3.4, 4.8], [10.0, 0.0], [31.0, 31.0], [0.4, 20.6]]])
    sizes = torch.tensor([[2.0, 6.0, 1.0, 3.0, 9.0]])
    # Sites (b, y, x): kp0, kp1 -> (0,5,3); kp2 -> (0,0,10); kp3 -> (0,31,31); kp4 -> (0,21,0). Sorted by key.
    coords = torch.tensor([[0, 0, 10], [0, 5, 3], [0, 21, 0], [0, 31, 31]])
    enc = torch.atan(sizes / 4.0)[0]
    feats = torch.stack([enc[2], (enc[0] + enc[1]) / 2, enc[4], enc[3]])[:, None]
    with torch.no_grad():
        want = F.normalize(net.forward_sparse(SparseTensor(coords, feats, (32, 32))).feats, dim=1)
        got = net(kp, sizes, None, (32, 32))[0]
    torch.testing.assert_close(got, want[[1, 1, 0, 3, 2]])


def test_images_in_a_batch_do_not_leak():
    net = _small().eval()
    kp, sizes = _curves(2, 200, 64)
    with torch.no_grad():
        a = net(kp, sizes, None, (64, 64))
        sizes2 = sizes.clone()
        sizes2[1] = sizes2[1].flip(0)
        kp2 = kp.clone()
        kp2[1] = kp2[1].flip(-1)
        b = net(kp2, sizes2, None, (64, 64))
    assert torch.equal(a[0], b[0]) and not torch.allclose(a[1], b[1])


def test_gradient_reaches_the_first_layer():
    net = _small().train()
    kp, sizes = _curves(2, 150, 64)
    sizes.requires_grad_(True)
    d = net(kp, sizes, None, (64, 64))
    (d * torch.randn_like(d)).sum().backward()
    for p in [net.stem.weight, net.blocks[0].conv1.weight, net.decoder[0].weight, net.decoder[-1].bias]:
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
    assert sizes.grad.abs().sum() > 0


def test_gradcheck_small():
    net = _small(norm="instance").double().eval()
    kp, sizes = _curves(1, 12, 16)
    sizes = sizes.double().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda s: net(kp.double(), s, None, (16, 16)), (sizes,), atol=1e-6, fast_mode=True
    )


def test_masked_padding_may_hold_anything_and_bad_inputs_raise():
    net = _small().eval()
    kp = torch.tensor([[[1.0, 2.0], [float("nan"), 1e9]]])
    sizes = torch.tensor([[3.0, float("nan")]])
    mask = torch.tensor([[True, False]])
    with torch.no_grad():
        d = net(kp, sizes, mask, (8, 8))
    assert torch.equal(d[0, 1], torch.zeros(32))
    with pytest.raises(ValueError, match="NaN"):
        net(kp, sizes, None, (8, 8))
    with pytest.raises(ValueError, match="features"):
        net(kp, torch.ones(1, 2, 3), mask, (8, 8))
    with pytest.raises(ValueError, match="image_size"):
        net(kp, sizes, mask, (8, 8, 1))
    with pytest.raises(TypeError, match="bool"):
        net(kp, sizes, mask.float(), (8, 8))
    with pytest.raises(ValueError, match="decoder_widths"):
        SparseResNetDescriptor(decoder_widths=(128,))


def test_configurable_depth_multichannel_and_autocast():
    net = SparseResNetDescriptor(
        in_channels=2, stem_width=4, block_widths=(16, 32), block_strides=(2, 2), decoder_widths=(16, 16),
        descriptor_dim=64,
    ).eval()  # fmt: skip
    assert net.num_layers == 1 + 2 * 3 + 3
    kp, sizes = _curves(2, 100, 48)
    feats = torch.stack([sizes, sizes.sqrt()], -1)
    with torch.no_grad():
        d = net(kp, feats, None, (48, 48))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            db = net(kp, feats, None, (48, 48))
    assert d.shape == (2, 100, 64) and db.dtype == torch.bfloat16 and torch.isfinite(db.float()).all()
    assert F.cosine_similarity(db.float(), d, dim=-1).min() > 0.95


def _support(kp: torch.Tensor, sizes: torch.Tensor) -> ShadowKeypoints:
    n = kp.shape[:2]
    return ShadowKeypoints(kp, sizes, torch.ones(n), torch.ones(n, dtype=torch.bool), torch.zeros(*n, 2))


def test_edge_support_is_context_that_is_not_described():
    torch.manual_seed(0)
    plain = _small(feature_scale=16.0).eval()
    edges = _small(feature_scale=16.0, support="edges").eval()
    edges.load_state_dict(plain.state_dict())
    kp, sizes = _curves(2, 120, 64)
    kp = kp.round()  # whole pixels, so that a support copy lands on exactly the same sites
    with torch.no_grad():
        ref = plain(kp, sizes, None, (64, 64))
        # Support on the keypoints' own sites adds nothing: those rows average identical features.
        same = edges(kp, sizes, None, (64, 64), support=_support(kp.clone(), sizes.clone()))
        # The rest of the curve (sites the NMS dropped, here every other keypoint) is context.
        sub = edges(kp[:, ::2], sizes[:, ::2], None, (64, 64), support=_support(kp[:, 1::2], sizes[:, 1::2]))
        alone = plain(kp[:, ::2], sizes[:, ::2], None, (64, 64))
    torch.testing.assert_close(same, ref, rtol=1e-5, atol=1e-6)
    assert sub.shape == (2, 60, 32)
    # Eval-mode batch norm: every site is described from the same inputs, so with the support the kept
    # keypoints' descriptors are those of the full curve, not of the sparse set alone.
    torch.testing.assert_close(sub, ref[:, ::2], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(alone, ref[:, ::2], atol=1e-3)


def test_edge_support_gets_a_gradient_and_is_checked():
    net = _small(support="edges").train()
    kp, sizes = _curves(2, 100, 64)
    support_sizes = sizes[:, 50:].clone().requires_grad_(True)
    d = net(kp[:, :50], sizes[:, :50], None, (64, 64), support=_support(kp[:, 50:], support_sizes))
    (d * torch.randn_like(d)).sum().backward()
    assert support_sizes.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="support"):
        net(kp, sizes, None, (64, 64))
    with pytest.raises(ValueError, match="support"):
        _small()(kp, sizes, None, (64, 64), support=_support(kp, sizes))
    with pytest.raises(ValueError, match=r"support\.shadow_size"):
        net(kp, sizes, None, (64, 64), support=_support(kp, sizes[:, :10]))
    with pytest.raises(ValueError, match="support must be one of"):
        _small(support="all")
