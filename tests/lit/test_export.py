"""Exporting a training checkpoint keeps exactly what inference needs, and refuses what is not one."""

from __future__ import annotations

import pytest
import torch

from coffee.lit import CoffeeModule
from coffee.lit.export import export_checkpoint, export_weights, main

SMALL = {
    "detector": {"max_keypoints": 64},
    "descriptor": {"descriptor_dim": 32, "block_widths": [8, 8, 16, 32], "decoder_widths": [16, 16, 16]},
    "matcher": {"descriptor_dim": 32, "input_dim": 32, "n_layers": 1, "num_heads": 2},
    "min_gt_matches": 1,
}


@pytest.mark.slow
def test_export_round_trip(tiny_pairs_root, tmp_path, quiet_trainer):
    from torch.utils.data import DataLoader

    from coffee.data import AsteroidPairs
    from coffee.pipeline import Coffee

    model = CoffeeModule(**SMALL)
    trainer = quiet_trainer(2)
    trainer.fit(model, DataLoader(AsteroidPairs(tiny_pairs_root, "train"), batch_size=2))
    full = tmp_path / "full.ckpt"
    trainer.save_checkpoint(full)
    slim = export_checkpoint(full, tmp_path / "slim.ckpt", {"seed": 0})
    assert slim.stat().st_size < full.stat().st_size  # the optimiser's moments are gone
    assert "optimizer_states" not in torch.load(slim, weights_only=False)
    assert (tmp_path / "slim.json").read_text().strip() == '{\n  "seed": 0\n}'
    loaded = CoffeeModule.load_from_checkpoint(slim, map_location="cpu")
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    assert Coffee.from_pretrained(slim).matcher.n_layers == 1
    # The plain weights file: the same layers, and the working scale the run measured on its frames.
    pt = export_weights(full, tmp_path / "model.pt")
    coffee = Coffee.from_pretrained(pt)
    assert (
        coffee.matcher.n_layers == 1 and coffee.model.config["working_scale"] == model.hparams.working_scale
    )
    assert coffee.model.working.scale.size == 128  # the training frames' size
    for (name, a), (_, b) in zip(model.model.state_dict().items(), coffee.model.state_dict().items()):
        assert torch.equal(a, b), name


def test_export_refuses_what_is_not_a_checkpoint(tmp_path):
    bad = tmp_path / "weights.pt"
    torch.save({"weights": torch.zeros(3)}, bad)
    with pytest.raises(ValueError, match="not a CoffeeModule checkpoint"):
        export_checkpoint(bad, tmp_path / "out.ckpt")


def test_the_shipped_weights_are_the_first_reference_grown_and_fine_tuned(
    tmp_path, capsys, reference_v1, learned_packages
):
    """coffee-reference.pt started as `python -m coffee.lit.export coffee-reference-v1.ckpt start.pt
    --working-scale reference --matcher-from aliked` (conf/experiment/lightglue.yaml): the same network, the
    frozen detector's settings unchanged but its spacing (re-exported with --nms-radius 2 for the fifth
    stage), the descriptor and the matcher trained."""
    from coffee.model import DETECTOR_DEFAULTS, REFERENCE_WORKING_SCALE
    from coffee.pipeline import default_checkpoint

    shipped = torch.load(default_checkpoint(), weights_only=True)
    main([str(reference_v1), str(tmp_path / "start.pt"), "--working-scale", "reference",
          "--matcher-from", "aliked"])  # fmt: skip
    assert "wrote" in capsys.readouterr().out
    start = torch.load(tmp_path / "start.pt", weights_only=True)
    assert start["config"]["descriptor"] == shipped["config"]["descriptor"]
    # The shipped file names the frame its matcher reads keypoints in, the default one.
    assert {"position_frame": "image", **start["config"]["matcher"]} == shipped["config"]["matcher"]
    # The shipped file names the keypoint floor; the start takes it as every model does that names none.
    assert {**DETECTOR_DEFAULTS, **start["config"]["detector"]} == {
        **shipped["config"]["detector"],
        "nms_radius": 1,
    }
    assert shipped["config"]["detector"]["nms_radius"] == 2
    # Exported with --working-scale-factor 2: the reference data's scale, twice as fine.
    assert start["config"]["working_scale"] == REFERENCE_WORKING_SCALE.config
    assert shipped["config"]["working_scale"] == REFERENCE_WORKING_SCALE.scaled(2.0).config
    assert start["state_dict"].keys() == shipped["state_dict"].keys()
    moved = {
        k.partition(".")[0]
        for k, v in shipped["state_dict"].items()
        if not torch.equal(start["state_dict"][k], v)
    }
    assert moved == {"descriptor", "matcher"}
    # Without the flag an old checkpoint carries no working scale (it never measured one), so it cannot be
    # made finer; with one, --working-scale-factor 2 doubles it.
    assert export_weights(reference_v1, tmp_path / "plain.pt").is_file()
    assert torch.load(tmp_path / "plain.pt", weights_only=True)["config"]["working_scale"] is None
    with pytest.raises(ValueError, match="needs a working scale"):
        export_weights(reference_v1, tmp_path / "no.pt", working_scale_factor=2.0)
    main(
        [
            str(reference_v1),
            str(tmp_path / "fine.pt"),
            "--working-scale",
            "reference",
            "--working-scale-factor",
            "2",
        ]
    )
    fine = torch.load(tmp_path / "fine.pt", weights_only=True)["config"]["working_scale"]
    assert fine == REFERENCE_WORKING_SCALE.scaled(2.0).config


def test_add_patches_grows_the_descriptor_without_changing_its_output(tmp_path):
    """``--add-patches``: the weights file reads oriented patches, and describes as before until trained."""
    from coffee.model import load_weights

    module = CoffeeModule(**SMALL, working_scale=None).eval()
    src = tmp_path / "run.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, src)
    main([str(src), str(tmp_path / "grown.pt"), "--add-patches", "5", "2.0"])
    grown = load_weights(tmp_path / "grown.pt").eval()
    assert grown.config["descriptor"]["patch_size"] == 5
    image = torch.rand(1, 1, 48, 48) * 0.8
    K = torch.tensor([[[48.0, 0, 23.5], [0, 48.0, 23.5], [0, 0, 1]]])
    sun = torch.tensor([[0.5, -0.3, 0.8]])
    with torch.no_grad():
        a = module.model.extract(image, K, sun, working_scale=False)
        b = grown.extract(image, K, sun, working_scale=False)
    assert a.mask.any()
    torch.testing.assert_close(b.descriptors, a.descriptors)
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "grown.ckpt"), "--add-patches", "5", "2.0"])


def test_support_edges_keeps_the_weights_and_changes_the_sites(tmp_path):
    """``--support edges``: the same weights, convolving over every edge site from then on."""
    from coffee.model import load_weights

    module = CoffeeModule(**SMALL, working_scale=None).eval()
    src = tmp_path / "run.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, src)
    main([str(src), str(tmp_path / "edges.pt"), "--support", "edges"])
    edges = load_weights(tmp_path / "edges.pt")
    assert edges.descriptor.support == "edges"
    assert all(torch.equal(v, module.model.state_dict()[k]) for k, v in edges.state_dict().items())
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "edges.ckpt"), "--support", "edges"])


def test_matcher_from_a_packaged_lightglue_keeps_the_descriptor(tmp_path, learned_packages):
    """``--matcher-from aliked 3``: the descriptor's weights as they were, LightGlue's first 3 layers as the
    matcher; for a descriptor of another width only the input projection is new, made to take it."""
    from coffee.eval.learned import pretrained_matcher
    from coffee.model import load_weights

    small = {**SMALL, "descriptor": {**SMALL["descriptor"], "descriptor_dim": 128}}
    small["matcher"] = {**SMALL["matcher"], "input_dim": 128}
    module = CoffeeModule(**small, working_scale=None).eval()
    src = tmp_path / "run.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, src)
    main([str(src), str(tmp_path / "lg.pt"), "--matcher-from", "aliked", "3"])
    grown = load_weights(tmp_path / "lg.pt")
    assert grown.config["matcher"]["n_layers"] == 3 and grown.config["matcher"]["descriptor_dim"] == 256
    before = module.model.state_dict()
    after = grown.state_dict()
    kept = [k for k in before if k.startswith(("descriptor.", "detector."))]
    assert kept and all(torch.equal(after[k], before[k]) for k in kept)
    _, state = pretrained_matcher("aliked", 3)
    assert all(torch.equal(after[f"matcher.{k}"], v) for k, v in state.items())
    narrow = CoffeeModule(**SMALL, working_scale=None)
    torch.save({"state_dict": narrow.state_dict(), "hyper_parameters": dict(narrow.hparams)}, src)
    export_weights(src, tmp_path / "narrow.pt", matcher=("aliked", 3))
    narrowed = load_weights(tmp_path / "narrow.pt").state_dict()
    assert narrowed["matcher.input_proj.weight"].shape == (256, 32)
    _, state32 = pretrained_matcher("aliked", 3, input_dim=32)
    assert all(torch.equal(narrowed[f"matcher.{k}"], v) for k, v in state32.items())
    assert not torch.equal(state32["input_proj.weight"][:, :32], state["input_proj.weight"][:, :32])
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "lg.ckpt"), "--matcher-from", "aliked"])


def test_match_rule_ships_with_the_weights(tmp_path):
    """``--match-rule``: the weights carry the chosen rule and the same layers; bad rules are refused."""
    from coffee.model import MatchRule, load_weights

    module = CoffeeModule(**SMALL, working_scale=None).eval()
    src = tmp_path / "run.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, src)
    main([str(src), str(tmp_path / "rule.pt"), "--match-rule", "0.05", "400", "128"])
    ruled = load_weights(tmp_path / "rule.pt")
    chosen = MatchRule(min_score=0.05, max_matches=400, min_matches=128)
    assert ruled.match_rule == chosen != module.model.match_rule
    assert all(torch.equal(v, module.model.state_dict()[k]) for k, v in ruled.state_dict().items())
    for bad in (["0.05", "40.5", "128"], ["2", "400", "128"]):  # not whole; a probability above 1
        with pytest.raises((SystemExit, ValueError)):
            main([str(src), str(tmp_path / "bad.pt"), "--match-rule", *bad])
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "rule.ckpt"), "--match-rule", "0.05", "400", "128"])


def test_a_weights_file_reexports_with_another_keypoint_spacing(tmp_path):
    """A weights file is a source too: ``--nms-radius`` changes the detector's spacing and nothing else."""
    from coffee.model import load_weights, save_weights

    model = CoffeeModule(**SMALL, working_scale=None).eval().model
    src = save_weights(model, tmp_path / "shipped.pt")
    main([str(src), str(tmp_path / "nms2.pt"), "--nms-radius", "2"])
    spaced = load_weights(tmp_path / "nms2.pt")
    assert spaced.detector.nms_radius == 2 != model.detector.nms_radius
    assert spaced.config == {**model.config, "detector": {**model.config["detector"], "nms_radius": 2}}
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in spaced.state_dict().items())
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "nms2.ckpt"), "--nms-radius", "2"])


def test_matcher_layers_keeps_the_first_layers_and_their_heads(tmp_path):
    """``--matcher-layers K``: the cut matcher gives what the full one gives after its K-th layer."""
    from coffee.model import load_weights, save_weights

    deeper = {**SMALL, "matcher": {**SMALL["matcher"], "n_layers": 3}}
    model = CoffeeModule(**deeper, working_scale=None).model
    src = save_weights(model.eval(), tmp_path / "full.pt")
    main([str(src), str(tmp_path / "cut.pt"), "--matcher-layers", "2"])
    cut = load_weights(tmp_path / "cut.pt")
    assert cut.matcher.n_layers == 2 and len(cut.matcher.transformers) == 2
    assert len(cut.matcher.log_assignment) == 2 and len(cut.matcher.token_confidence) == 1
    torch.manual_seed(0)
    d = model.matcher.input_dim
    kpts = (torch.rand(1, 20, 2) * 64, torch.rand(1, 15, 2) * 64)
    args = (*kpts, torch.randn(1, 20, d), torch.randn(1, 15, d))
    size = torch.tensor([64.0, 64.0])
    full, short = model.matcher.train(), cut.matcher.train()
    full.layer_outputs = True  # training mode with deep supervision: every layer's assignment
    want = full(*args, size, size).layer_log_assignments[1]
    got = short(*args, size, size)
    torch.testing.assert_close(got.log_assignment, want)
    kept = model.state_dict()
    same = (torch.equal(v, kept[k]) for k, v in cut.state_dict().items() if "confidence_thresholds" not in k)
    assert all(same)
    for bad in ("0", "4"):
        with pytest.raises(SystemExit):
            main([str(src), str(tmp_path / "bad.pt"), "--matcher-layers", bad])
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "cut.ckpt"), "--matcher-layers", "2"])


def test_position_frame_ships_with_the_weights(tmp_path):
    """``--position-frame light``: the same weights, the matcher reading keypoints in the light's frame."""
    from coffee.model import load_weights, save_weights

    model = CoffeeModule(**SMALL, working_scale=None).eval().model
    src = save_weights(model, tmp_path / "shipped.pt")
    main([str(src), str(tmp_path / "light.pt"), "--position-frame", "light"])
    light = load_weights(tmp_path / "light.pt")
    assert light.matcher.position_frame == "light" != model.matcher.position_frame
    assert light.config == {**model.config, "matcher": {**model.config["matcher"], "position_frame": "light"}}
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in light.state_dict().items())
    for bad in (["--position-frame", "sun"], ["--position-frame", "light", "--nms-radius", "2"]):
        with pytest.raises(SystemExit):
            main([str(src), str(tmp_path / "light.ckpt"), *bad])
