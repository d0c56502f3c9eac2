"""``python -m coffee.bench train``: the recipes compose, and a recipe run reports every process's epochs."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir

from coffee.config import config_dir
from coffee.eval.bench import train as B
from coffee.lit import CoffeeModule
from coffee.weights import default_checkpoint


@pytest.mark.parametrize("name", sorted(B.RECIPES))
def test_recipe_overrides_compose(name):
    """A renamed key in the reference experiment or model config fails here, not in the bench."""
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["experiment=reference", *B.RECIPES[name]])
    if name == "before":
        assert cfg.trainer.devices == 1 and cfg.data.batch_size == 4 and not cfg.model.cache_detections
    else:
        pairs_a_step, budget = (8, 128) if name == "after" else (4, None)
        assert cfg.trainer.devices * cfg.data.batch_size == pairs_a_step and cfg.trainer.strategy == "ddp"
        assert cfg.model.cache_detections and cfg.data.in_memory
        assert cfg.model.train_max_keypoints == budget


@pytest.mark.slow  # two short trainings, one of them over 2 DDP processes
def test_run_recipe_times_every_process(tiny_pairs_root, tmp_path):
    before = B.run_recipe("before", tiny_pairs_root, pairs=4, epochs=2, work=tmp_path)
    after = B.run_recipe("after", tiny_pairs_root, pairs=4, epochs=2, work=tmp_path)
    assert before["processes"] == 1 and after["processes"] == 2
    for r in (before, after):
        assert r["first"] > 0 and r["later"] > 0 and r["wall"] > 0
    # Each rank of the DDP run wrote its epochs: 2 pairs a rank an epoch.
    assert sorted(p.name for p in (tmp_path / "after").glob("rank*.json")) == ["rank0.json", "rank1.json"]


def test_stage_timing_models_are_the_recipes_and_the_shipped_layers():
    """--model reference builds the layers +experiment=reference trains (128 x 5 LightGlue on the 128-d
    descriptor); --model shipped the shipped ones."""
    recipe = CoffeeModule(**B.MODELS["reference"]())
    assert (recipe.matcher.n_layers, recipe.descriptor.descriptor_dim) == (5, 128)
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["experiment=reference"])
    assert recipe.hparams.matcher["descriptor_dim"] == cfg.model.matcher.descriptor_dim == 128
    shipped = torch.load(default_checkpoint(), map_location="cpu", weights_only=True)["config"]
    # The file's matcher settings as the weights load them (a retired key of the file left out).
    assert B.MODELS["shipped"]()["matcher"] == {
        k: v for k, v in shipped["matcher"].items() if k != "position_frame"
    }
    assert CoffeeModule(**B.MODELS["shipped"]()).matcher.n_layers == shipped["matcher"]["n_layers"] == 9
