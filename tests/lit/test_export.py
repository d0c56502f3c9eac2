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


def _checkpoint(module: CoffeeModule, path):
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


def test_the_shipped_recipes_exports_give_the_shipped_network(tmp_path, capsys, learned_packages):
    """+experiment=shipped's exports: a reference model grown with ``--working-scale reference
    --matcher-from aliked``, its scale made 2x finer and its keypoints 2 px apart, ships as the network of
    coffee-reference.pt (the same config, the same tensors' names and shapes; the match rule aside)."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from coffee.config import config_dir
    from coffee.model import REFERENCE_WORKING_SCALE
    from coffee.weights import default_checkpoint, load_weights

    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["experiment=reference", f"paths.output_dir={tmp_path}"])
    first = _checkpoint(
        instantiate(cfg.model), tmp_path / "first.ckpt"
    )  # working_scale "auto": never measured
    main(
        [str(first), str(tmp_path / "stage1.pt"), "--working-scale", "reference", "--matcher-from", "aliked"]
    )
    assert "wrote" in capsys.readouterr().out
    stage1 = load_weights(tmp_path / "stage1.pt")
    assert stage1.working.scale.config == REFERENCE_WORKING_SCALE.config
    main([str(tmp_path / "stage1.pt"), str(tmp_path / "stage2.pt"), "--working-scale-factor", "2"])
    main([str(tmp_path / "stage2.pt"), str(tmp_path / "start5.pt"), "--nms-radius", "2"])
    start5 = load_weights(tmp_path / "start5.pt")
    shipped = load_weights(default_checkpoint())
    assert {k: v for k, v in start5.config.items() if k != "match_rule"} == {
        k: v for k, v in shipped.config.items() if k != "match_rule"
    }
    theirs = shipped.state_dict()
    assert {k: v.shape for k, v in start5.state_dict().items()} == {k: v.shape for k, v in theirs.items()}
    # The frozen detector's tensors are the start's; the descriptor's and the matcher's trained.
    moved = {k.partition(".")[0] for k, v in start5.state_dict().items() if not torch.equal(v, theirs[k])}
    assert moved == {"descriptor", "matcher"}


def test_a_working_scale_factor_needs_a_working_scale(tmp_path):
    """A checkpoint that never measured a scale cannot be made finer; the reference data's can."""
    from coffee.model import REFERENCE_WORKING_SCALE

    src = _checkpoint(CoffeeModule(**SMALL, working_scale=None), tmp_path / "run.ckpt")
    assert (
        torch.load(export_weights(src, tmp_path / "plain.pt"), weights_only=True)["config"]["working_scale"]
        is None
    )
    with pytest.raises(ValueError, match="needs a working scale"):
        export_weights(src, tmp_path / "no.pt", working_scale_factor=2.0)
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "no.pt"), "--working-scale-factor", "2"])
    fine = export_weights(src, tmp_path / "fine.pt", working_scale="reference", working_scale_factor=2.0)
    assert (
        torch.load(fine, weights_only=True)["config"]["working_scale"]
        == REFERENCE_WORKING_SCALE.scaled(2.0).config
    )
    with pytest.raises(ValueError, match="working_scale"):
        export_weights(src, tmp_path / "bad.pt", working_scale="measured")
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "fine.ckpt"), "--working-scale", "reference"])


@pytest.mark.parametrize(
    "flag",
    [["--matcher-layers", "2"], ["--add-patches", "5", "2.0"], ["--support", "edges"],
     ["--position-frame", "light"], ["--matcher-from", "aliked", "3"], ["--matcher-from", "disk"]],
)  # fmt: skip
def test_weight_surgery_is_not_an_export_option(tmp_path, flag):
    src = _checkpoint(CoffeeModule(**SMALL, working_scale=None), tmp_path / "run.ckpt")
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "out.pt"), *flag])
    assert not (tmp_path / "out.pt").exists()


def test_matcher_from_a_packaged_lightglue_keeps_the_descriptor(tmp_path, learned_packages):
    """``--matcher-from aliked``: the detector's and descriptor's weights as they were, ALIKED's LightGlue as
    the matcher; for a descriptor of another width only the input projection is new, made to take it.
    ``xfeat``: XFeat's LighterGlue, 6 layers 96 wide."""
    from coffee.matching.pretrained import pretrained_matcher
    from coffee.weights import load_weights

    small = {**SMALL, "descriptor": {**SMALL["descriptor"], "descriptor_dim": 128}}
    small["matcher"] = {**SMALL["matcher"], "input_dim": 128}
    module = CoffeeModule(**small, working_scale=None).eval()
    src = _checkpoint(module, tmp_path / "run.ckpt")
    main([str(src), str(tmp_path / "lg.pt"), "--matcher-from", "aliked"])
    grown = load_weights(tmp_path / "lg.pt")
    assert grown.config["matcher"]["n_layers"] == 9 and grown.config["matcher"]["descriptor_dim"] == 256
    before = module.model.state_dict()
    after = grown.state_dict()
    kept = [k for k in before if k.startswith(("descriptor.", "detector."))]
    assert kept and all(torch.equal(after[k], before[k]) for k in kept)
    _, state = pretrained_matcher("aliked")
    assert all(torch.equal(after[f"matcher.{k}"], v) for k, v in state.items())
    narrow = CoffeeModule(**SMALL, working_scale=None)
    src = _checkpoint(narrow, tmp_path / "narrow.ckpt")
    narrowed = load_weights(export_weights(src, tmp_path / "narrow.pt", matcher_from="aliked")).state_dict()
    assert narrowed["matcher.input_proj.weight"].shape == (256, 32)
    _, state32 = pretrained_matcher("aliked", input_dim=32)
    assert all(torch.equal(narrowed[f"matcher.{k}"], v) for k, v in state32.items())
    assert not torch.equal(state32["input_proj.weight"][:, :32], state["input_proj.weight"][:, :32])
    fast = load_weights(export_weights(src, tmp_path / "fast.pt", matcher_from="xfeat"))
    assert (fast.matcher.n_layers, fast.matcher.descriptor_dim, fast.matcher.input_dim) == (6, 96, 32)
    with pytest.raises(ValueError, match="matcher_from"):
        export_weights(src, tmp_path / "disk.pt", matcher_from="disk")
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "lg.ckpt"), "--matcher-from", "aliked"])


def test_match_rule_ships_with_the_weights(tmp_path):
    """``--match-rule``: the weights carry the chosen rule and the same layers; bad rules are refused."""
    from coffee.model import MatchRule
    from coffee.weights import load_weights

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
    from coffee.weights import load_weights, save_weights

    model = CoffeeModule(**SMALL, working_scale=None).eval().model
    src = save_weights(model, tmp_path / "shipped.pt")
    main([str(src), str(tmp_path / "nms2.pt"), "--nms-radius", "2"])
    spaced = load_weights(tmp_path / "nms2.pt")
    assert spaced.detector.nms_radius == 2 != model.detector.nms_radius
    assert spaced.config == {**model.config, "detector": {**model.config["detector"], "nms_radius": 2}}
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in spaced.state_dict().items())
    with pytest.raises(SystemExit):
        main([str(src), str(tmp_path / "nms2.ckpt"), "--nms-radius", "2"])
