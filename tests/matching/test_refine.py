"""The match refiner: light-aligned patches against an analytic image, the offsets' frame and bound,
gradients, its file, and its place in ``Coffee``'s pose path."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from coffee.matching.refine import MatchRefiner, from_light_axes, light_patches, to_light_axes
from coffee.weights import load_refiner, save_refiner


def _ramp(H: int = 64, W: int = 80) -> torch.Tensor:
    y, x = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    return (0.3 * x - 0.7 * y + 5.0)[None, None]


@pytest.mark.parametrize("angle_deg", [0.0, 37.0, 90.0, 200.0])
def test_patches_sample_the_image_in_light_axes(angle_deg):
    """On a linear image bilinear sampling is exact: P[v, u] = I(p + (u - r) s d + (v - r) s n)."""
    image = _ramp()
    a = math.radians(angle_deg)
    d = torch.tensor([[math.cos(a), math.sin(a)]], dtype=torch.float64)
    p = torch.tensor([[40.3, 31.7]], dtype=torch.float64)
    r, step = 5, 0.75
    P = light_patches(image, p, d, r, step)[0]
    n = torch.stack([-d[:, 1], d[:, 0]], 1)[0]
    for v, u in [(0, 0), (r, r), (2, 9), (10, 1)]:
        x, y = p[0] + (u - r) * step * d[0] + (v - r) * step * n
        assert float(P[v, u]) == pytest.approx(0.3 * float(x) - 0.7 * float(y) + 5.0, abs=1e-9)
    # The light runs left to right in the patch: along u the image changes by step * (gradient . d).
    grad = torch.tensor([0.3, -0.7], dtype=torch.float64)
    assert float(P[r, r + 1] - P[r, r]) == pytest.approx(step * float(grad @ d[0]), abs=1e-9)


def test_patches_refuse_bad_input_and_pad_with_zeros():
    image = _ramp().float()
    p, d = torch.tensor([[2.0, 2.0]]), torch.tensor([[1.0, 0.0]])
    assert light_patches(image, p, d, 4)[0, 4, 0] == 0.0  # 4 px left of x = 2: outside, zero
    assert light_patches(image[0, 0], p, d, 4).shape == (1, 9, 9)  # (H,W) frames too
    assert light_patches(image, p[:0], d[:0], 4).shape == (0, 9, 9)
    with pytest.raises(ValueError, match="points must have shape"):
        light_patches(image, torch.zeros(3), d, 4)
    with pytest.raises(ValueError, match="directions"):
        light_patches(image, p, torch.zeros(2, 2), 4)
    with pytest.raises(ValueError, match="NaN"):
        light_patches(image, torch.tensor([[math.nan, 1.0]]), d, 4)
    with pytest.raises(ValueError, match="radius"):
        light_patches(image, p, d, 0)


def _constant(refiner: MatchRefiner, along: float, across: float) -> MatchRefiner:
    """The refiner made to predict one offset for every input (zero weights, a bias through the tanh)."""
    with torch.no_grad():
        for param in refiner.parameters():
            param.zero_()
        last = refiner.head[-1]
        last.bias.copy_(
            torch.tensor([math.atanh(along / refiner.max_offset), math.atanh(across / refiner.max_offset)])
        )
    return refiner.eval()


def test_refine_moves_in_the_frame1_light_axes_within_the_bound():
    refiner = _constant(MatchRefiner(radius=4, max_offset=2.0, iterations=1), 0.5, -1.25)
    image = torch.rand(1, 1, 48, 48)
    p0, p1 = torch.tensor([[20.0, 21.0], [10.0, 30.0]]), torch.tensor([[22.0, 20.0], [12.5, 28.0]])
    a = torch.tensor([0.3, 2.0])
    d1 = torch.stack([a.cos(), a.sin()], 1)
    moved = refiner.refine(image, image, p0, p1, torch.tensor([[1.0, 0.0]] * 2), d1)
    n1 = torch.stack([-d1[:, 1], d1[:, 0]], 1)
    torch.testing.assert_close(moved, p1 + 0.5 * d1 - 1.25 * n1)
    refiner.iterations = 3  # each pass starts where the last one left the point
    moved = refiner.refine(image, image, p0, p1, torch.tensor([[1.0, 0.0]] * 2), d1)
    torch.testing.assert_close(moved, p1 + 3 * (0.5 * d1 - 1.25 * n1))
    twice = refiner.refine(image, image, p0, p1, torch.tensor([[1.0, 0.0]] * 2), d1, iterations=2)
    torch.testing.assert_close(twice, p1 + 2 * (0.5 * d1 - 1.25 * n1))  # the argument, not the attribute
    refiner.iterations = 1
    # The light's axes: d and n = (-d_y, d_x), an inverse pair.
    v = torch.tensor([[3.0, -1.0], [0.5, 2.0]])
    torch.testing.assert_close(to_light_axes(v, d1), torch.stack([(v * d1).sum(1), (v * n1).sum(1)], 1))
    torch.testing.assert_close(from_light_axes(to_light_axes(v, d1), d1), v)
    # However large the head's output, no component leaves the bound.
    with torch.no_grad():
        refiner.head[-1].bias.fill_(50.0)
    P = refiner.patches(image, p0, d1)
    with torch.no_grad():
        assert float(refiner(P, P).abs().max()) <= 2.0


def test_refiner_gradients_reach_every_parameter_and_its_file_round_trips(tmp_path):
    torch.manual_seed(0)
    refiner = MatchRefiner(radius=6, widths=(8, 8, 16), hidden=16)
    p0, p1 = torch.rand(5, 13, 13), torch.rand(5, 13, 13)
    refiner(p0, p1).square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in refiner.parameters())
    with pytest.raises(ValueError, match="patches1"):
        refiner(p0, torch.rand(5, 9, 9))
    path = save_refiner(refiner, tmp_path / "r.pt", {"note": "test"})
    again = load_refiner(path)
    assert again.config == refiner.config and not again.training
    torch.testing.assert_close(again(p0, p1), refiner.eval()(p0, p1))
    torch.save({"format": "something else"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a coffee match-refiner"):
        load_refiner(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError):
        load_refiner(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="radius"):
        MatchRefiner(radius=0)
    with pytest.raises(ValueError, match="iterations"):
        MatchRefiner(iterations=0)


@pytest.fixture(scope="module")
def tiny_pairs(tmp_path_factory):
    from coffee.data import AsteroidPairs, make_tiny_split

    root = tmp_path_factory.mktemp("refine_pairs")
    make_tiny_split(root, "test", num_pairs=2, image_size=128, seed=4)
    return [AsteroidPairs(root, "test")[i] for i in range(2)]


def _numpy(s: dict) -> tuple:
    return (
        s["image0"].squeeze().numpy(), s["image1"].squeeze().numpy(), s["K0"].numpy(), s["sun0"].numpy(),
        s["sun1"].numpy(),
    )  # fmt: skip


def test_coffee_hands_the_solver_the_refined_positions(tiny_pairs):
    from coffee import Coffee
    from coffee.geometry import PoseCheck

    shipped = Coffee.from_pretrained()  # the shipped refiner names the shipped weights: loaded
    assert isinstance(shipped.refiner, MatchRefiner) and shipped.refiner.iterations >= 1
    # Every pose the solver finds (128 px tiny pairs: the not-determined rule may turn them down).
    bare = Coffee.from_pretrained(refiner=None, pose_check=PoseCheck())
    zero = Coffee(bare.model, refiner=_constant(MatchRefiner(), 0.0, 0.0), pose_check=PoseCheck())
    shift = Coffee(
        bare.model, refiner=_constant(MatchRefiner(iterations=1), 1.0, 0.0), pose_check=PoseCheck()
    )
    im0, im1, K, sun0, sun1 = _numpy(tiny_pairs[0])
    a, z, m = (c.relative_pose(im0, im1, K, sun0, sun1) for c in (bare, zero, shift))
    assert a.ok and len(a.matches) >= 5
    np.testing.assert_array_equal(a.points1, a.keypoints1[a.matches[:, 1]])
    np.testing.assert_allclose(z.points1, a.points1, atol=1e-5)
    np.testing.assert_allclose(z.R, a.R, atol=1e-6)  # a refiner that moves nothing changes nothing
    assert "refine" in m.timings
    # One working pixel along the light, in the caller's pixels: 1 / scale along the frame-1 light.
    f1 = shift.extract(im1, K, sun1)
    (_, _), (_, d1) = shift.match(shift.extract(im0, K, sun0), f1, pairs=m.matches).sites()
    step = (m.points1 - m.keypoints1[m.matches[:, 1]]) * float(f1.frame.scale[0])
    np.testing.assert_allclose(step, d1.double().numpy(), atol=1e-4)
    assert not np.allclose(m.R, a.R)  # the solver saw the moved points
    with pytest.raises(TypeError, match="MatchRefiner"):
        Coffee(bare.model, refiner=torch.nn.Linear(2, 2))


def test_evaluation_uses_the_pipelines_positions(tiny_pairs):
    from coffee import Coffee
    from coffee.eval.coffee_method import CoffeeMethod

    bare = Coffee.from_pretrained(refiner=None)
    shift = Coffee(bare.model, refiner=_constant(MatchRefiner(), 0.0, 1.5))
    im0, _, K, sun0, sun1 = _numpy(tiny_pairs[1])
    im1 = tiny_pairs[1]["image1"].squeeze().numpy()
    for coffee in (bare, shift):
        method = CoffeeMethod(coffee=coffee)
        f0, f1 = method.detect_and_describe(im0, K, sun0), method.detect_and_describe(im1, K, sun1)
        matches, _ = method.match(f0, f1)
        points = method.match_points(f0, f1, matches)
        np.testing.assert_allclose(
            points, coffee.match(f0.extra["features"], f1.extra["features"], pairs=matches).points1
        )
        moved = np.linalg.norm(points - f1.keypoints[matches[:, 1]], axis=1)
        assert (moved.max() < 1e-9) if coffee is bare else (moved.min() > 0.1)


def test_collected_targets_point_from_the_keypoint_to_the_truth(tiny_pairs):
    from coffee import Coffee
    from coffee.lit.refiner import collect_samples
    from coffee.matching.metrics import reproject_keypoints

    coffee = Coffee.from_pretrained(refiner=None)
    refiner = MatchRefiner(radius=5, max_offset=3.0)
    data = collect_samples(coffee, tiny_pairs, refiner)
    assert data["patches0"].shape[1:] == (11, 11) and data["patches0"].dtype == torch.float16
    assert len(data["target"]) > 0 and float(data["target"].abs().max()) < 3.0
    s = tiny_pairs[0]
    im0, im1, K, sun0, sun1 = _numpy(s)
    f0, f1 = coffee.extract(im0, K, sun0), coffee.extract(im1, K, sun1)
    matches = coffee.match(f0, f1, second_look=False)
    (_, _), (p1, d1) = matches.sites()
    truth, valid = reproject_keypoints(matches.points0, s["depth0"], s["K0"], s["K1"], s["T_0to1"])
    truth_w = f1.frame.to_working(torch.from_numpy(np.nan_to_num(truth))[None].float())[0]
    n1 = torch.stack([-d1[:, 1], d1[:, 0]], 1)
    mine = data["target"][data["pair"] == 0]
    # The kept matches (a truth, within the bound) in their order: moving each keypoint by its target
    # along and across its light lands on the truth.
    delta = truth_w - p1
    inside = torch.from_numpy(valid) & (
        torch.stack([(delta * d1).sum(1), (delta * n1).sum(1)], 1).abs() < 3.0
    ).all(1)
    assert 0 < len(mine) == int(inside.sum()) < len(matches)  # a wrong match or two stays out
    back = p1[inside] + mine[:, :1] * d1[inside] + mine[:, 1:] * n1[inside]
    torch.testing.assert_close(back, truth_w[inside], atol=1e-4, rtol=0)


def test_refiner_training_writes_caches_and_resumes(tmp_path, capsys):
    from coffee.data import make_tiny_split
    from coffee.lit import refiner as R

    root = tmp_path / "data"
    make_tiny_split(root, "train", num_pairs=2, image_size=128, seed=1)
    make_tiny_split(root, "val", num_pairs=1, image_size=128, seed=2)
    argv = ["--data", str(root), "--pairs", "2", "--val-pairs", "1", "--radius", "5", "--batch", "32"]
    argv += ["--out", str(tmp_path / "r.pt"), "--run-dir", str(tmp_path / "run")]
    result = R.main([*argv, "--epochs", "2"])
    assert {"rms_before", "rms_after", "within_half_after"} <= set(result)
    assert load_refiner(tmp_path / "r.pt").radius == 5
    meta = json.loads((tmp_path / "r.json").read_text())
    assert "sha256" in meta["model_weights"] and meta["validation"] == result
    assert len(list((tmp_path / "run").glob("samples.*.pt"))) == 2  # train and val, cached
    out = capsys.readouterr().out
    assert "collecting" in out and "resuming" not in out
    # The same command again (an interrupted run restarted) reads the cached samples and resumes from
    # last.ckpt, where nothing is left to train: the same refiner.
    first = load_refiner(tmp_path / "r.pt").state_dict()
    R.main([*argv, "--epochs", "2"])
    out = capsys.readouterr().out
    assert "collecting" not in out and out.count("samples from") == 2 and "resuming from" in out
    for key, value in load_refiner(tmp_path / "r.pt").state_dict().items():
        torch.testing.assert_close(value, first[key])


def test_refinement_metrics():
    from coffee.lit.refiner import refinement_metrics

    target = torch.tensor([[0.3, 0.0], [0.0, 2.0], [1.0, 0.0]])
    m = refinement_metrics(target, torch.tensor([[0.3, 0.0], [0.0, 1.0], [0.0, 0.0]]))
    assert m["rms_before"] == pytest.approx(math.sqrt((0.09 + 4 + 1) / 3))
    assert m["rms_after"] == pytest.approx(math.sqrt((0 + 1 + 1) / 3))
    assert m["within_half_before"] == pytest.approx(1 / 3) and m["within_half_after"] == pytest.approx(1 / 3)
    assert m["median_after"] == pytest.approx(1.0)
    assert math.isnan(refinement_metrics(target[:0], target[:0])["rms_after"])


def test_the_auto_refiner_fits_a_fine_tune_of_the_matcher_not_of_the_detector(tmp_path, monkeypatch):
    import coffee.pipeline as P
    import coffee.weights as W
    from coffee.geometry.working_frame import WorkingScale

    base = P.Coffee.from_pretrained(refiner=None)
    mine = save_refiner(
        MatchRefiner(radius=3), tmp_path / "refiner.pt", {"keypoints": W.keypoints_digest(base.model)}
    )
    monkeypatch.setattr(W, "default_refiner", lambda: mine)
    assert P.Coffee.from_pretrained().refiner.radius == 3
    assert P.Coffee.from_pretrained(refiner=None).refiner is None

    def saved(change) -> Path:
        c = P.Coffee.from_pretrained(refiner=None)
        with torch.no_grad():
            change(c.model)
        return c.save_pretrained(tmp_path / f"{change.__name__}.pt")

    def matcher(m):
        next(m.matcher.parameters()).add_(1.0)

    def descriptor(m):
        next(m.descriptor.parameters()).add_(1.0)

    def detector(m):
        next(m.detector.parameters()).add_(1.0)

    def scale(m):
        m.working.scale = WorkingScale(**{**m.working.scale.config, "extent": 200.0})

    # Keypoints placed the same: the refiner reads the same frames around them, whatever their descriptors.
    assert P.Coffee.from_pretrained(saved(matcher)).refiner.radius == 3
    assert P.Coffee.from_pretrained(saved(descriptor)).refiner.radius == 3
    # Another detector or working scale moves the keypoints and the frames: no refiner.
    assert P.Coffee.from_pretrained(saved(detector)).refiner is None
    assert P.Coffee.from_pretrained(saved(scale)).refiner is None
    assert P.Coffee.from_pretrained(saved(detector), refiner=mine).refiner.radius == 3  # asked for by name
    assert W.fitting_refiner(base.model) == mine


def test_the_shipped_refiner_names_the_shipped_models_keypoints():
    import coffee.pipeline as P
    from coffee.weights import default_refiner, keypoints_digest

    meta = torch.load(default_refiner(), weights_only=True)["metadata"]
    assert keypoints_digest(P.Coffee.from_pretrained(refiner=None).model) in meta["keypoints"]
    assert P.Coffee.from_pretrained().refiner is not None


def test_refiner_training_continues_from_a_refiner_file(tmp_path):
    from coffee.data import make_tiny_split
    from coffee.lit import refiner as R

    root = tmp_path / "data"
    make_tiny_split(root, "train", num_pairs=2, image_size=128, seed=1)
    make_tiny_split(root, "val", num_pairs=1, image_size=128, seed=2)
    argv = ["--data", str(root), "--pairs", "2", "--val-pairs", "1", "--batch", "32", "--epochs", "1"]
    R.main([*argv, "--radius", "5", "--out", str(tmp_path / "a.pt"), "--run-dir", str(tmp_path / "a")])
    start = load_refiner(tmp_path / "a.pt")
    # A second run from that file at a vanishing rate keeps its geometry and its weights: it starts there,
    # and names where it started in its provenance.
    b = ["--init", str(tmp_path / "a.pt"), "--lr", "1e-12", "--out", str(tmp_path / "b.pt")]
    R.main([*argv, *b, "--run-dir", str(tmp_path / "b")])
    out = load_refiner(tmp_path / "b.pt")
    assert out.radius == 5 and out.max_offset == start.max_offset
    for key, value in out.state_dict().items():
        torch.testing.assert_close(value, start.state_dict()[key], atol=1e-6, rtol=0)
    meta = json.loads((tmp_path / "b.json").read_text())
    assert meta["initialised_from"]["file"] == str(tmp_path / "a.pt")
    assert (
        meta["initialised_from"]["validation"] == json.loads((tmp_path / "a.json").read_text())["validation"]
    )
    with pytest.raises(SystemExit, match="keeps its patch geometry"):
        c = ["--init", str(tmp_path / "a.pt"), "--radius", "7", "--out", str(tmp_path / "c.pt")]
        R.main([*argv, *c, "--run-dir", str(tmp_path / "c")])


def test_confidence_reads_the_move_against_its_scale_and_reaches_the_file(tmp_path):
    moves = torch.tensor([[0.0, 0.0], [2.0, 0.0], [3.0, -4.0]], dtype=torch.float64)
    torch.testing.assert_close(MatchRefiner().confidence(moves), torch.ones(3, dtype=torch.float64))
    refiner = MatchRefiner(radius=4, widths=(8,), hidden=8, confidence_scale=2.0)
    expected = torch.tensor([1.0, math.exp(-1.0), math.exp(-25 / 4)], dtype=torch.float64)
    torch.testing.assert_close(refiner.confidence(moves), expected)
    assert load_refiner(save_refiner(refiner, tmp_path / "r.pt")).confidence_scale == 2.0
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="confidence_scale"):
            MatchRefiner(confidence_scale=bad)
    with pytest.raises(ValueError, match="offsets"):
        refiner.confidence(torch.zeros(3))
    # A file of format version 1 has no scale in its config: it loads without a confidence.
    blob = torch.load(tmp_path / "r.pt", weights_only=True)
    blob["version"], blob["config"] = 1, {k: v for k, v in blob["config"].items() if k != "confidence_scale"}
    torch.save(blob, tmp_path / "v1.pt")
    assert load_refiner(tmp_path / "v1.pt").confidence_scale is None


def test_the_refiners_confidence_ranks_the_rules_matches(tiny_pairs):
    import copy

    from coffee import Coffee
    from coffee.eval.coffee_method import CoffeeMethod

    shipped = Coffee.from_pretrained()
    plain, weighed = copy.deepcopy(shipped.refiner), copy.deepcopy(shipped.refiner)
    plain.confidence_scale, weighed.confidence_scale = None, 1.0
    a, b = Coffee(shipped.model, refiner=plain), Coffee(shipped.model, refiner=weighed)
    im0, im1, K, sun0, sun1 = _numpy(tiny_pairs[0])
    f0, f1 = a.extract(im0, K, sun0), a.extract(im1, K, sun1)
    ma, mb = a.match(f0, f1), b.match(f0, f1)
    (pa, sa), (pb, sb) = (ma.pairs, ma.scores), (mb.pairs, mb.scores)
    assert len(pa) >= 5 and (np.diff(sb) <= 0).all()
    # The same matches (the rule's), each probability times exp(-|move|^2) of the refiner's move.
    moves = ma.moves
    np.testing.assert_allclose(mb.probabilities, [dict(zip(map(tuple, pa), sa))[tuple(p)] for p in pb])
    expected = dict(zip(map(tuple, pa), sa * np.exp(-(np.linalg.norm(moves, axis=1) ** 2))))
    assert sorted(map(tuple, pb)) == sorted(expected)
    np.testing.assert_allclose(sb, [expected[tuple(p)] for p in pb], rtol=1e-9)
    assert not np.array_equal(pa, pb)  # the moves differ, so the order does
    # relative_pose solves on those matches in that order, at the positions match_points gives them.
    est = b.relative_pose(im0, im1, K, sun0, sun1)
    np.testing.assert_array_equal(est.matches, pb)
    np.testing.assert_allclose(est.match_scores, sb)
    np.testing.assert_allclose(est.points1, mb.points1)
    np.testing.assert_allclose(est.points1, b.match(mb.features0, mb.features1, pairs=pb).points1)
    # The evaluation's method scores and places them as the pipeline does.
    method = CoffeeMethod(coffee=b)
    g0, g1 = method.detect_and_describe(im0, K, sun0), method.detect_and_describe(im1, K, sun1)
    matches, scores = method.match(g0, g1)
    np.testing.assert_array_equal(matches, pb)
    np.testing.assert_allclose(scores, sb)
    np.testing.assert_allclose(method.match_points(g0, g1, matches), est.points1)
    np.testing.assert_allclose(method.match_points(g0, g1, matches[:3].copy()), est.points1[:3])


def test_refiner_training_takes_widths_and_a_shadow_context(tmp_path):
    from coffee.data import make_tiny_split
    from coffee.lit import refiner as R

    root = tmp_path / "data"
    make_tiny_split(root, "train", num_pairs=2, image_size=128, seed=1)
    make_tiny_split(root, "val", num_pairs=1, image_size=128, seed=2)
    argv = ["--data", str(root), "--pairs", "2", "--val-pairs", "1", "--batch", "32", "--epochs", "1"]
    argv += ["--radius", "5", "--widths", "8", "8", "--shadow-context", "2"]
    R.main([*argv, "--out", str(tmp_path / "a.pt"), "--run-dir", str(tmp_path / "a")])
    out = load_refiner(tmp_path / "a.pt")
    assert out.widths == [8, 8] and out.shadow_context == 2
    # Its samples were read cut: the patches' columns past the cut repeat the last one kept.
    (cached,) = [p for p in (tmp_path / "a").glob("samples.train-*.pt")]
    patches = torch.load(cached, weights_only=True)["patches0"].float()
    assert len(patches) and torch.equal(patches[..., 8:], patches[..., 7:8].expand_as(patches[..., 8:]))
    with pytest.raises(SystemExit, match="leave out --widths"):
        b = ["--init", str(tmp_path / "a.pt"), "--widths", "4", "--out", str(tmp_path / "b.pt")]
        R.main([*argv[:10], *b, "--run-dir", str(tmp_path / "b")])
