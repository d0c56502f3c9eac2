"""Coffee, the object users call: a briefly trained model returns a pose; bad input gives a reason."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from coffee import Coffee
from coffee.geometry import PoseCheck, rotation_error

SMALL = {
    # Dense edges (no NMS): at 128 px a minute's training needs every keypoint it can get.
    "detector": {"max_keypoints": 192, "nms_radius": 0},
    "descriptor": {"descriptor_dim": 64, "block_widths": [8, 16, 32, 64], "decoder_widths": [32, 32, 32]},
    "matcher": {"descriptor_dim": 64, "input_dim": 64, "n_layers": 2, "num_heads": 4},
    "min_gt_matches": 1,
    "augment": False,
    "optimizer": {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": 3e-3},
    "scheduler": None,
    # A minute's training memorises these frames pixel for pixel (even an integer shift of the crop moves
    # the sparse descriptor's stride grid): asked about them as they are, not resampled to a working scale.
    # The working scale's own tests are in tests/test_model.py and tests/geometry/test_working_frame.py.
    "working_scale": None,
}


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    from coffee.data import AsteroidPairs, make_tiny_split

    root = tmp_path_factory.mktemp("pipeline_pairs")
    # Moderate rotations at a phase with long shadows: a pose from a model trained for a minute.
    make_tiny_split(
        root, "train", num_pairs=4, image_size=128, seed=3, rotation_deg=(8.0, 12.0), phase_deg=(60.0, 80.0),
        fill=(0.8, 0.9), subdivisions=5,
    )  # fmt: skip
    return AsteroidPairs(root, split="train")


@pytest.fixture(scope="module")
def checkpoint(pairs, tmp_path_factory, quiet_trainer):
    """A model trained briefly on the pairs it is then asked about, saved as a Lightning checkpoint."""
    from torch.utils.data import DataLoader

    from coffee.lit import CoffeeModule

    torch.manual_seed(0)
    module = CoffeeModule(**SMALL)
    trainer = quiet_trainer(120)
    trainer.fit(module, DataLoader(pairs, batch_size=4, shuffle=False))
    path = tmp_path_factory.mktemp("ckpt") / "coffee.ckpt"
    trainer.save_checkpoint(path)
    return path


@pytest.fixture(scope="module")
def model(checkpoint) -> Coffee:
    # Every pose the solver finds: the not-determined rule is chosen for the shipped model's matches, and
    # these tests are about the path, not about a briefly trained model's certainty.
    return Coffee.from_pretrained(checkpoint, pose_check=PoseCheck())


def _numpy_pair(sample):
    return (
        sample["image0"][0].numpy(),
        sample["image1"][0].numpy(),
        sample["K0"].numpy(),
        sample["sun0"].numpy(),
        sample["sun1"].numpy(),
    )


@pytest.mark.slow
def test_a_users_checkpoint_runs_pytorch_unless_asked(model):
    # runtime "auto" takes ONNX Runtime for the shipped weights only: other weights' exports would pile up.
    assert model.runtime == "torch" and model.model.matcher.runtime is None


def test_briefly_trained_model_returns_a_pose(model, pairs):
    errors = []
    for i in range(len(pairs)):
        s = pairs[i]
        img0, img1, K, sun0, sun1 = _numpy_pair(s)
        result = model.relative_pose(img0, img1, K, sun0, sun1)
        assert result.R.shape == (3, 3) and result.t.shape == (3,)
        assert {"extract0", "extract1", "match", "total"} <= set(result.timings)
        if result.ok:
            assert np.isclose(np.linalg.norm(result.t), 1.0)
            assert result.inliers.shape == (len(result.matches),) and result.inliers.sum() >= 5
            errors.append(float(rotation_error(result.R, s["T_0to1"][:3, :3].double().numpy())))
    assert errors, "no pair gave a pose"
    # The pairs rotate by 5-30 degrees; a trained model on its own training pairs recovers it far better
    # than a random guess would.
    assert np.median(errors) < 0.1, errors


@pytest.mark.slow
def test_torch_inputs_and_range_scaling(model, pairs):
    """Torch (1,H,W) / (1,1,H,W) inputs work; a range measurement makes t metric (here in body radii)."""
    s = pairs[3]
    unit = model.relative_pose(s["image0"], s["image1"][None], s["K0"], s["sun0"], s["sun1"])
    depth = s["depth0"][s["depth0"] > 0]
    ranged = model.relative_pose(
        s["image0"], s["image1"][None], s["K0"], s["sun0"], s["sun1"], range_m=float(depth.median())
    )
    assert unit.ok and ranged.ok, (unit.reason, ranged.reason)
    assert np.isclose(np.linalg.norm(unit.t), 1.0)
    assert np.allclose(ranged.t / np.linalg.norm(ranged.t), unit.t, atol=1e-6)
    # Metric: with the scaled t, the inliers triangulate at the given range (their median camera-0 depth),
    # whatever the accuracy of this briefly trained model's pose (on a 4-pair render its t can be far off).
    import cv2

    K = s["K0"].double().numpy()
    m = ranged.matches[ranged.inliers]
    x0, x1 = (cv2.undistortPoints(k[i][:, None].astype(np.float64), K, None)[:, 0].T
              for k, i in ((ranged.keypoints0, m[:, 0]), (ranged.keypoints1, m[:, 1])))  # fmt: skip
    P1 = np.hstack([ranged.R, ranged.t.reshape(3, 1)])
    X = cv2.triangulatePoints(np.hstack([np.eye(3), np.zeros((3, 1))]), P1, x0, x1)
    z = X[2] / X[3]
    # (rel 5 %: the solver takes the median over its inliers before the cheirality check; with the unit t
    # this median would be 1 / |t_metric|, seventy times the range here.)
    assert np.median(z[z > 0]) == pytest.approx(float(depth.median()), rel=0.05)


def test_too_few_matches_is_no_pose_that_keeps_the_matches(pairs):
    model = Coffee.from_pretrained()
    img0, img1, K, sun0, sun1 = _numpy_pair(pairs[0])
    f0, f1 = model.extract(img0, K, sun0), model.extract(img1, K, sun1)
    matches = model.match(f0, f1)
    result = model.solve(matches[:3], K)
    assert not result.ok and result.reason == "too few matches (3, need 5)"
    assert np.array_equal(result.R, np.eye(3)) and np.array_equal(result.T_0to1, np.eye(4))
    # The matches it had stay, none an inlier (RelativePose.failure's convention).
    assert np.array_equal(result.matches, matches.pairs[:3]) and result.inliers.shape == (3,)
    assert not result.inliers.any() and "total" in result.timings


def test_the_solver_runs_as_many_trials_as_the_pipeline_asks(pairs, monkeypatch):
    import coffee.pipeline as pipeline

    shipped = Coffee.from_pretrained()
    img0, img1, K, sun0, sun1 = _numpy_pair(pairs[0])
    asked = []
    real = pipeline.estimate_relative_pose
    monkeypatch.setattr(
        pipeline, "estimate_relative_pose", lambda *a, **k: asked.append(k["trials"]) or real(*a, **k)
    )
    for trials in (1, 4):
        c = Coffee(shipped.model, refiner=shipped.refiner, pose_trials=trials, pose_check=PoseCheck())
        result = c.relative_pose(img0, img1, K, sun0, sun1)
        again = real(
            result.keypoints0[result.matches[:, 0]], result.points1, K, K,
            threshold_px=c.match(c.extract(img0, K, sun0), c.extract(img1, K, sun1)).frame_pixels(1.0),
            refine=True, trials=trials,
        )  # fmt: skip
        np.testing.assert_allclose(result.R, again.R, atol=1e-12)
    assert asked == [1, 4] and Coffee.from_pretrained().pose_trials == 3
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match="pose_trials must be a whole number"):
            Coffee(shipped.model, pose_trials=bad)
    # A pose resting on fewer inliers than the pipeline's floor is no pose, with the reason.
    assert shipped.pose_min_inliers == 5
    strict = Coffee(shipped.model, refiner=shipped.refiner, pose_min_inliers=1000)
    result = strict.relative_pose(img0, img1, K, sun0, sun1)
    assert not result.ok and result.reason.startswith("too few inliers after the cheirality check")
    assert result.reason.endswith("< 1000") and np.array_equal(result.R, np.eye(3))
    with pytest.raises(ValueError, match="pose_min_inliers must be a whole number of at least 5"):
        Coffee(shipped.model, pose_min_inliers=4)


def test_a_pair_with_few_matches_gets_a_second_look(pairs, monkeypatch):
    """Fewer matches than ``retry_matches``: both frames are detected again at the fallback threshold, and
    the attempt with more matches is the one solved on; 0 never looks again."""
    from coffee.feature import detect_shadow_keypoints
    from coffee.model import CoffeeModel

    shipped = Coffee.from_pretrained()
    assert shipped.retry_matches == 80 and shipped.detector.fallback_edge_threshold == 0.025
    img0, img1, K, sun0, sun1 = _numpy_pair(pairs[0])
    # A first pass that finds a handful of keypoints (no floor), so the second look finds more matches.
    squint = Coffee(shipped.model, refiner=shipped.refiner)
    squint.detector.edge_threshold.data.fill_(0.1)
    squint.detector.min_keypoints = 0
    f0, f1 = squint.extract(img0, K, sun0), squint.extract(img1, K, sun1)
    first = squint.match(f0, f1, second_look=False).pairs
    kept = squint.match(f0, f1)
    g0, g1, again = kept.features0, kept.features1, kept.pairs
    assert len(first) < 80 and len(again) > len(first) and g0 is not f0 and g1 is not f1
    # The second look's keypoints: one pass at the fallback threshold on the working frame it had.
    low = detect_shadow_keypoints(
        f0.image, f0.K, f0.sun, max_keypoints=squint.detector.max_keypoints, sigma=squint.detector.sigma,
        edge_threshold=0.025, nms_radius=squint.detector.nms_radius,
    )  # fmt: skip
    torch.testing.assert_close(g0.keypoints, low.keypoints)
    assert g0.frame is f0.frame and g0.image is f0.image
    result = squint.relative_pose(img0, img1, K, sun0, sun1)
    np.testing.assert_array_equal(result.matches, again)
    np.testing.assert_array_equal(result.keypoints0, g0.valid_keypoints().numpy())
    assert result.ok and "redetect" in result.timings
    # Frames already detected at the fallback threshold come out the same: not matched again.
    squint.detector.edge_threshold.data.fill_(0.025)
    h0, h1 = squint.extract(img0, K, sun0), squint.extract(img1, K, sun1)
    matched, refined = [], []
    real_match, real_refine = CoffeeModel.match, Coffee._refine
    monkeypatch.setattr(CoffeeModel, "match", lambda self, *a: matched.append(1) or real_match(self, *a))
    monkeypatch.setattr(Coffee, "_refine", lambda self, *a: refined.append(1) or real_refine(self, *a))
    squint.retry_matches = 10**6
    assert squint.match(h0, h1).features0 is h0 and len(matched) == 1
    # Two looks, one refinement: the refiner runs only on the look kept.
    matched.clear()
    refined.clear()
    assert squint.match(f0, f1).pairs.tolist() == again.tolist() and (len(matched), len(refined)) == (2, 1)
    monkeypatch.undo()
    # Only the frame found at another threshold is detected again.
    assert squint.model.redetect(h1, 0.025) is h1
    second = squint.match(f0, h1)
    g0, g1 = second.features0, second.features1
    assert g1 is h1 and g0 is not f0
    torch.testing.assert_close(g0.keypoints, low.keypoints)
    squint.detector.edge_threshold.data.fill_(0.1)
    # One look: never detected again.
    calls = []
    monkeypatch.setattr(CoffeeModel, "redetect", lambda self, f, t: calls.append(t) or f)
    squint.retry_matches = 0
    once = squint.relative_pose(img0, img1, K, sun0, sun1)
    np.testing.assert_array_equal(once.matches, first)
    assert calls == [] and "redetect" not in once.timings
    for bad in (-1, 2.5):
        with pytest.raises(ValueError, match="retry_matches must be a whole number"):
            Coffee(shipped.model, retry_matches=bad)


def test_redetect_needs_the_working_frames(pairs):
    import dataclasses

    model = Coffee.from_pretrained()
    img0, _, K, sun0, _ = _numpy_pair(pairs[0])
    f = model.extract(img0, K, sun0)
    with pytest.raises(ValueError, match="working frames"):
        model.model.redetect(dataclasses.replace(f, image=None), 0.025)
    with pytest.raises(ValueError, match="edge_threshold must be positive"):
        model.model.redetect(f, 0.0)


@pytest.mark.slow
def test_track_describes_each_frame_once(model, pairs, monkeypatch):
    s = pairs[0]
    frames = [s["image0"][0].numpy(), s["image1"][0].numpy(), s["image0"][0].numpy()]
    suns = [s["sun0"].numpy(), s["sun1"].numpy(), s["sun0"].numpy()]
    calls = []
    original = model.extract
    monkeypatch.setattr(model, "extract", lambda *a, **k: calls.append(1) or original(*a, **k))
    results = model.track(frames, s["K0"].numpy(), suns)
    assert len(results) == 2 and len(calls) == 3


@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    ["nan_image", "zero_sun", "bad_shape", "blank_image", "int_image", "singular_K"],
)
def test_bad_input_is_no_pose_with_reason(model, pairs, case):
    img0, img1, K, sun0, sun1 = _numpy_pair(pairs[0])
    if case == "nan_image":
        img0 = img0.copy()
        img0[3, 3] = np.nan
    elif case == "zero_sun":
        sun1 = np.zeros(3)
    elif case == "bad_shape":
        img0 = np.zeros((2, 3, 64, 64), np.float32)
    elif case == "blank_image":  # no shadow, no keypoints
        img0 = np.zeros_like(img0)
    elif case == "int_image":  # signed: no full scale to divide by
        img0 = (img0 * 255).astype(np.int32)
    elif case == "singular_K":
        K = np.zeros((3, 3))
    result = model.relative_pose(img0, img1, K, sun0, sun1)
    assert not result.ok and result.reason
    assert np.array_equal(result.R, np.eye(3)) and "total" in result.timings


@pytest.mark.slow
def test_8_and_16_bit_frames_are_scaled_by_their_full_range(model, pairs):
    """uint8 / uint16 frames (as cv2.imread gives them) run as the same frames divided by 255 / 65535."""
    img0, img1, K, sun0, sun1 = _numpy_pair(pairs[0])
    for dtype, scale in ((np.uint8, 255.0), (np.uint16, 65535.0)):
        q0, q1 = (np.round(np.clip(i, 0, 1) * scale).astype(dtype) for i in (img0, img1))
        ints = model.relative_pose(q0, q1, K, sun0, sun1)
        floats = model.relative_pose(q0 / scale, q1 / scale, K, sun0, sun1)
        assert ints.ok == floats.ok and ints.reason == floats.reason
        np.testing.assert_array_equal(ints.keypoints0, floats.keypoints0)
        np.testing.assert_allclose(ints.R, floats.R, atol=1e-6)


def test_flipped_views_are_frames_like_any_other(model, pairs):
    """``image[::-1]`` (a numpy view with a negative stride) describes as its copy, not as a torch error."""
    img0, img1, K, sun0, sun1 = _numpy_pair(pairs[0])
    K_view, sun_view = K[::-1].copy()[::-1], sun0[::-1].copy()[::-1]  # K and sun0, read backwards
    assert K_view.strides[0] < 0 and sun_view.strides[0] < 0
    flipped = model.relative_pose(img0[::-1], img1[::-1], K_view, sun_view, sun1)
    copied = model.relative_pose(img0[::-1].copy(), img1[::-1].copy(), K, sun0, sun1)
    assert flipped.reason == copied.reason and "stride" not in flipped.reason
    np.testing.assert_array_equal(flipped.keypoints0, copied.keypoints0)
    np.testing.assert_array_equal(flipped.matches, copied.matches)


def test_rgb_frames_are_turned_grey_by_luma(model, pairs):
    """RGB frames (H,W,3) as image files read, or (3,H,W) / (1,3,H,W), describe as their luminance."""
    img0, _, K, sun0, _ = _numpy_pair(pairs[0])
    rng = np.random.default_rng(0)
    tint = np.clip(img0[None] * rng.uniform(0.8, 1.2, (3, 1, 1)), 0, 1).astype(np.float32)  # (3,H,W)
    grey = (0.2126 * tint[0] + 0.7152 * tint[1] + 0.0722 * tint[2]).astype(np.float32)  # Rec. 709
    want = model.extract(grey, K, sun0)
    hwc = np.ascontiguousarray(tint.transpose(1, 2, 0))
    for rgb in (hwc, torch.from_numpy(tint), torch.from_numpy(tint)[None]):
        got = model.extract(rgb, K, sun0)
        torch.testing.assert_close(got.keypoints, want.keypoints)
        torch.testing.assert_close(got.descriptors, want.descriptors)
    q = np.round(tint.transpose(1, 2, 0) * 255).astype(np.uint8)  # an 8-bit RGB file
    qgrey = (q.astype(np.float64) / 255 * (0.2126, 0.7152, 0.0722)).sum(-1).astype(np.float32)
    torch.testing.assert_close(model.extract(q, K, sun0).keypoints, model.extract(qgrey, K, sun0).keypoints)
    with pytest.raises(ValueError, match="RGB"):
        model.extract(np.zeros((2, 64, 64), np.float32), K, sun0)


def test_shipped_reference_model_loads_and_runs(pairs):
    """Coffee.from_pretrained() with no path loads the reference model inside the package."""
    import json

    from coffee.weights import default_checkpoint

    meta = json.loads(default_checkpoint().with_suffix(".json").read_text())
    assert meta["data"]["seed"] == 0 and "val/precision@100" in meta["validation"]
    model = Coffee.from_pretrained()
    assert model.matcher.n_layers == 9 and not model.training
    img0, img1, K, sun0, sun1 = _numpy_pair(pairs[0])
    checked = model.relative_pose(img0, img1, K, sun0, sun1)
    # Frames of 128 px, smaller than any it was validated on: it finds ~100 matches here, about 70 % of them
    # inliers, and the not-determined rule (chosen at 256-512 px) may turn the pose down, saying why.
    assert checked.ok or checked.reason.startswith("not determined, "), checked.reason
    model.pose_check = PoseCheck(resamples=16)
    result = model.relative_pose(img0, img1, K, sun0, sun1)
    assert result.ok, result.reason
    assert 0.0 <= result.agreement <= 1.0
    if checked.ok:
        np.testing.assert_allclose(checked.R, result.R, atol=1e-12)  # the rule decides, it does not move
    assert len(result.matches) >= 5 and result.inliers.sum() >= 5
    assert len(result.keypoints0) > 0 and {"extract0", "extract1"} <= set(result.timings)
    # The pose's uncertainty comes with it: a symmetric positive definite rotation covariance (rad^2) of
    # an error of degrees at most on frames it matches this well.
    cov = result.rotation_covariance
    assert cov.shape == (3, 3) and np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    assert np.degrees(np.sqrt(np.linalg.eigvalsh(cov).max())) < 5.0
    assert np.allclose(result.translation_covariance @ result.t / np.linalg.norm(result.t), 0, atol=1e-9)


def test_shipped_fast_model_is_the_narrow_matcher_and_gives_a_pose(pairs):
    """``Coffee.from_pretrained("fast")``: the same detector and descriptor, LighterGlue's 6 x 96 matcher,
    the shipped refiner (it fits: the same keypoints), and poses close to the truth on these frames."""
    import json

    from coffee.weights import SHIPPED_WEIGHTS, default_checkpoint

    meta = json.loads(default_checkpoint("fast").with_suffix(".json").read_text())
    assert "LighterGlue" in meta["licence_note"] and "1551" in meta["validation_by_step"]
    # Every pose the solver finds: the shipped not-determined rule is the reference model's (its matches).
    fast, reference = Coffee.from_pretrained("fast", pose_check=PoseCheck()), Coffee.from_pretrained()
    assert (fast.matcher.n_layers, fast.matcher.descriptor_dim, fast.matcher.num_heads) == (6, 96, 1)
    assert fast.refiner is not None
    # The reference's descriptor weights (its batch-norm statistics moved a little in that run: the json).
    ref_params = dict(reference.model.descriptor.named_parameters())
    assert all(torch.equal(v, ref_params[k]) for k, v in fast.model.descriptor.named_parameters())
    errors, truths = [], []
    for sample in pairs:
        result = fast.relative_pose(*_numpy_pair(sample))
        assert result.ok, result.reason
        true_r = sample["T_0to1"][:3, :3].double().numpy()
        errors.append(float(rotation_error(result.R, true_r)))
        truths.append(float(rotation_error(np.eye(3), true_r)))  # the error of "no motion"
    # Closer than no motion on every pair, within 3 degrees on most (it measured 0.7-7.5 degrees here).
    assert all(e < t for e, t in zip(errors, truths)) and np.median(errors) < 0.05, errors
    with pytest.raises(ValueError, match="no shipped weights named 'fastest'"):
        default_checkpoint("fastest")
    assert set(SHIPPED_WEIGHTS) == {"reference", "fast"}


def test_weights_path_names_the_shipped_files_and_keeps_paths(tmp_path, monkeypatch):
    """``weights_path`` (what ``ckpt=`` and ``from_pretrained`` take): a shipped name wins over a file of that
    name in the working directory, anything else stays a path, ``~`` expanded."""
    from coffee.weights import default_checkpoint, weights_path

    monkeypatch.chdir(tmp_path)
    (tmp_path / "fast").write_bytes(b"not weights")
    assert weights_path("fast") == default_checkpoint("fast") != Path("fast").resolve()
    assert weights_path("reference") == default_checkpoint()
    assert weights_path("my.pt") == Path("my.pt") and weights_path(tmp_path / "fast") == tmp_path / "fast"
    monkeypatch.setenv("HOME", str(tmp_path))
    assert weights_path("~/w.pt") == tmp_path / "w.pt"


def test_from_pretrained_without_a_model_says_how_to_train(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        Coffee.from_pretrained(tmp_path / "missing.ckpt")


def test_weights_file_round_trip_and_the_lightning_checkpoint_converts(tmp_path, checkpoint):
    """save_pretrained -> from_pretrained rebuilds the model; a Lightning .ckpt of ``coffee.train`` and
    its exported weights file load as the same model."""
    from coffee.lit.export import export_weights

    shipped = Coffee.from_pretrained()
    path = shipped.save_pretrained(tmp_path / "copy.pt")
    blob = torch.load(path, weights_only=True)
    assert (
        blob["format"] == "coffee-model" and blob["version"] == 1 and blob["config"] == shipped.model.config
    )
    exported = export_weights(checkpoint, tmp_path / "exported.pt")
    pairs = [(shipped, Coffee.from_pretrained(path))]
    pairs.append((Coffee.from_pretrained(exported), Coffee.from_pretrained(checkpoint)))
    for a_model, b_model in pairs:
        assert a_model.model.config["matcher"] == b_model.model.config["matcher"]
        for (name, a), (_, b) in zip(a_model.state_dict().items(), b_model.state_dict().items()):
            assert torch.equal(a, b), name


def test_settings_changed_after_loading_are_saved(tmp_path):
    """A run-time setting set on a layer (as coffee.bench does) reaches the saved file; nothing else moves."""
    coffee = Coffee.from_pretrained()
    given = coffee.model.config
    coffee.detector.max_keypoints = 1024
    coffee.detector.nms_radius = 3
    coffee.matcher.depth_confidence = -1.0
    again = Coffee.from_pretrained(coffee.save_pretrained(tmp_path / "changed.pt"))
    assert (again.detector.max_keypoints, again.detector.nms_radius) == (1024, 3)
    assert again.matcher.depth_confidence == -1.0
    changed = again.model.config
    assert changed["detector"] == {**given["detector"], "max_keypoints": 1024, "nms_radius": 3}
    assert changed["matcher"] == {**given["matcher"], "depth_confidence": -1.0}
    assert changed["descriptor"] == given["descriptor"]  # learned values ride in the state dict, not here


def test_the_inference_path_imports_no_lightning():
    """Flight software imports coffee.pipeline and loads weights without Lightning or the training code."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import coffee.pipeline, coffee.model\n"
        "from coffee import Coffee\n"
        "Coffee.from_pretrained()\n"
        "print([m for m in sys.modules if m == 'lightning' or m.startswith(('lightning.', 'coffee.lit'))])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
