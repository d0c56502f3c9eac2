"""Every experiment config composes with Hydra's compose API and instantiates data, model and trainer."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate
from omegaconf import OmegaConf

from coffee import Coffee
from coffee.config import config_dir
from coffee.lit import CoffeeModule

EXPERIMENTS = sorted(p.stem for p in (Path(config_dir()) / "experiment").glob("*.yaml"))


def _compose(tmp_path: Path, overrides: list[str]):
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose(
            config_name="train",
            overrides=[f"paths.output_dir={tmp_path}", f"data.root={tmp_path / 'data'}", *overrides],
        )


def test_the_experiments_are_the_six_recipes():
    assert set(EXPERIMENTS) == {"quickstart", "smoke", "paper", "reference", "finetune", "shipped"}


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_instantiates(name, tmp_path):
    import lightning as L

    # Instantiating the paper's full model is cheap; a GPU trainer is not available here. (finetune and
    # shipped build their model from weights in train.build; here the config's own model is instantiated.)
    cfg = _compose(tmp_path, [f"experiment={name}", "trainer.accelerator=cpu"])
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
    cfg = _compose(tmp_path, ["experiment=paper"])
    assert cfg.model.optimizer._target_ == "torch.optim.Adam" and cfg.model.optimizer.lr == pytest.approx(
        1e-5
    )
    assert cfg.model.scheduler.gamma == pytest.approx(0.95) and cfg.trainer.max_epochs == 50
    assert (cfg.model.matcher.descriptor_dim, cfg.model.matcher.n_layers, cfg.model.matcher.num_heads) == (
        256,
        9,
        4,
    )
    assert cfg.model.gt_threshold == 1.0 and cfg.model.detector.max_keypoints == 4096


@pytest.mark.parametrize("spelling", ["experiment=reference", "+experiment=reference"])
def test_both_experiment_spellings_select_it(spelling, tmp_path):
    """lightning-hydra-template's `experiment=NAME` and this project's `+experiment=NAME` (coffee.train)."""
    from coffee.train import plain_experiment_overrides

    cfg = _compose(tmp_path, plain_experiment_overrides([spelling]))
    assert cfg.model.descriptor.descriptor_dim == 128 and cfg.data.root == str(tmp_path / "data")
    assert cfg.optimized_metric == "val/precision@100" == cfg.callbacks.model_checkpoint.monitor
    assert _compose(tmp_path, []).optimized_metric == "val/f1"


@pytest.mark.parametrize("name", ["coffee", "paper", "reference", "tiny"])
def test_model_options_build_their_architecture(name, tmp_path):
    """Each model option is the base file plus an architecture; the matcher reads the descriptor's width."""
    cfg = _compose(tmp_path, [f"model={name}"])
    model = instantiate(cfg.model)
    assert model.descriptor.descriptor_dim == cfg.model.descriptor.descriptor_dim == model.matcher.input_dim
    assert model.detector.max_keypoints == cfg.model.detector.max_keypoints
    assert model.hparams.detector == {"max_keypoints": cfg.model.detector.max_keypoints, "nms_radius": 1}
    # A narrower descriptor on the command line carries the matcher's input with it.
    cfg = _compose(tmp_path, [f"model={name}", "model.descriptor.descriptor_dim=32"])
    assert cfg.model.matcher.input_dim == 32


def test_ddp_trainer_group(tmp_path):
    cfg = _compose(tmp_path, ["trainer=ddp", "trainer.devices=8", "trainer.num_nodes=2"])
    assert cfg.trainer.strategy == "ddp" and cfg.trainer.num_nodes == 2 and not cfg.trainer.sync_batchnorm


def test_typo_gives_hydra_error(tmp_path):
    with pytest.raises(ConfigCompositionException, match="lrr"):
        _compose(tmp_path, ["experiment=smoke", "model.lrr=0.1"])
    with pytest.raises(ConfigCompositionException, match="lrr"):
        _compose(tmp_path, ["model.optimizer.lrr=0.1"])
    with pytest.raises(ConfigCompositionException, match="nope"):
        _compose(tmp_path, ["experiment=nope"])
    with pytest.raises(ConfigCompositionException, match="nope"):
        _compose(tmp_path, ["model=nope"])


def test_generator_options_are_one_dataclass(tmp_path):
    """conf/generate.yaml, conf/data/*.yaml and conf/evaluate.yaml take every generator option (defaults,
    types) from GenerateOptions; a misspelt or mistyped option is refused when composing."""
    import dataclasses

    from coffee.data.options import GenerateOptions

    defaults = dataclasses.asdict(GenerateOptions())
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        gen = compose(config_name="generate", overrides=["shard=1", "num_shards=3", "options.spp=4"])
        evaluate = compose(config_name="evaluate")
        for overrides, config in (
            (["options.sppp=1"], "generate"),
            (["data.generate.options.spp=four"], "evaluate"),
        ):
            with pytest.raises(ConfigCompositionException):
                compose(config_name=config, overrides=overrides)
        ranged = compose(config_name="generate", overrides=["+options.shape_ranges.roughness=[0.5,10]"])
    options = OmegaConf.to_container(gen.options, resolve=True)
    assert options.keys() == defaults.keys() and options["spp"] == 4
    from coffee.data.generate import _make_options

    assert _make_options(OmegaConf.to_container(ranged.options)).shape_ranges == {"roughness": [0.5, 10.0]}
    assert (options["shard"], options["num_shards"]) == (1, 3)  # the top-level keys, once
    assert (
        OmegaConf.to_container(evaluate.data.generate.options)["model_min_faces"]
        == defaults["model_min_faces"]
    )
    tiny = _compose(tmp_path, ["data=tiny"]).data.generate_options
    assert (tiny.subdivisions, tiny.spp, tiny.fov_deg) == (4, 2, defaults["fov_deg"])
    with pytest.raises(ConfigCompositionException, match="sppp"):
        _compose(tmp_path, ["data.generate_options.sppp=1"])


def test_the_reference_recipe_trains_fast_and_validates_whole(tmp_path):
    """8 pairs a step over two processes, training steps at 128 keypoints, validation at 512, on 3840
    pairs, the paper's 0.95 decay per 160 steps."""
    cfg = _compose(tmp_path, ["experiment=reference"])
    assert cfg.trainer.devices * cfg.data.batch_size == 8 and cfg.trainer.strategy == "ddp"
    assert cfg.model.train_max_keypoints == 128 and cfg.model.detector.max_keypoints == 512
    assert cfg.data.num_pairs.train == 3840 and cfg.model.scheduler.gamma == pytest.approx(0.95**3, abs=1e-3)


def test_shipped_is_the_last_stage_and_needs_its_start(tmp_path):
    """+experiment=shipped: the sixth stage's weights given with ckpt=, LightGlue's loss at every keypoint on
    the working frames, the large turns beside the reference pairs, a warm-up then a cosine per step."""
    import torch

    from coffee.train import build

    cfg = _compose(tmp_path, ["experiment=shipped", "trainer.accelerator=cpu"])
    assert cfg.ckpt is None and cfg.ckpt_weights_only and cfg.validate_first
    assert cfg.trainer.devices == 1 and cfg.trainer.get("strategy") is None and cfg.data.batch_size == 2
    assert cfg.model.loss == "lightglue" and cfg.model.train_at_working_scale
    assert cfg.model.train_max_keypoints is None
    assert cfg.data.num_pairs.train == 3840 and list(cfg.data.extra_train) == ["data/turns", "data/turns"]
    assert (
        cfg.model.scheduler._target_ == "coffee.lit.schedules.warmup_cosine"
        and "gamma" not in cfg.model.scheduler
    )
    assert cfg.model.scheduler.T_max == cfg.trainer.max_steps == 1600
    assert cfg.callbacks.model_checkpoint.save_top_k == -1
    out = instantiate(cfg.model).configure_optimizers()
    opt, sched = out["optimizer"], out["lr_scheduler"]["scheduler"]
    assert out["lr_scheduler"]["interval"] == "step" and isinstance(sched, torch.optim.lr_scheduler.LambdaLR)
    assert type(opt) is torch.optim.AdamW
    assert opt.param_groups[0]["lr"] == pytest.approx(3e-5 / cfg.model.scheduler.warmup_steps)
    with pytest.raises(ValueError, match="ckpt=PATH"):
        build(cfg)


def test_finetune_starts_from_the_shipped_weights_at_their_working_scale(tmp_path):
    """+experiment=finetune: the shipped network (architecture, rule, scale, weights), this recipe's way of
    training it; the pose term is one override away; a missing start names itself."""
    import torch

    from coffee.train import _build_model
    from coffee.weights import default_checkpoint

    cfg = _compose(tmp_path, ["experiment=finetune", "trainer.accelerator=cpu"])
    assert cfg.ckpt == "reference" and cfg.ckpt_weights_only and not cfg.data.generate_if_missing
    assert cfg.model.scheduler.T_max == cfg.trainer.max_steps
    module = _build_model(cfg)
    shipped = Coffee.from_pretrained(default_checkpoint()).model
    assert module.model.config == shipped.config and module.hparams.train_at_working_scale
    assert module.model.working.scale == shipped.working.scale
    assert all(torch.equal(v, shipped.state_dict()[k]) for k, v in module.model.state_dict().items())
    assert module.hparams.loss == "lightglue" and module._pose_loss is None
    posed = _build_model(
        _compose(tmp_path, ["experiment=finetune", "model.pose_loss_weight=1.0", "model.train_detector=true"])
    )
    assert posed._pose_loss is not None and posed.hparams.pose_loss_kwargs == {"top_k": 256}
    assert any(p.requires_grad for p in posed.detector.parameters())
    with pytest.raises(FileNotFoundError, match=r"absent\.ckpt"):
        _build_model(_compose(tmp_path, ["experiment=finetune", f"ckpt={tmp_path / 'absent.ckpt'}"]))
    with pytest.raises(ValueError, match="ckpt=PATH"):
        _build_model(_compose(tmp_path, ["experiment=finetune", "ckpt=null"]))
