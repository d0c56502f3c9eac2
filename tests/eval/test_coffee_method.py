"""The evaluation measures what users get: COFFEE's evaluation method and ``Coffee.relative_pose`` agree."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from coffee.eval.coffee_method import CoffeeMethod
from coffee.eval.evaluate import run_evaluation
from coffee.geometry import rotation_error
from coffee.pipeline import Coffee
from coffee.weights import default_checkpoint


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    from coffee.data import AsteroidPairs, make_tiny_split

    root = tmp_path_factory.mktemp("coffee_method")
    make_tiny_split(root, "test", num_pairs=2, image_size=192, seed=11)
    ds = AsteroidPairs(root, "test")
    return [ds[i] for i in range(len(ds))]


def _pipeline(coffee: Coffee, s: dict):
    return coffee.relative_pose(
        s["image0"][0].numpy(), s["image1"][0].numpy(), s["K0"].numpy(), s["sun0"].numpy(), s["sun1"].numpy()
    )


def _squint(coffee: Coffee) -> Coffee:
    """A detector whose first pass finds a handful of keypoints (no floor): every pair takes the second
    look at the fallback threshold, and keeps it."""
    coffee.detector.edge_threshold.data.fill_(0.1)
    coffee.detector.min_keypoints = 0
    return coffee


@pytest.mark.parametrize("second_look", [False, True])
def test_evaluation_and_pipeline_select_the_same_matches(samples, second_look):
    """Same pair through both paths -> identical keypoints, matches, scores and pose threshold, also when
    the pair takes the second look (both frames detected again at the fallback threshold)."""
    coffee = Coffee.from_pretrained()
    # Built apart, from the shipped file: a second path, not a shared object.
    method = CoffeeMethod(default_checkpoint())
    if second_look:
        coffee, method.coffee = _squint(coffee), _squint(method.coffee)
    assert method.name == "COFFEE" and not method.unavailable and not method.random_weights
    for s in samples:
        result = _pipeline(coffee, s)
        first0 = method.detect_and_describe(s["image0"], s["K0"], s["sun0"])
        first1 = method.detect_and_describe(s["image1"], s["K1"], s["sun1"])
        f0, f1, matches, scores = method.match_pair(first0, first1)
        assert len(matches) >= 5
        # The second look's features replace the first only where it ran and found more matches.
        assert (f0 is not first0) == second_look == (len(method.match(first0, first1)[0]) < 16)
        np.testing.assert_array_equal(f0.keypoints, result.keypoints0)
        np.testing.assert_array_equal(f1.keypoints, result.keypoints1)
        np.testing.assert_array_equal(matches, result.matches)
        np.testing.assert_array_equal(scores, result.match_scores)
        e0, e1 = f0.extra["features"], f1.extra["features"]
        frame = coffee.match(e0, e1, pairs=np.zeros((0, 2), np.int64))
        threshold = frame.frame_pixels(coffee.pose_threshold_px)
        assert method.pose_threshold(f0, f1, coffee.pose_threshold_px) == threshold


def test_second_look_at_one_frame_the_floor_had_already_redetected(samples):
    """Frame 0 detected at the fallback threshold by the keypoint floor, frame 1 not: the second look
    detects only frame 1 again, and the evaluation's frame-1 features are the ones its matches index."""
    method = CoffeeMethod(default_checkpoint())
    _squint(method.coffee)
    s = samples[0]
    method.coffee.detector.min_keypoints = 10**6  # the floor takes every frame
    first0 = method.detect_and_describe(s["image0"], s["K0"], s["sun0"])
    method.coffee.detector.min_keypoints = 0
    first1 = method.detect_and_describe(s["image1"], s["K1"], s["sun1"])
    f0, f1, matches, _ = method.match_pair(first0, first1)
    assert f0 is first0 and f1 is not first1 and len(f1) > len(first1)
    with torch.inference_mode():
        again = method.coffee.model.redetect(
            first1.extra["features"], method.coffee.detector.fallback_edge_threshold
        )
    np.testing.assert_array_equal(f1.keypoints, again.valid_keypoints().numpy())
    assert matches[:, 1].max() < len(f1) and matches[:, 0].max() < len(f0)


@pytest.mark.parametrize("polish, second_look", [(True, False), (False, False), (True, True)])
def test_evaluation_pose_is_the_pipelines_pose(samples, polish, second_look):
    """With K at least the rule's match budget, the evaluation solves on exactly the pipeline's matches,
    with the pipeline's own polish on or off (the run's ``pose_refine`` is off), and after its second
    look."""
    coffee = Coffee.from_pretrained(pose_refine=polish, pose_min_inliers=10 if polish else 40)
    if second_look:
        coffee = _squint(coffee)
    assert CoffeeMethod(coffee=coffee).pose_refine(False) is polish
    assert CoffeeMethod(coffee=coffee).pose_min_inliers() == coffee.pose_min_inliers
    budget = coffee.model.match_rule.max_matches
    results, _ = run_evaluation(
        [CoffeeMethod(coffee=coffee)],
        samples,
        ks=(10,),
        pose_ks=(budget,),
        pixel_counts=(10,),
        progress=False,
    )
    per_pair = results["methods"]["COFFEE"]["rotation_error"][str(budget)]["per_pair"]
    for s, err in zip(samples, per_pair):
        result = _pipeline(coffee, s)
        R = result.R if result.ok else np.eye(3)
        assert err == pytest.approx(float(rotation_error(R, s["T_0to1"][:3, :3].double().numpy())), abs=1e-9)


def test_other_rules_are_labelled_rows_and_broken_weights_fail(tmp_path):
    other = CoffeeMethod(match_rule={"max_matches": 7}, name="COFFEE [7]")
    assert other.coffee.model.match_rule.max_matches == 7 and other.name == "COFFEE [7]"
    assert CoffeeMethod().coffee.model.match_rule.max_matches != 7  # its own model, not the shipped one
    # COFFEE is what is evaluated: missing or broken weights are an error, never an "unavailable" row.
    with pytest.raises(FileNotFoundError, match=r"none\.pt"):
        CoffeeMethod(tmp_path / "none.pt")
    import torch

    torch.save({"something": "else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="neither a coffee-model weights file"):
        CoffeeMethod(tmp_path / "other.pt")
