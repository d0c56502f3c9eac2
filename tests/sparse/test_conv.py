"""Sparse convs against dense references: forward, backward, gradcheck, borders, batches, empty sets."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from coffee.sparse import (
    SparseConv2d,
    SparseConvTranspose2d,
    SparseTensor,
    SubmanifoldConv2d,
    downsample,
    sparse_conv2d,
    sparse_conv_transpose2d,
    strided_kernel_map,
    submanifold_conv2d,
    submanifold_kernel_map,
)
from tests.sparse.helpers import dense_strided_conv, dense_transposed_conv, grads, random_sparse, read_at


def _tol(dtype: torch.dtype) -> dict:
    return {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}


@pytest.mark.parametrize(("kernel_size", "dilation"), [(3, 1), (1, 1), (5, 1), ((3, 5), 1), (3, 2), (2, 1)])
@pytest.mark.parametrize(("height", "width"), [(7, 9), (16, 16), (1, 5)])
def test_submanifold_equals_dense(kernel_size, dilation, height, width, device, dtype):
    x = random_sparse(2, 3, height, width, dtype=dtype, device=device)
    conv = SubmanifoldConv2d(3, 4, kernel_size, dilation=dilation).to(device, dtype)
    kh, kw = conv.kernel_size
    y = conv(x)
    assert torch.equal(y.coords, x.coords)  # rows in the input's order
    ref = read_at(
        F.conv2d(x.dense(), conv.weight, conv.bias, padding=(dilation * (kh // 2), dilation * (kw // 2)),
                 dilation=dilation),
        x.coords,
    )  # fmt: skip
    torch.testing.assert_close(y.feats, ref, **_tol(dtype))
    g = torch.randn_like(ref)
    params = [x.feats, conv.weight, conv.bias]
    for a, b in zip(grads(y.feats, g, params), grads(ref, g, params)):
        torch.testing.assert_close(a, b, **_tol(dtype))


@pytest.mark.parametrize(
    ("kernel_size", "stride", "padding", "dilation"),
    [(2, 2, None, 1), (3, 2, None, 1), (1, 2, None, 1), (3, 3, None, 1), (3, 2, 0, 1), (3, 2, None, 2)],
)
@pytest.mark.parametrize(("height", "width"), [(7, 9), (8, 8), (5, 1)])
def test_strided_equals_dense(kernel_size, stride, padding, dilation, height, width, device, dtype):
    x = random_sparse(2, 3, height, width, dtype=dtype, device=device)
    conv = SparseConv2d(3, 5, kernel_size, stride, padding, dilation).to(device, dtype)
    y = conv(x)
    # The site rule: exactly the floor(site / s) of the active sites, sorted.
    want = torch.unique(torch.cat([x.coords[:, :1], x.coords[:, 1:] // stride], 1), dim=0)
    assert torch.equal(y.coords, want)
    assert y.spatial_shape == (-(-height // stride), -(-width // stride))
    assert y.stride == stride
    ref = read_at(
        dense_strided_conv(x.dense(), conv.weight, conv.bias, stride, conv.padding, dilation), y.coords
    )
    torch.testing.assert_close(y.feats, ref, **_tol(dtype))
    g = torch.randn_like(ref)
    params = [x.feats, conv.weight, conv.bias]
    for a, b in zip(grads(y.feats, g, params), grads(ref, g, params)):
        torch.testing.assert_close(a, b, **_tol(dtype))


@pytest.mark.parametrize(
    ("kernel_size", "stride", "padding"), [(2, 2, None), (3, 2, None), (1, 2, None), (3, 3, None), (4, 2, 1)]
)
@pytest.mark.parametrize(("height", "width"), [(7, 9), (8, 8)])
def test_transposed_restores_sites_and_equals_dense(
    kernel_size, stride, padding, height, width, device, dtype
):
    fine = random_sparse(2, 3, height, width, dtype=dtype, device=device)
    down = SparseConv2d(3, 4, kernel_size, stride, padding).to(device, dtype)
    up = SparseConvTranspose2d(4, 6, kernel_size, stride, padding).to(device, dtype)
    coarse = down(fine)
    y = up(coarse, fine)
    assert torch.equal(y.coords, fine.coords) and y.spatial_shape == fine.spatial_shape
    assert y.stride == fine.stride
    ref = read_at(
        dense_transposed_conv(coarse.dense(), up.weight, up.bias, stride, up.padding, fine.spatial_shape),
        fine.coords,
    )
    torch.testing.assert_close(y.feats, ref, **_tol(dtype))
    g = torch.randn_like(ref)
    params = [fine.feats, down.weight, up.weight, up.bias]
    for a, b in zip(grads(y.feats, g, params), grads(ref, g, params)):
        torch.testing.assert_close(a, b, **_tol(dtype))


def test_transposed_is_adjoint_of_strided():
    """<A x, y> == <x, A^T y> with the same weights (A^T's weight is A's, in/out swapped in layout)."""
    torch.manual_seed(1)
    fine = random_sparse(2, 3, 9, 11, dtype=torch.float64, requires_grad=False)
    w = torch.randn(4, 3, 3, 3, dtype=torch.float64)
    coarse = sparse_conv2d(fine, w, stride=2)
    c = torch.randn_like(coarse.feats)
    back = sparse_conv_transpose2d(
        coarse.replace_feats(c), fine, w, stride=2
    )  # (Cout=4 -> 3): layout (4, 3, k, k)
    torch.testing.assert_close((coarse.feats * c).sum(), (fine.feats * back.feats).sum())


def test_transposed_onto_a_hand_made_coarse_set():
    """Any set on the coarse grid works (map built afresh), still equal to the dense reference."""
    fine = random_sparse(1, 2, 8, 8, dtype=torch.float64)
    sites = torch.tensor([[0, 3, 3], [0, 0, 1], [0, 2, 0]])
    coarse = SparseTensor(sites, torch.randn(3, 2, dtype=torch.float64), (4, 4), stride=2)
    w = torch.randn(2, 5, 3, 3, dtype=torch.float64)
    y = sparse_conv_transpose2d(coarse, fine, w, stride=2)
    ref = read_at(dense_transposed_conv(coarse.dense(), w, None, 2, (1, 1), (8, 8)), fine.coords)
    torch.testing.assert_close(y.feats, ref)
    with pytest.raises(ValueError, match="spatial_shape"):
        sparse_conv_transpose2d(SparseTensor(coarse.coords, coarse.feats, (5, 4)), fine, w, stride=2)


def test_gradcheck_all_convs():
    torch.manual_seed(2)
    x = random_sparse(2, 2, 5, 6, density=0.4, dtype=torch.float64)
    w = torch.randn(3, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, dtype=torch.float64, requires_grad=True)
    wt = torch.randn(3, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    subm = lambda f, w_, b_: submanifold_conv2d(x.replace_feats(f), w_, b_).feats
    strided = lambda f, w_, b_: sparse_conv2d(x.replace_feats(f), w_, b_, stride=2).feats
    coarse = downsample(x, 2)

    def transposed(f, w_, b_):
        return sparse_conv_transpose2d(coarse.replace_feats(f), x, w_, b_, stride=2).feats

    assert torch.autograd.gradcheck(subm, (x.feats, w, b))
    assert torch.autograd.gradcheck(strided, (x.feats, w, b))
    fc = torch.randn(coarse.num_sites, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        transposed, (fc, wt, torch.randn(2, dtype=torch.float64, requires_grad=True))
    )


def test_images_in_a_batch_do_not_leak():
    x = random_sparse(3, 2, 9, 9, density=0.5, requires_grad=False)
    layers = [SubmanifoldConv2d(2, 3, 5), SparseConv2d(2, 3, 3, 2)]
    up = SparseConvTranspose2d(3, 2, 3, 2)
    outs = [layer(x) for layer in layers] + [up(layers[1](x), x)]
    img1 = x.coords[:, 0] == 1
    feats = x.feats.clone()
    feats[img1] += 10 * torch.randn_like(feats[img1])
    x2 = x.replace_feats(feats)
    outs2 = [layer(x2) for layer in layers] + [up(layers[1](x2), x2)]
    for y, y2 in zip(outs, outs2):
        other = y.coords[:, 0] != 1
        assert torch.equal(y.feats[other], y2.feats[other])
        assert not torch.allclose(y.feats[~other], y2.feats[~other])


def test_empty_set(device):
    x = SparseTensor(torch.zeros(0, 3, dtype=torch.long, device=device),
                     torch.zeros(0, 2, device=device, requires_grad=True), (8, 8), batch_size=2)  # fmt: skip
    subm, down, up = SubmanifoldConv2d(2, 3, 3).to(device), SparseConv2d(2, 3, 3).to(device), None
    up = SparseConvTranspose2d(3, 4, 3).to(device)
    y = subm(x)
    c = down(x)
    z = up(c, x)
    assert y.feats.shape == (0, 3) and c.feats.shape == (0, 3) and z.feats.shape == (0, 4)
    assert c.spatial_shape == (4, 4) and x.dense().shape == (2, 2, 8, 8)
    (y.feats.sum() + z.feats.sum()).backward()
    assert x.feats.grad.shape == (0, 2) and torch.equal(subm.weight.grad, torch.zeros_like(subm.weight))


def test_maps_are_cached_and_shared_by_layers_on_one_set():
    x = random_sparse(1, 2, 10, 10, requires_grad=False)
    y = SubmanifoldConv2d(2, 4, 3)(x)
    z = SubmanifoldConv2d(4, 4, 3)(y)
    assert submanifold_kernel_map(z, 3) is submanifold_kernel_map(x, 3)
    assert submanifold_kernel_map(x, 5) is not submanifold_kernel_map(x, 3)
    c1, c2 = SparseConv2d(2, 3, 3)(x), SparseConv2d(2, 3, 1)(x)
    assert c1.set_id == c2.set_id  # both strided layers land on one coarse set
    assert strided_kernel_map(x, 3, 2)[0] is strided_kernel_map(x, 3, 2)[0]


def test_shared_map_of_another_layer_raises():
    x = random_sparse(1, 2, 10, 10, requires_grad=False)
    kmap3 = submanifold_kernel_map(x, 3)
    with pytest.raises(ValueError, match=r"kernel_size: map has \(3, 3\), layer needs \(5, 5\)"):
        SubmanifoldConv2d(2, 2, 5)(x, kernel_map=kmap3)
    with pytest.raises(ValueError, match="dilation"):
        SubmanifoldConv2d(2, 2, 3, dilation=2)(x, kernel_map=kmap3)
    other = random_sparse(1, 2, 10, 10, requires_grad=False)
    with pytest.raises(ValueError, match="another input coordinate set"):
        SubmanifoldConv2d(2, 2, 3)(other, kernel_map=kmap3)
    with pytest.raises(ValueError, match="kind"):
        SparseConv2d(2, 2, 3, 2)(x, kernel_map=kmap3)
    smap, coarse = strided_kernel_map(x, 3, 2)
    with pytest.raises(ValueError, match="stride"):
        SparseConv2d(2, 2, 3, 3)(x, kernel_map=smap)
    with pytest.raises(ValueError, match="kernel_size"):
        SparseConvTranspose2d(2, 2, 2, 2)(
            coarse.replace_feats(torch.randn(coarse.num_sites, 2)), x, kernel_map=smap
        )
    # The right map is accepted.
    SparseConv2d(2, 2, 3, 2)(x, kernel_map=smap)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="duplicate"):
        x = SparseTensor(torch.tensor([[0, 1, 1], [0, 1, 1]]), torch.randn(2, 1), (4, 4))
        SubmanifoldConv2d(1, 1, 3)(x)
    with pytest.raises(ValueError, match="out of range"):
        SparseTensor(torch.tensor([[0, 4, 1]]), torch.randn(1, 1), (4, 4))
    with pytest.raises(TypeError, match="integer"):
        SparseTensor(torch.tensor([[0.0, 1, 1]]), torch.randn(1, 1), (4, 4))
    with pytest.raises(ValueError, match="input channels"):
        SubmanifoldConv2d(2, 1, 3)(SparseTensor(torch.tensor([[0, 1, 1]]), torch.randn(1, 3), (4, 4)))
    with pytest.raises(ValueError, match=r"\(N, C\)"):
        SparseTensor(torch.tensor([[0, 1, 1]]), torch.randn(2, 1), (4, 4))


def test_autocast_bfloat16_cpu():
    x = random_sparse(2, 4, 12, 12, requires_grad=False)
    subm, down, up = SubmanifoldConv2d(4, 8, 3), SparseConv2d(8, 8, 3), SparseConvTranspose2d(8, 4, 3)
    ref = up(down(subm(x)), x).feats
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = up(down(subm(x)), x).feats
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float(), ref, atol=0.1, rtol=0.05)


def test_dense_round_trip():
    x = random_sparse(2, 3, 5, 7, requires_grad=False)
    back = SparseTensor.from_dense(x.dense(), x.dense().abs().sum(1) > 0)
    order = torch.argsort(x.keys())
    assert torch.equal(back.coords, x.coords[order]) and torch.equal(back.feats, x.feats[order])


def test_torch_compile_does_not_break_it():
    """Map building is excluded from tracing (data-dependent shapes); the result must not change."""
    x = random_sparse(2, 4, 16, 16, requires_grad=False)
    subm, down, up = SubmanifoldConv2d(4, 8, 3), SparseConv2d(8, 8, 3), SparseConvTranspose2d(8, 4, 3)
    fn = lambda t: up(down(subm(t)), t).feats
    ref = fn(x)
    torch._dynamo.reset()
    out = torch.compile(fn, backend="eager")(x)
    torch.testing.assert_close(out, ref)
