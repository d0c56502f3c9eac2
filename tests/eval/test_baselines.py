"""Classical baselines on a synthetic textured pair related by a known homography (learned ones:
test_learned.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from coffee.eval import baselines as B
from coffee.matching import metrics as M

H_TRUE = np.array([[0.98, -0.12, 14.0], [0.10, 0.97, -6.0], [1e-4, -5e-5, 1.0]])


def _texture(size: int = 192, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for sigma in (1.0, 2.5, 6.0):  # blobs at several scales: corners and blobs for every detector
        img += cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), sigma) * sigma
    img -= img.min()
    return img / img.max()


def _pair():
    img0 = _texture()
    img1 = cv2.warpPerspective(img0, H_TRUE, img0.shape[::-1], flags=cv2.INTER_LINEAR)
    return img0, img1


def _homography_gt(kpts0: np.ndarray, kpts1: np.ndarray, size: int = 192, tol: float = 2.0) -> np.ndarray:
    proj = cv2.perspectiveTransform(kpts0.reshape(-1, 1, 2).astype(np.float64), H_TRUE)[:, 0]
    d = np.linalg.norm(proj[:, None] - kpts1[None], axis=-1)
    inside = (proj >= 0).all(1) & (proj < size).all(1)
    return (d < tol) & inside[:, None]


@pytest.fixture(scope="module")
def pair():
    return _pair()


@pytest.mark.parametrize("kind", ["sift", "orb", "akaze"])
def test_opencv_methods_find_the_homography(pair, kind):
    method = B.build_method(kind, max_keypoints=500)
    f0, f1 = (method.detect_and_describe(im) for im in pair)
    assert f0.keypoints.shape[1] == 2 and len(f0.descriptors) == len(f0) == len(f0.scores)
    assert f0.descriptors.dtype == (np.uint8 if kind != "sift" else np.float32)
    matches, scores = method.match(f0, f1, ratio=0.8)
    G = _homography_gt(f0.keypoints, f1.keypoints)
    p, _, _ = M.precision_recall_f1(G, matches)
    assert len(matches) >= 15, f"{kind}: only {len(matches)} matches"
    assert p > 0.7, f"{kind}: precision {p:.2f}"
    # the best-scored matches are the most reliable
    p10, _ = M.precision_at_k(M.match_correctness(G, matches), scores, 10)
    assert p10 >= 0.9


def test_ratio_test_removes_outliers(pair):
    method = B.build_method("sift", max_keypoints=500)
    f0, f1 = (method.detect_and_describe(im) for im in pair)
    G = _homography_gt(f0.keypoints, f1.keypoints)
    m_all, _ = method.match(f0, f1, ratio=1.0)
    m_strict, _ = method.match(f0, f1, ratio=0.7)
    p_all, _, _ = M.precision_recall_f1(G, m_all)
    p_strict, _, _ = M.precision_recall_f1(G, m_strict)
    assert len(m_strict) < len(m_all)
    wrong_all = len(m_all) * (1 - p_all)
    wrong_strict = len(m_strict) * (1 - p_strict)
    assert p_strict > p_all + 0.1 and wrong_strict < 0.5 * wrong_all


def test_match_descriptors_against_brute_force():
    rng = np.random.default_rng(0)
    d0, d1 = rng.normal(size=(30, 8)).astype(np.float32), rng.normal(size=(40, 8)).astype(np.float32)
    matches, scores = B.match_descriptors(d0, d1, ratio=0.9)
    dist = np.linalg.norm(d0[:, None] - d1[None], axis=-1)
    srt = np.sort(dist, axis=1)
    keep = srt[:, 0] < 0.9 * srt[:, 1]
    np.testing.assert_array_equal(matches[:, 0], np.nonzero(keep)[0])
    np.testing.assert_array_equal(matches[:, 1], dist.argmin(1)[keep])
    np.testing.assert_allclose(scores, -srt[keep, 0], rtol=1e-5)
    _, ratio_scores = B.match_descriptors(d0, d1, ratio=0.9, score="ratio")
    np.testing.assert_allclose(ratio_scores, 1 - srt[keep, 0] / srt[keep, 1], rtol=1e-4)
    # Hamming on packed bits
    b0 = rng.integers(0, 256, (10, 4), dtype=np.uint8)
    m, s = B.match_descriptors(b0, b0.copy(), ratio=1.0, binary=True)
    np.testing.assert_array_equal(m, np.stack([np.arange(10)] * 2, 1))
    np.testing.assert_array_equal(s, 0)
    assert len(B.match_descriptors(d0[:0], d1)[0]) == 0
    with pytest.raises(ValueError, match="sizes differ"):
        B.match_descriptors(d0, d1[:, :4])


def test_bad_image_raises():
    method = B.build_method("orb")
    with pytest.raises(ValueError, match="grayscale"):
        method.detect_and_describe(np.zeros((3, 8, 8)))
    with pytest.raises(ValueError, match="NaN"):
        method.detect_and_describe(np.full((8, 8), np.nan))
    with pytest.raises(ValueError, match="unknown"):
        B.build_method("surf")


def test_build_method_composes_the_method_files():
    """One registry: every conf/methods file builds by name, as the evaluation's config builds it."""
    names = B.method_names()
    assert {"sift", "orb", "akaze", "kornia-sift", "disk", "aliked-nn", "xfeat", "dedode", "coffee"} <= set(
        names
    )
    sift = B.build_method("SIFT", max_keypoints=123, ratio=0.7)
    assert isinstance(sift, B.OpenCVMethod) and (sift.max_keypoints, sift.ratio) == (123, 0.7)
    dedode = B.build_method("dedode", weights="/nonexistent/dedode.pth")
    assert "dedode" in dedode.name.lower() and dedode.unavailable


@pytest.mark.slow  # kornia's SIFT takes 1-10 s per image on 2 shared cores
def test_kornia_sift_on_the_pair(pair):
    method = B.build_method("kornia-sift", max_keypoints=300)
    f0, f1 = (method.detect_and_describe(torch.from_numpy(im)[None]) for im in pair)
    matches, _ = method.match(f0, f1, ratio=0.8)
    p, _, _ = M.precision_recall_f1(_homography_gt(f0.keypoints, f1.keypoints), matches)
    assert len(matches) >= 15 and p > 0.7, (len(matches), p)


def test_tune_ratio_picks_the_best_on_validation(pair):
    method = B.build_method("sift", max_keypoints=400)
    samples = [{"image0": pair[0], "image1": pair[1]}]
    gt = lambda s, k0, k1: _homography_gt(k0, k1)
    ratios = (0.5, 0.8, 1.0)
    res = B.tune_ratio(method, samples, ratios=ratios, objective="f1", ground_truth=gt)
    assert set(res.values) == set(ratios)
    assert res.values[res.ratio] == max(res.values.values())
    assert method.ratio == res.ratio
    # recompute the winner's objective independently
    f0, f1 = (method.detect_and_describe(im) for im in pair)
    m, s = method.match(f0, f1, ratio=res.ratio)
    G = _homography_gt(f0.keypoints, f1.keypoints)
    assert res.values[res.ratio] == pytest.approx(
        M.pr_curve(M.match_correctness(G, m), s, int(G.sum())).best_f1
    )
    res_p = B.tune_ratio(method, samples, ratios=ratios, objective="p@10", ground_truth=gt, set_ratio=False)
    assert min(res_p.values.values()) >= 0.0 and max(res_p.values.values()) <= 1.0
    with pytest.raises(ValueError, match="objective"):
        B.tune_ratio(method, samples, objective="auc", ground_truth=gt)
