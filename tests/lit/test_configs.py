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


def test_every_experiment_is_listed():
    assert {"quickstart", "paper", "finetune_pose", "smoke"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_instantiates(name, tmp_path):
    import lightning as L

    # Instantiating the paper's full model is cheap; a GPU trainer is not available here. (finetune_pose
    # builds its model from a checkpoint in train.build; here the config's own model is instantiated.)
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


def test_reference_option_is_the_first_reference_architecture(tmp_path, reference_v1):
    """model=reference builds the network of coffee/weights/coffee-reference-v1.ckpt (its weights load)."""
    from coffee.model import load_weights

    first = load_weights(reference_v1)
    model = instantiate(_compose(tmp_path, ["model=reference"]).model)
    for name in ("detector", "descriptor", "matcher"):
        assert model.model.config[name] == first.config[name], name
    model.model.load_state_dict(first.state_dict())


def test_lightglue_experiment_needs_its_grown_start(tmp_path):
    """+experiment=lightglue (the shipped model's recipe) fine-tunes a grown start, given with ckpt=."""
    from coffee.train import build

    cfg = _compose(tmp_path, ["experiment=lightglue"])
    assert cfg.model.loss == "lightglue" and cfg.ckpt_weights_only and cfg.data.num_pairs.train == 1280
    with pytest.raises(ValueError, match="ckpt=PATH"):
        build(cfg)


@pytest.mark.parametrize("name", [n for n in EXPERIMENTS if n.startswith("lightglue")] + ["patches"])
def test_later_stages_keep_the_recipe_they_were_trained_with(name, tmp_path):
    """The reference recipe trains at 8 pairs a step and 128 keypoints on 3840 pairs; the shipped model's
    stages (and the measured patches run), which inherit its data and schedule, keep 4 pairs a step at
    every keypoint, their pairs and their decay."""
    reference = _compose(tmp_path, ["experiment=reference"])
    assert reference.trainer.devices * reference.data.batch_size == 8
    assert reference.model.train_max_keypoints == 128
    assert reference.data.num_pairs.train == 3840 and reference.model.scheduler.gamma == 0.857
    cfg = _compose(tmp_path, [f"experiment={name}"])
    assert cfg.trainer.devices * cfg.data.batch_size == 4 and cfg.model.train_max_keypoints is None
    # Their pairs (the continuation and what follows it rendered 1280 more) and, where it decays per
    # epoch, their schedule.
    assert cfg.data.num_pairs.train == (1280 if name in ("lightglue", "patches") else 2560)
    if cfg.model.scheduler._target_.endswith("ExponentialLR"):
        assert cfg.model.scheduler.gamma == 0.95


def test_ddp_trainer_group(tmp_path):
    cfg = _compose(tmp_path, ["trainer=ddp", "trainer.devices=8", "trainer.num_nodes=2"])
    assert cfg.trainer.strategy == "ddp" and cfg.trainer.num_nodes == 2 and not cfg.trainer.sync_batchnorm


def test_finetune_pose_needs_a_checkpoint(tmp_path):
    from coffee.train import build

    cfg = _compose(tmp_path, ["experiment=finetune_pose"])
    assert cfg.ckpt_weights_only and cfg.model.pose_loss_weight > 0 and cfg.model.train_detector
    with pytest.raises(ValueError, match="ckpt=PATH"):
        build(cfg)
    cfg = _compose(tmp_path, ["experiment=finetune_pose", f"ckpt={tmp_path / 'absent.ckpt'}"])
    with pytest.raises(FileNotFoundError, match=r"absent\.ckpt"):
        build(cfg)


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


def test_lightglue_continue_decays_by_cosine_per_step(tmp_path):
    """The shipped model's last run: the model's ExponentialLR replaced (no gamma left), stepped per step."""
    import torch

    cfg = _compose(tmp_path, ["experiment=lightglue_continue", "trainer.accelerator=cpu"])
    assert "gamma" not in cfg.model.scheduler
    assert cfg.model.scheduler.T_max == cfg.trainer.max_steps == 1600
    out = instantiate(cfg.model).configure_optimizers()
    sched = out["lr_scheduler"]["scheduler"]
    assert (
        type(sched) is torch.optim.lr_scheduler.CosineAnnealingLR
        and out["lr_scheduler"]["interval"] == "step"
    )
    assert sched.eta_min == pytest.approx(2e-6) and out["optimizer"].defaults["lr"] == pytest.approx(1e-4)


def test_lightglue_working_scale_resamples_from_the_weights_scale(tmp_path):
    """The working-scale fine-tune resamples its frames to the scale the start's weights carry."""
    from coffee.train import _build_model

    cfg = _compose(
        tmp_path, ["experiment=lightglue_working_scale", "trainer.accelerator=cpu", "ckpt=reference"]
    )
    assert cfg.model.train_at_working_scale and cfg.model.scheduler.T_max == cfg.trainer.max_steps
    module = _build_model(cfg)
    shipped = Coffee.from_pretrained().model.working.scale
    assert module.hparams.train_at_working_scale and module.model.working.scale == shipped


def test_lightglue_working_scale_continue_warms_up_then_decays(tmp_path):
    """The fifth stage: the warm-up + cosine replaces the cosine, per step, from a fraction of the rate."""
    import torch

    cfg = _compose(tmp_path, ["experiment=lightglue_working_scale_continue", "trainer.accelerator=cpu"])
    assert cfg.model.scheduler._target_ == "coffee.lit.schedules.warmup_cosine"
    assert cfg.validate_first and cfg.model.train_at_working_scale
    assert cfg.model.scheduler.T_max == cfg.trainer.max_steps and cfg.model.scheduler.warmup_steps > 0
    out = instantiate(cfg.model).configure_optimizers()
    opt, sched = out["optimizer"], out["lr_scheduler"]["scheduler"]
    assert out["lr_scheduler"]["interval"] == "step" and isinstance(sched, torch.optim.lr_scheduler.LambdaLR)
    peak = cfg.model.optimizer.lr
    assert opt.param_groups[0]["lr"] == pytest.approx(peak / cfg.model.scheduler.warmup_steps)


def test_lightglue_cameras_reads_a_second_camera_and_keeps_every_checkpoint(tmp_path):
    """The seventh stage: the sixth's recipe with the 512 px / 30 degree renders beside the reference's."""
    from pathlib import Path

    cfg = _compose(tmp_path, ["experiment=lightglue_cameras", "trainer.accelerator=cpu"])
    assert list(cfg.data.extra_train) == ["data/cam512"] and cfg.model.train_at_working_scale
    assert cfg.model.scheduler.T_max == cfg.trainer.max_steps
    assert cfg.model.optimizer.lr == pytest.approx(3e-5)
    assert cfg.callbacks.model_checkpoint.save_top_k == -1
    assert instantiate(cfg.data).extra_train == [(Path("data/cam512"), "train")]
