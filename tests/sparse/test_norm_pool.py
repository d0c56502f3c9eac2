"""Norms, max pool and ReLU over active sites against dense (masked) references."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from coffee.sparse import (
    SparseBatchNorm,
    SparseInstanceNorm,
    SparseMaxPool2d,
    SparseReLU,
    SparseTensor,
    sparse_batch_norm,
    sparse_instance_norm,
    sparse_max_pool2d,
    submanifold_kernel_map,
)
from tests.sparse.helpers import grads, random_sparse, read_at


def _tol(dtype):
    return {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}


def _mask(x: SparseTensor) -> torch.Tensor:
    m = torch.zeros(x.batch_size, *x.spatial_shape, dtype=torch.bool, device=x.coords.device)
    m[x.coords[:, 0], x.coords[:, 1], x.coords[:, 2]] = True
    return m


def _masked_stats(dense, mask, dims):
    m = mask[:, None].to(dense.dtype)
    count = m.sum(dims, keepdim=True)
    mean = (dense * m).sum(dims, keepdim=True) / count
    var = (((dense - mean) * m) ** 2).sum(dims, keepdim=True) / count
    return mean, var, count


def test_batch_norm_equals_masked_dense(device, dtype):
    x = random_sparse(2, 3, 7, 9, dtype=dtype, device=device)
    bn = SparseBatchNorm(3).to(device, dtype)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 2)
        bn.bias.normal_()
    y = bn(x)
    dense, mask = x.dense(), _mask(x)
    mean, var, count = _masked_stats(dense, mask, (0, 2, 3))
    affine = (dense - mean) / torch.sqrt(var + bn.eps) * bn.weight[:, None, None] + bn.bias[:, None, None]
    ref = read_at(affine, x.coords)
    torch.testing.assert_close(y.feats, ref, **_tol(dtype))
    torch.testing.assert_close(bn.running_mean, 0.1 * mean.flatten(), **_tol(dtype))
    unbiased = var.flatten() * count.flatten() / (count.flatten() - 1)
    torch.testing.assert_close(bn.running_var, 0.9 + 0.1 * unbiased, **_tol(dtype))
    g = torch.randn_like(ref)
    params = [x.feats, bn.weight, bn.bias]
    for a, b in zip(grads(y.feats, g, params), grads(ref, g, params)):
        torch.testing.assert_close(a, b, **_tol(dtype))
    bn.eval()
    ref_eval = (x.feats - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps) * bn.weight + bn.bias
    torch.testing.assert_close(bn(x).feats, ref_eval, **_tol(dtype))


def test_batch_norm_gradcheck():
    x = random_sparse(2, 3, 5, 6, dtype=torch.float64)
    w = torch.rand(3, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, dtype=torch.float64, requires_grad=True)
    fn = lambda f, w_, b_: sparse_batch_norm(x.replace_feats(f), None, None, w_, b_, training=True).feats
    assert torch.autograd.gradcheck(fn, (x.feats, w, b))


def test_batch_norm_one_or_no_site_in_training():
    bn = SparseBatchNorm(2)
    one = SparseTensor(torch.tensor([[0, 1, 1]]), torch.randn(1, 2), (3, 3))
    torch.testing.assert_close(bn(one).feats, bn.bias[None].expand(1, 2))
    assert torch.equal(bn.running_mean, torch.zeros(2))
    empty = SparseTensor(torch.zeros(0, 3, dtype=torch.long), torch.zeros(0, 2), (3, 3))
    assert bn(empty).feats.shape == (0, 2)


def test_instance_norm_per_image(device, dtype):
    x = random_sparse(3, 4, 6, 7, dtype=dtype, device=device)
    norm = SparseInstanceNorm(4).to(device, dtype)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 2)
        norm.bias.normal_()
    y = norm(x)
    dense, mask = x.dense(), _mask(x)
    mean, var, _ = _masked_stats(dense, mask, (2, 3))
    ref = read_at((dense - mean) / torch.sqrt(var + norm.eps) * norm.weight[:, None, None]
                  + norm.bias[:, None, None], x.coords)  # fmt: skip
    torch.testing.assert_close(y.feats, ref, **_tol(dtype))
    g = torch.randn_like(ref)
    params = [x.feats, norm.weight, norm.bias]
    for a, b in zip(grads(y.feats, g, params), grads(ref, g, params)):
        torch.testing.assert_close(a, b, **_tol(dtype))
    # Image 0 does not see image 1.
    feats = x.feats.detach().clone()
    feats[x.coords[:, 0] == 1] *= 7
    y2 = norm(x.replace_feats(feats))
    keep = x.coords[:, 0] != 1
    torch.testing.assert_close(y2.feats[keep], y.feats[keep], **_tol(dtype))


def test_instance_norm_gradcheck_and_bfloat16():
    x = random_sparse(2, 2, 4, 5, dtype=torch.float64)
    w = torch.rand(2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda f, w_: sparse_instance_norm(x.replace_feats(f), w_).feats, (x.feats, w)
    )
    xb = x.replace_feats(x.feats.detach().to(torch.bfloat16))
    out = sparse_instance_norm(xb)
    assert out.feats.dtype == torch.bfloat16
    torch.testing.assert_close(
        out.feats.double(), sparse_instance_norm(x).feats.detach(), atol=0.05, rtol=0.02
    )


def _dense_max_pool(x: SparseTensor, k: int, s: int, p: int) -> torch.Tensor:
    dense = torch.where(_mask(x)[:, None], x.dense(), torch.full((), -torch.inf, dtype=x.feats.dtype))
    h, w = x.spatial_shape
    if s == 1:
        return F.max_pool2d(F.pad(dense, (p, p, p, p), value=-torch.inf), k, 1)
    hc, wc = -(-h // s), -(-w // s)
    padded = F.pad(dense, (p, max(0, (wc - 1) * s + k - w - p), p, max(0, (hc - 1) * s + k - h - p)),
                   value=-torch.inf)  # fmt: skip
    return F.max_pool2d(padded, k, s)[..., :hc, :wc]


@pytest.mark.parametrize(("k", "s"), [(2, 2), (3, 2), (3, 1), (5, 1), (3, 3)])
@pytest.mark.parametrize(("height", "width"), [(7, 9), (8, 8)])
def test_max_pool_equals_dense(k, s, height, width, device, dtype):
    x = random_sparse(2, 3, height, width, dtype=dtype, device=device)
    pool = SparseMaxPool2d(k, s)
    y = pool(x)
    if s == 1:
        assert torch.equal(y.coords, x.coords)
    p = max(0, min((k - 1) // 2, k - s)) if s > 1 else k // 2
    ref = read_at(_dense_max_pool(x, k, s, p), y.coords)
    torch.testing.assert_close(y.feats, ref, **_tol(dtype))
    g = torch.randn_like(ref)
    for a, b in zip(grads(y.feats, g, [x.feats]), grads(ref, g, [x.feats])):
        torch.testing.assert_close(a, b, **_tol(dtype))


def test_max_pool_gradcheck_batches_and_shared_map():
    x = random_sparse(2, 2, 6, 7, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda f: sparse_max_pool2d(x.replace_feats(f), 2).feats, (x.feats,))
    feats = x.feats.detach().clone()
    feats[x.coords[:, 0] == 1] += 5
    a, b = sparse_max_pool2d(x, 2), sparse_max_pool2d(x.replace_feats(feats), 2)
    keep = a.coords[:, 0] == 0
    assert torch.equal(a.feats[keep], b.feats[keep]) and not torch.equal(a.feats[~keep], b.feats[~keep])
    with pytest.raises(ValueError, match="kernel_size"):
        SparseMaxPool2d(5, 1)(x, kernel_map=submanifold_kernel_map(x, 3))
    empty = SparseTensor(torch.zeros(0, 3, dtype=torch.long), torch.zeros(0, 2), (5, 5))
    assert SparseMaxPool2d(2)(empty).feats.shape == (0, 2)


def test_relu():
    x = random_sparse(1, 3, 4, 4)
    y = SparseReLU()(x)
    assert torch.equal(y.feats, x.feats.clamp(min=0)) and y.set_id == x.set_id
