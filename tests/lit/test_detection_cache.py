"""DetectionCache: a cached batch gives what the uncached pass gives, in any batch composition."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch

from coffee.feature.shadow import ShadowKeypoints
from coffee.lit import CoffeeModule
from coffee.matching.ground_truth import GroundTruth
from tests.lit.test_module import SMALL, _batch, _twice_finer


def _rows(x: torch.Tensor, b: int, n: int, m: int | None = None) -> torch.Tensor:
    if x.dim() == 1:  # a per-frame field (ShadowKeypoints.edge_threshold)
        return x[b]
    return x[b, :n] if m is None else x[b, :n, :m]


def _assert_rows_agree(got: torch.Tensor, want: torch.Tensor, name: str) -> None:
    """Integer and boolean fields (sites, masks, indices) exactly; floats to float32 rounding.

    The cache holds rows computed in another batch composition, and the detector's convolutions and the
    ground truth's projections take other kernel paths for other batch shapes on some CPUs (AVX-512 against
    AVX2): the same rows then differ in the last bits, never by more than a few ulps of their magnitude.
    """
    if got.is_floating_point():
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5, equal_nan=True, msg=name)
    else:
        assert torch.equal(got, want), name


@pytest.mark.parametrize(("support", "resample"), [("keypoints", False), ("edges", False), ("edges", True)])
def test_cached_pass_equals_uncached(tiny_pairs_root, support, resample):
    """Fill the cache with batches [0, 1] and [2, 3], read it back as [3, 0]: same rows, same loss (also
    when training resamples to the working scale: the cache then holds the working frames' detections)."""
    config = {**SMALL, "descriptor": {**SMALL["descriptor"], "support": support}}
    scale = _twice_finer(tiny_pairs_root) if resample else None
    module = CoffeeModule(**config, working_scale=scale, train_at_working_scale=resample).eval()
    assert module.detection_cache is not None and len(module.detection_cache) == 0
    with torch.no_grad():
        module.forward_pair(_batch(tiny_pairs_root, "train", [0, 1]), split="train")
        module.forward_pair(_batch(tiny_pairs_root, "train", [2, 3]), split="train")
        assert len(module.detection_cache) == 4
        batch = _batch(tiny_pairs_root, "train", [3, 0])
        cached = module.forward_pair(batch, split="train")
        fresh = module.forward_pair(batch)  # no split: computed, not looked up
        loss_cached, _ = module.compute_loss(cached, batch)
        loss_fresh, _ = module.compute_loss(fresh, batch)
    # Padding widths may differ (the fresh pass pads to its own batch); the real rows must agree.
    for b in range(2):
        n0 = int(fresh.keypoints0.mask[b].sum())
        n1 = int(fresh.keypoints1.mask[b].sum())
        assert n0 > 0 and n1 > 0
        assert int(cached.keypoints0.mask[b].sum()) == n0
        for f in fields(ShadowKeypoints):
            a, c = getattr(fresh.keypoints0.detections, f.name), getattr(cached.keypoints0.detections, f.name)
            _assert_rows_agree(_rows(c, b, n0), _rows(a, b, n0), f.name)
        for f in fields(GroundTruth):
            a, c = getattr(fresh.ground_truth, f.name), getattr(cached.ground_truth, f.name)
            n = n1 if f.name.endswith("1") else n0
            m = n1 if f.name == "assignment" else None
            # NaN marks an unknown depth (projected*): equal where both are NaN.
            _assert_rows_agree(_rows(c, b, n, m), _rows(a, b, n, m), f.name)
        if support == "edges":  # the edge sites are cached too
            m0 = int(fresh.keypoints0.support.mask[b].sum())
            assert m0 > n0 and int(cached.keypoints0.support.mask[b].sum()) == m0
            for f in fields(ShadowKeypoints):
                a, c = getattr(fresh.keypoints0.support, f.name), getattr(cached.keypoints0.support, f.name)
                _assert_rows_agree(_rows(c, b, m0), _rows(a, b, m0), f.name)
        else:
            assert cached.keypoints0.support is None
        assert torch.allclose(_rows(fresh.descriptors0, b, n0), _rows(cached.descriptors0, b, n0), atol=1e-5)
    assert int(fresh.ground_truth.assignment.sum()) > 0
    torch.testing.assert_close(loss_cached, loss_fresh, rtol=1e-4, atol=1e-5)


def test_cache_gradients_flow_and_splits_are_apart(tiny_pairs_root):
    """A cached training batch still trains the descriptor; val and train keep separate entries."""
    module = CoffeeModule(**SMALL, working_scale=None).train()
    batch = _batch(tiny_pairs_root, "train", [0, 1])
    module.forward_pair(batch, split="train")
    pair = module.forward_pair(batch, split="train", augment=True)
    loss, _ = module.compute_loss(pair, batch)
    loss.backward()
    grads = [p.grad for p in module.descriptor.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)
    assert module.detection_cache.lookup("val", [0, 1]) is None
    assert module.detection_cache.lookup("train", [0, 1]) is not None


def test_no_cache_when_detector_trains_or_turned_off():
    assert CoffeeModule(**SMALL, train_detector=True, working_scale=None).detection_cache is None
    assert CoffeeModule(**SMALL, cache_detections=False, working_scale=None).detection_cache is None
