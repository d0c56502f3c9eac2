"""Photometric changes: the sRGB curve against its standard's values, composition, seeding, bad specs."""

from __future__ import annotations

import numpy as np
import pytest

from coffee.data.photometric import linear_to_srgb, parse_change, srgb_to_linear


def test_srgb_curve_matches_the_standard():
    # IEC 61966-2-1 reference points: 18 % grey encodes to about 0.4614 (118 of 255), the joint at 0.0031308.
    x = np.array([[0.0, 0.0031308, 0.18, 0.5, 1.0]])
    y = linear_to_srgb(x)
    assert y[0, 0] == 0.0 and y[0, -1] == pytest.approx(1.0, abs=1e-12)
    assert y[0, 1] == pytest.approx(12.92 * 0.0031308, abs=1e-6)  # both segments meet there
    assert y[0, 2] == pytest.approx(0.4614, abs=1e-3) and y[0, 3] == pytest.approx(0.7354, abs=1e-3)
    grid = np.linspace(0.0, 1.0, 1001)[None]
    assert np.allclose(srgb_to_linear(linear_to_srgb(grid)), grid, atol=1e-12)
    assert np.all(np.diff(linear_to_srgb(grid)) > 0)  # monotonic


def test_changes_compose_and_quantise():
    rng = np.random.default_rng(1)
    frame = rng.uniform(0.0, 1.0, (32, 40))
    png = parse_change("srgb")(frame)
    assert png.dtype == np.float32 and png.shape == frame.shape
    assert np.allclose(png * 255.0, np.round(png * 255.0), atol=1e-4)  # on the 8-bit levels
    back = parse_change("srgb+linear")(frame)
    assert np.allclose(back, srgb_to_linear(png.astype(np.float64)), atol=1e-6)
    assert np.abs(back - frame).max() < 0.01  # 8-bit sRGB steps are < 1 % of full scale in linear terms
    assert np.array_equal(parse_change("none")(frame), frame.astype(np.float32))
    sat = parse_change("gain:2")(frame)
    assert sat.max() == 1.0 and np.allclose(sat[frame < 0.5], 2 * frame[frame < 0.5], atol=1e-6)
    # A black level: space reads it, full scale stays full scale, and it is affine between.
    lifted = parse_change("offset:0.05")(np.array([[0.0, 0.5, 1.0]]))
    assert np.allclose(lifted, [[0.05, 0.525, 1.0]], atol=1e-7)


def test_blur_is_a_gaussian_psf():
    frame = np.zeros((41, 41))
    frame[20, 20] = 1.0
    out = parse_change("blur:2").steps[0](frame, None)
    yy, xx = np.mgrid[:41, :41]
    g = np.exp(-((yy - 20) ** 2 + (xx - 20) ** 2) / (2 * 2.0**2))
    assert np.allclose(out, g / g.sum(), atol=2e-4) and out.sum() == pytest.approx(1.0, abs=1e-3)


def test_noise_is_seeded_and_clipped():
    frame = np.full((64, 64), 0.5)
    a = parse_change("noise:0.05")(frame, np.random.default_rng(3))
    b = parse_change("noise:0.05")(frame, np.random.default_rng(3))
    c = parse_change("noise:0.05")(frame, np.random.default_rng(4))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert float(np.std(a)) == pytest.approx(0.05, rel=0.1)
    assert parse_change("noise:1")(frame).min() >= 0.0 and parse_change("noise:1")(frame).max() <= 1.0


@pytest.mark.parametrize(
    "spec",
    ["sharpen", "blur", "blur:x", "blur:0", "gain:-1", "srgb:2", "noise:nan", "offset:1", "offset:0", ""],
)
def test_bad_specs_say_what_is_wrong(spec):
    with pytest.raises(ValueError, match="change"):
        parse_change(spec)


def test_bad_frames_are_refused():
    with pytest.raises(ValueError, match=r"\(H,W\)"):
        parse_change("none")(np.zeros((2, 8, 8)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        srgb_to_linear(np.full((4, 4), 2.0))
    with pytest.raises(ValueError, match="finite"):
        linear_to_srgb(np.full((4, 4), np.nan))
