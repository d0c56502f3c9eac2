"""CoffeeModel: the match rule, the features bundle, the weights file, and the working scale on renders."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from coffee.model import (
    DETECTOR_DEFAULTS,
    REFERENCE_WORKING_SCALE,
    CoffeeModel,
    MatchRule,
    mutual_nearest_neighbours,
)
from coffee.weights import convert_lightning_checkpoint, load_weights, save_weights

SMALL = {
    "detector": {"max_keypoints": 512},
    "descriptor": {"descriptor_dim": 32, "block_widths": [8, 8, 16, 32], "decoder_widths": [16, 16, 16]},
    "matcher": {"descriptor_dim": 32, "input_dim": 32, "n_layers": 1, "num_heads": 2},
}


def _log_assignment(probs: list[list[float]]) -> torch.Tensor:
    """(1,N+1,M+1) log-assignment holding ``probs`` (N,M) and log(1e-6) in the dustbins."""
    p = torch.tensor(probs, dtype=torch.float64)
    la = torch.full((1, p.shape[0] + 1, p.shape[1] + 1), math.log(1e-6), dtype=torch.float64)
    la[0, :-1, :-1] = p.clamp(min=1e-300).log()
    return la


# ---- the match rule ----------------------------------------------------------------------------------------

# Rows 0-3 of view 0 against columns 0-3 of view 1. Mutual pairs: (0,1) 0.9, (1,0) 0.4, (2,3) 0.05,
# (3,2) 0.02; (0,0) 0.3 is not one (column 0's best row is 1).
PROBS = [
    [0.3, 0.9, 0.0, 0.0],
    [0.4, 0.01, 0.0, 0.0],
    [0.0, 0.0, 0.01, 0.05],
    [0.0, 0.0, 0.02, 0.01],
]


def test_mutual_nearest_neighbours_hand_case():
    j, p = mutual_nearest_neighbours(_log_assignment(PROBS))
    assert j.tolist() == [[1, 0, 3, 2]]
    torch.testing.assert_close(p[0], torch.tensor([0.9, 0.4, 0.05, 0.02], dtype=torch.float64))
    # Masking column 1 leaves row 0 with column 0, which prefers row 1: row 0 has no mutual partner.
    j, p = mutual_nearest_neighbours(_log_assignment(PROBS), mask1=torch.tensor([[True, False, True, True]]))
    assert j.tolist() == [[-1, 0, 3, 2]] and p[0, 0] == 0


@pytest.mark.parametrize(
    ("rule", "expected"),
    [
        (MatchRule(0.0, 100, 0), [(0, 1), (1, 0), (2, 3), (3, 2)]),  # every mutual match, best first
        (MatchRule(0.1, 100, 0), [(0, 1), (1, 0)]),  # the floor
        (MatchRule(0.0, 2, 0), [(0, 1), (1, 0)]),  # at most
        (MatchRule(0.5, 100, 3), [(0, 1), (1, 0), (2, 3)]),  # topped up below the floor to at least 3
        (MatchRule(0.95, 100, 10), [(0, 1), (1, 0), (2, 3), (3, 2)]),  # as many as there are
        (MatchRule(0.1, 1, 1), [(0, 1)]),
    ],
)
def test_match_rule_hand_cases(rule, expected):
    ((pairs, scores),) = rule.select(_log_assignment(PROBS))
    assert [tuple(p) for p in pairs.tolist()] == expected and pairs.dtype == torch.int64
    assert torch.all(scores[:-1] >= scores[1:])


def test_match_rule_batches_masks_and_empty_sets():
    la = _log_assignment(PROBS).expand(2, -1, -1).clone()
    mask0 = torch.tensor([[True] * 4, [True, True, False, False]])
    out = MatchRule(0.0, 100, 0).select(la, mask0, torch.ones(2, 4, dtype=torch.bool))
    assert len(out[0][0]) == 4 and out[1][0].tolist() == [[0, 1], [1, 0]]
    ((pairs, scores),) = MatchRule().select(torch.zeros(1, 1, 5))
    assert pairs.shape == (0, 2) and scores.shape == (0,)


def test_match_rule_config_and_bad_values():
    rule = MatchRule(0.2, 50, 10)
    assert MatchRule.from_config(rule.config) == rule and MatchRule.from_config(None) == MatchRule()
    with pytest.raises(ValueError, match="min_matches"):
        MatchRule(0.1, 10, 20)
    with pytest.raises(ValueError, match="min_score"):
        MatchRule(1.5, 10, 0)
    with pytest.raises(ValueError, match="max_matches must be a whole number"):
        MatchRule(0.1, 40.5, 0)


# ---- model, features and weights ---------------------------------------------------------------------------


def test_config_round_trip_and_a_mismatched_matcher_is_refused():
    model = CoffeeModel(**SMALL, match_rule={"max_matches": 50}, working_scale=REFERENCE_WORKING_SCALE.config)
    assert model.config["match_rule"]["max_matches"] == 50
    assert model.config["working_scale"] == REFERENCE_WORKING_SCALE.config
    assert CoffeeModel.from_config(model.config).config == model.config
    assert CoffeeModel(**SMALL).working is None and CoffeeModel(**SMALL).config["working_scale"] is None
    with pytest.raises(ValueError, match="input_dim"):
        CoffeeModel(**{**SMALL, "matcher": {**SMALL["matcher"], "input_dim": 64, "descriptor_dim": 64}})
    with pytest.raises(TypeError):
        CoffeeModel.from_config({**model.config, "unknown": 1})


def test_the_model_detector_has_the_keypoint_floor_unless_told_otherwise():
    model = CoffeeModel(**SMALL)
    assert model.detector.min_keypoints == DETECTOR_DEFAULTS["min_keypoints"] > 0
    assert model.detector.fallback_edge_threshold == DETECTOR_DEFAULTS["fallback_edge_threshold"]
    assert model.detector.fallback_edge_threshold < float(model.detector.edge_threshold)
    assert CoffeeModel.from_config(model.config).detector.min_keypoints == model.detector.min_keypoints
    off = CoffeeModel(**{**SMALL, "detector": {"max_keypoints": 512, "min_keypoints": 0}})
    assert off.detector.min_keypoints == 0 and off.config["detector"]["min_keypoints"] == 0


def test_weights_file_round_trip_and_refusals(tmp_path):
    model = CoffeeModel(**SMALL)
    path = save_weights(model, tmp_path / "m.pt")
    blob = torch.load(path, weights_only=True)
    assert (blob["format"], blob["version"]) == ("coffee-model", 1) and blob["config"] == model.config
    loaded = load_weights(path)
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    torch.save({**blob, "version": 99}, tmp_path / "new.pt")
    with pytest.raises(ValueError, match="version"):
        load_weights(tmp_path / "new.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="neither"):
        load_weights(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="not found"):
        load_weights(tmp_path / "missing.pt")


def test_a_lightning_checkpoint_converts_with_its_rule_and_scale():
    """``model.*`` entries are the network (the module's other state is not); the hyper-parameters give the
    rule and the working scale, one never measured ("auto": the run never trained) counting as none."""
    model = CoffeeModel(**SMALL)
    hparams = {**SMALL, "match_rule": {"max_matches": 7}, "working_scale": REFERENCE_WORKING_SCALE.config}
    ckpt = {
        "state_dict": {
            **{f"model.{k}": v for k, v in model.state_dict().items()},
            "matching_loss.dummy": torch.zeros(1),
        },
        "hyper_parameters": hparams,
    }
    config, state = convert_lightning_checkpoint(ckpt)
    assert config["match_rule"]["max_matches"] == 7 and config["working_scale"]["extent"] == 133.0
    assert set(state) == set(model.state_dict())
    CoffeeModel.from_config(config).load_state_dict(state)  # strict: exactly the layers
    config, _ = convert_lightning_checkpoint({**ckpt, "hyper_parameters": {**SMALL, "working_scale": "auto"}})
    assert config["working_scale"] is None and config["match_rule"] == MatchRule().config
    # Layers at the top level are not the network: nothing of them is taken.
    top = {"state_dict": model.state_dict(), "hyper_parameters": hparams}
    assert convert_lightning_checkpoint(top)[1] == {}


def test_the_shipped_weights_load_as_the_model_they_ship(tmp_path):
    """Both shipped files load strictly into today's model, their matcher's stored position frame (the
    image's, the only one) read over; saved again, their config no longer names it."""
    from coffee.weights import default_checkpoint

    for name in ("reference", "fast"):
        path = default_checkpoint(name)
        assert torch.load(path, weights_only=True)["config"]["matcher"]["position_frame"] == "image"
        shipped = load_weights(path)
        assert "position_frame" not in shipped.config["matcher"]
        again = load_weights(save_weights(shipped, tmp_path / f"{name}.pt"))
        assert again.config == shipped.config
    blob = torch.load(default_checkpoint(), weights_only=True)
    blob["config"]["matcher"]["position_frame"] = "light"
    torch.save(blob, tmp_path / "light.pt")
    with pytest.raises(TypeError, match="position_frame"):
        load_weights(tmp_path / "light.pt")


# ---- on rendered frames ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Four frames of the training distribution (256 px, f = 256 px, the generator's defaults)."""
    from coffee.data import AsteroidPairs, make_tiny_split

    root = tmp_path_factory.mktemp("model_frames")
    make_tiny_split(root, "test", num_pairs=2, image_size=256, seed=5)
    ds = AsteroidPairs(root, "test")
    return [
        (ds[i][f"image{k}"][None], ds[i][f"K{k}"][None], ds[i][f"sun{k}"][None]) for i in (0, 1) for k in "01"
    ]


@pytest.fixture(scope="module")
def model() -> CoffeeModel:
    torch.manual_seed(0)
    return CoffeeModel(**SMALL, working_scale=REFERENCE_WORKING_SCALE).eval()


def _valid(f) -> torch.Tensor:
    return f.image_keypoints[0][f.mask[0]]


def test_extract_and_match_keep_the_graph(model, frames):
    (img0, K0, s0), (img1, K1, s1) = frames[:2]
    f0, f1 = model.extract(img0, K0, s0), model.extract(img1, K1, s1)
    assert f0.image_size.tolist() == [[256, 256]] and f0.descriptors.shape[-1] == 32
    out = model.match(f0, f1)
    out.log_assignment[:, :-1, :-1].exp().sum().backward()
    grads = [p.grad for p in model.descriptor.parameters() if p.grad is not None]
    assert grads and any(float(g.abs().sum()) > 0 for g in grads)
    model.zero_grad()


def test_edge_support_describes_the_same_keypoints_from_more_sites(model, frames, tmp_path):
    img, K, sun = frames[0]
    cfg = {**SMALL, "descriptor": {**SMALL["descriptor"], "support": "edges"}}
    edges = CoffeeModel(**cfg, working_scale=REFERENCE_WORKING_SCALE).eval()
    edges.load_state_dict(model.state_dict())
    with torch.no_grad():
        f, g = model.extract(img, K, sun), edges.extract(img, K, sun)
    assert torch.equal(f.keypoints, g.keypoints)
    assert g.descriptors.shape == f.descriptors.shape and not torch.allclose(g.descriptors, f.descriptors)
    again = load_weights(save_weights(edges, tmp_path / "edges.pt")).eval()
    assert again.descriptor.support == "edges"
    with torch.no_grad():
        torch.testing.assert_close(again.extract(img, K, sun).descriptors, g.descriptors)


def test_training_frames_are_resampled_by_about_one(model, frames):
    """The reference working scale comes from this distribution: its frames keep (about) their scale."""
    with torch.no_grad():
        scales = [float(model.extract(*f).frame.scale) for f in frames]
    # The reference validation frames span 0.76-1.37 (5-95 %): the body's lit extent varies with phase.
    assert all(0.7 < s < 1.45 for s in scales), scales
    assert 0.8 < float(np.median(scales)) < 1.25, scales


def test_a_frame_upscaled_and_padded_gives_the_same_keypoints(model, frames):
    """2x the resolution and a margin of space around it: the same keypoints in the frame's own pixels."""
    pad = (37, 11, 20, 50)  # left, right, top, bottom
    near1 = near15 = total = 0
    for img, K, sun in frames:
        up = F.pad(F.interpolate(img, scale_factor=2, mode="bilinear", align_corners=False), pad)
        K_up = K.clone()
        K_up[:, :2, :2] *= 2
        K_up[:, 0, 2] = 2 * (K[:, 0, 2] + 0.5) - 0.5 + pad[0]  # the pixel-centre convention
        K_up[:, 1, 2] = 2 * (K[:, 1, 2] + 0.5) - 0.5 + pad[2]
        with torch.no_grad():
            a, b = _valid(model.extract(img, K, sun)), _valid(model.extract(up, K_up, sun))
        b = (b - torch.tensor([pad[0], pad[2]]) + 0.5) / 2 - 0.5  # back to the original frame's pixels
        d = torch.cdist(a, b).min(1).values
        near1, near15, total = near1 + int((d < 1).sum()), near15 + int((d < 1.5).sum()), total + len(a)
    # Measured: 77 % within 1 px, 90 % within 1.5 px (perpendicular to its ray a keypoint sits on a pixel
    # centre of the working frame, whose grid lands a fraction of a pixel apart in the two).
    assert total > 200 and near1 / total > 0.6 and near15 / total > 0.8, (near1, near15, total)


@pytest.mark.parametrize("exposure", ["dim-16bit", "bright-8bit"])
def test_8_and_16_bit_exposures_give_the_same_keypoints(model, frames, exposure):
    """A 16-bit camera exposing at 8 % of full scale, or an 8-bit one near saturation, as floats in [0, 1]."""
    img, K, sun = frames[0]
    if exposure == "dim-16bit":
        other = torch.round(img * 0.08 * 65535) / 65535
    else:
        other = torch.round((img * 1.1).clamp(max=1) * 255) / 255
    with torch.no_grad():
        a, b = _valid(model.extract(img, K, sun)), _valid(model.extract(other, K, sun))
    d = torch.cdist(a, b).min(1).values
    assert float((d < 0.5).float().mean()) > 0.85


def test_a_black_frame_is_no_pose_with_its_reason(frames):
    from coffee.pipeline import Coffee

    img, K, sun = frames[0]
    coffee = Coffee(CoffeeModel(**SMALL, working_scale=REFERENCE_WORKING_SCALE)).eval()
    result = coffee.relative_pose(np.zeros((300, 400), np.float32), img[0, 0].numpy(), K[0], sun[0], sun[0])
    assert not result.ok and "no body" in result.reason and result.reason.startswith("extract0")
