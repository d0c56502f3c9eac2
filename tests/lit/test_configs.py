"""Every experiment config composes with Hydra's compose API and instantiates data, model and trainer."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate
from omegaconf import OmegaConf

from coffee.config import config_dir
from coffee.lit import CoffeeModule

EXPERIMENTS = sorted(p.stem for p in (Path(config_dir()) / "experiment").glob("*.yaml"))


def _compose(tmp_path: Path, overrides: list[str]):
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose(
            config_name="train",
            overrides=[f"paths.output_dir={tmp_path}", f"data.root={tmp_path / 'data'}", *overrides],
        )


def test_every_experiment_is_listed():
    assert {"quickstart", "paper", "finetune_pose", "smoke"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_instantiates(name, tmp_path):
    import lightning as L

    # Instantiating the paper's full model is cheap; a GPU trainer is not available here. (finetune_pose
    # builds its model from a checkpoint in train.build; here the config's own model is instantiated.)
    cfg = _compose(tmp_path, [f"+experiment={name}", "trainer.accelerator=cpu"])
    OmegaConf.resolve(cfg)
    assert cfg.model._target_ == "coffee.lit.CoffeeModule"
    datamodule = instantiate(cfg.data)
    assert isinstance(datamodule, L.LightningDataModule)
    model = instantiate(cfg.model)
    assert isinstance(model, CoffeeModule)
    # Layers got plain containers, never a DictConfig.
    assert type(model.hparams.matcher) is dict and type(model.hparams.detector) is dict
    assert model.matcher.n_layers == cfg.model.matcher.n_layers
    if cfg.trainer.get("strategy") is None:
        callbacks = [instantiate(c) for c in cfg.callbacks.values()]
        trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=instantiate(cfg.logger))
        assert isinstance(trainer, L.Trainer)


def test_paper_recipe_is_the_papers(tmp_path):
    cfg = _compose(tmp_path, ["+experiment=paper"])
    assert cfg.model.optimizer == "adam" and cfg.model.lr == pytest.approx(1e-5)
    assert cfg.model.lr_gamma == pytest.approx(0.95) and cfg.trainer.max_epochs == 50
    assert (cfg.model.matcher.descriptor_dim, cfg.model.matcher.n_layers, cfg.model.matcher.num_heads) == (
        256,
        9,
        4,
    )
    assert cfg.model.gt_threshold == 1.0


def test_ddp_trainer_group(tmp_path):
    cfg = _compose(tmp_path, ["trainer=ddp", "trainer.devices=8", "trainer.num_nodes=2"])
    assert cfg.trainer.strategy == "ddp" and cfg.trainer.num_nodes == 2 and not cfg.trainer.sync_batchnorm


def test_finetune_pose_needs_a_checkpoint(tmp_path):
    from coffee.train import build

    cfg = _compose(tmp_path, ["+experiment=finetune_pose"])
    assert cfg.ckpt_weights_only and cfg.model.pose_loss_weight > 0 and cfg.model.train_detector
    with pytest.raises(ValueError, match="ckpt=PATH"):
        build(cfg)
    cfg = _compose(tmp_path, ["+experiment=finetune_pose", f"ckpt={tmp_path / 'absent.ckpt'}"])
    with pytest.raises(FileNotFoundError, match=r"absent\.ckpt"):
        build(cfg)


def test_typo_gives_hydra_error(tmp_path):
    with pytest.raises(ConfigCompositionException, match="lrr"):
        _compose(tmp_path, ["+experiment=smoke", "model.lrr=0.1"])
    with pytest.raises(ConfigCompositionException, match="nope"):
        _compose(tmp_path, ["+experiment=nope"])
