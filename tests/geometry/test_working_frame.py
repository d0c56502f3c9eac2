"""The working frame: body measurement, exact crop + scale intrinsics, resampling that lands where K' says."""

from __future__ import annotations

import math

import pytest
import torch

from coffee.geometry.working_frame import (
    NoBodyError,
    WorkingFrame,
    WorkingFrameSampler,
    WorkingScale,
    _erode,
    calibrate_working_scale,
    measure_body,
    to_working_frame,
)


def _blob(h: int, w: int, centre: tuple[float, float], sigma: float, dtype=torch.float64) -> torch.Tensor:
    """(1,1,H,W) Gaussian spot of peak 0.8 at the sub-pixel xy ``centre`` (pixel-centre convention)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    r2 = (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2
    return (0.8 * torch.exp(-r2 / (2 * sigma**2)))[None, None]


def _centroid(img: torch.Tensor, floor: float) -> torch.Tensor:
    """Intensity-weighted xy centroid of the pixels above ``floor`` of a (1,1,H,W) image."""
    h, w = img.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(h, dtype=img.dtype), torch.arange(w, dtype=img.dtype), indexing="ij")
    wgt = (img[0, 0] - floor).clamp(min=0)
    return torch.stack([(wgt * xs).sum(), (wgt * ys).sum()]) / wgt.sum()


def _frame(scale: float, origin: tuple[float, float], dtype=torch.float64) -> WorkingFrame:
    size = torch.tensor([[256.0, 256.0]], dtype=dtype)
    return WorkingFrame(
        torch.tensor([scale], dtype=dtype), torch.tensor([origin], dtype=dtype), torch.ones(1, dtype=dtype),
        torch.tensor([[1024.0, 768.0]], dtype=dtype), size,
    )  # fmt: skip


@pytest.mark.parametrize(("scale", "origin"), [(1.0, (0.0, 0.0)), (0.25, (-13.0, 40.0)), (2.5, (300.0, 7.0))])
def test_intrinsics_follow_the_pixel_map_exactly(scale, origin, dtype):
    """Projecting 3-D points with K' lands exactly where the pixel map sends their projections with K."""
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[[1400.0, 0.0, 511.3], [0.0, 1390.0, 380.7], [0.0, 0.0, 1.0]]], dtype=dtype)
    X = torch.randn(1, 50, 3, generator=g, dtype=dtype) + torch.tensor([0.0, 0.0, 6.0], dtype=dtype)
    frame = _frame(scale, origin, dtype)

    def project(K_, X_):
        uvw = X_ @ K_.transpose(-1, -2)
        return uvw[..., :2] / uvw[..., 2:]

    x = project(K, X)
    u = project(frame.intrinsics(K), X)
    tol = 1e-9 if dtype == torch.float64 else 1e-3
    torch.testing.assert_close(frame.to_working(x), u, atol=tol, rtol=0)
    torch.testing.assert_close(frame.to_image(u), x, atol=tol, rtol=0)


@pytest.mark.parametrize(("size", "centre", "sigma"), [(512, (201.3, 287.8), 20.0), (96, (40.6, 51.2), 4.0)])
def test_resampling_lands_where_the_map_says(size, centre, sigma):
    """A spot's centroid moves through the crop and (anti-aliased) resampling exactly by the pixel map."""
    img = _blob(size, size + 37, centre, sigma)
    K = torch.tensor([[[300.0, 0.0, 150.0], [0.0, 300.0, 140.0], [0.0, 0.0, 1.0]]], dtype=img.dtype)
    scale = WorkingScale(extent=40.0, peak=0.9, size=128)
    work, K_w, frame = to_working_frame(img, K, scale)
    assert work.shape == (1, 1, 128, 128) and work.dtype == img.dtype
    expected = frame.to_working(torch.tensor([[centre]], dtype=img.dtype))[0, 0]
    # The spot's extent (its pixels above 0.15 x peak) becomes ~40 px whatever its input size.
    extent = 2 * sigma * math.sqrt(2 * math.log(1 / 0.15))
    assert float(frame.scale) == pytest.approx(40.0 / extent, rel=0.1)
    torch.testing.assert_close(_centroid(work, 0.05), expected, atol=0.05, rtol=0)
    torch.testing.assert_close(K_w, frame.intrinsics(K))
    # The robust maximum (of the eroded image, a little under a sharp spot's top) becomes the peak.
    assert float(frame.gain) == pytest.approx(0.9 / float(measure_body(img).robust_max[0]))
    assert 0.9 <= float(work.amax()) <= 1.0


@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (2, 1, 2, 7), (1, 1, 37, 20)])
def test_erosion_equals_the_min_pool_with_its_border(shape, dtype):
    torch.manual_seed(0)
    img = torch.rand(shape, dtype=dtype)
    img[..., 0, :] = 0.0  # a dark first row: the border's minimum must come from in-frame neighbours only
    torch.testing.assert_close(_erode(img), -torch.nn.functional.max_pool2d(-img, 3, 1, 1), rtol=0, atol=0)


def test_measure_body_box_ignores_hot_pixels(dtype):
    img = torch.zeros(1, 1, 120, 160, dtype=dtype)
    img[0, 0, 30:71, 50:111] = 0.5  # 61 x 41 px body
    img[0, 0, 5, 5] = img[0, 0, 110, 150] = 1.0  # hot pixels: neither the maximum nor the box
    body = measure_body(img)
    assert bool(body.found[0]) and float(body.robust_max[0]) == pytest.approx(0.5)
    assert body.box[0].tolist() == [50, 30, 110, 70] and float(body.extent[0]) == 61
    torch.testing.assert_close(body.centre[0], torch.tensor([80.0, 50.0], dtype=dtype))


def test_a_training_sized_body_is_resampled_by_about_one():
    img = torch.zeros(1, 1, 256, 256)
    img[0, 0, 60:193, 70:170] = 0.85  # 133 px tall: the reference's median extent
    _, _, frame = to_working_frame(img, torch.eye(3)[None], WorkingScale(extent=133.0, peak=0.867))
    assert float(frame.scale) == pytest.approx(1.0) and float(frame.gain) == pytest.approx(0.867 / 0.85)


def test_a_finer_working_scale_resamples_the_same_body_twice_as_fine():
    img = torch.zeros(1, 1, 256, 256)
    img[0, 0, 60:193, 70:170] = 0.85
    base = WorkingScale(extent=133.0, peak=0.867)
    fine = base.scaled(2.0)
    assert (fine.size, fine.extent, fine.peak, fine.fraction) == (512, 266.0, base.peak, base.fraction)
    out, _, frame = to_working_frame(img, torch.eye(3)[None], fine)
    assert out.shape[-2:] == (512, 512) and float(frame.scale) == pytest.approx(2.0)
    assert base.scaled(1.5).size == 384 and base.scaled(1.0) == base
    with pytest.raises(ValueError, match="positive"):
        base.scaled(0.0)


@pytest.mark.parametrize("case", ["black", "speck"])
def test_no_body_raises_a_value_error_saying_so(case):
    img = torch.zeros(1, 1, 64, 64)
    if case == "speck":
        img[0, 0, 10:12, 10:12] = 0.9  # gone in the 3 x 3 erosion
        img[0, 0, 30:33, 30:33] = 0.9  # a 3 px speck: under min_extent
    with pytest.raises(NoBodyError, match="no body"):
        to_working_frame(img, torch.eye(3)[None], WorkingScale(extent=40.0, peak=0.9))
    assert issubclass(NoBodyError, ValueError)


def test_bad_input_and_config_raise():
    scale = WorkingScale(extent=40.0, peak=0.9)
    with pytest.raises(ValueError, match="image"):
        to_working_frame(torch.zeros(64, 64), torch.eye(3)[None], scale)
    with pytest.raises(ValueError, match="K"):
        to_working_frame(torch.zeros(1, 1, 64, 64), torch.eye(3), scale)
    nan = torch.zeros(1, 1, 64, 64)
    nan[0, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        to_working_frame(nan, torch.eye(3)[None], scale)
    with pytest.raises(ValueError, match="peak"):
        WorkingScale(extent=40.0, peak=0.0)
    with pytest.raises(ValueError, match="extent"):
        WorkingScale(extent=-1.0, peak=0.5)


def test_batch_frames_are_handled_one_by_one_and_the_module_twin_agrees():
    a, b = _blob(200, 200, (80.0, 90.0), 6.0), _blob(200, 200, (120.0, 60.0), 15.0) * 0.1
    img = torch.cat([a, b])
    K = torch.eye(3, dtype=img.dtype).expand(2, 3, 3).clone()
    scale = WorkingScale(extent=50.0, peak=0.8, size=64)
    work, _, frame = WorkingFrameSampler(scale)(img, K)
    assert work.shape == (2, 1, 64, 64) and frame.scale[0] > frame.scale[1]
    assert torch.allclose(work.amax((1, 2, 3)), torch.full((2,), 0.8, dtype=img.dtype), atol=0.02)
    solo, _, f1 = to_working_frame(img[1:], K[1:], scale)
    torch.testing.assert_close(solo, work[1:])
    torch.testing.assert_close(f1.origin, frame.origin[1:])


def test_calibration_gives_the_medians_of_the_estimator():
    frames = [_blob(128, 128, (64.0, 64.0), s)[0] * p for s, p in ((6.0, 0.5), (8.0, 0.9), (10.0, 1.0))]
    cal = calibrate_working_scale(frames)
    assert cal["extent"] == float(measure_body(frames[1][None]).extent[0]) and cal["num_frames"] == 3
    assert cal["peak"] == pytest.approx(float(measure_body(frames[1][None]).robust_max[0]), abs=1e-3)
    assert cal["size"] == 128
    assert WorkingScale(**{k: cal[k] for k in ("extent", "peak", "size", "fraction")}).extent == cal["extent"]
