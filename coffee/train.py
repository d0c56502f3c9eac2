"""``python -m coffee.train [+experiment=NAME] [key=value ...]``: train COFFEE with Lightning and Hydra.

The configuration is ``conf/train.yaml`` (shipped in the wheel as ``coffee.conf``) with the groups data,
model, trainer, logger and callbacks; ``conf/experiment/*.yaml`` bundles recipes (quickstart, paper,
finetune_pose, smoke). ``ckpt=PATH`` resumes a run from a checkpoint; with ``ckpt_weights_only=true`` only
the network is taken from it and a new run starts (what ``finetune_pose`` does). Without ``ckpt``, a run
whose output directory already holds ``checkpoints/last.ckpt`` resumes from it (fix the directory with
``hydra.run.dir=DIR``).

``train(cfg)`` is the same job without the command line, for tests and notebooks that compose a config.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import hydra
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from coffee.config import config_dir

if TYPE_CHECKING:  # Lightning and the model load when a job runs, not for --help or --cfg.
    import lightning as L

    from coffee.lit.module import CoffeeModule

__all__ = ["build", "main", "resolve_resume", "train"]


def resolve_resume(cfg: DictConfig) -> str | None:
    """The checkpoint to resume from: ``cfg.ckpt`` unless weights-only, else ``last.ckpt`` of this run."""
    if cfg.get("ckpt") and not cfg.get("ckpt_weights_only", False):
        path = Path(str(cfg.ckpt)).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"ckpt={cfg.ckpt} does not exist")
        return str(path)
    if cfg.get("auto_resume", True):
        last = Path(str(cfg.paths.checkpoint_dir)) / "last.ckpt"
        if last.is_file():
            return str(last)
    return None


def _build_model(cfg: DictConfig) -> CoffeeModule:
    from coffee.lit.module import TRAINING_KNOBS, CoffeeModule

    if cfg.get("ckpt_weights_only", False) and not cfg.get("ckpt"):
        raise ValueError(
            "ckpt_weights_only=true (e.g. +experiment=finetune_pose) fine-tunes a trained network: "
            "give it with ckpt=PATH/TO/checkpoint.ckpt"
        )
    if cfg.get("ckpt") and cfg.get("ckpt_weights_only", False):
        path = Path(str(cfg.ckpt)).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"ckpt={cfg.ckpt} does not exist")
        # The checkpoint's architecture, this config's way of training it (loss, pose term, optimiser, ...).
        knobs = OmegaConf.to_container(cfg.model, resolve=True)
        overrides = {k: v for k, v in knobs.items() if k in TRAINING_KNOBS}
        return CoffeeModule.load_from_checkpoint(path, map_location="cpu", **overrides)
    return instantiate(cfg.model)


def build(cfg: DictConfig) -> tuple[L.LightningDataModule, CoffeeModule, L.Trainer]:
    """Instantiate the data module, the model and the trainer (with its callbacks and logger)."""
    datamodule = instantiate(cfg.data)
    model = _build_model(cfg)
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None]
    logger = instantiate(cfg.logger) if cfg.get("logger") else False
    trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=logger)
    return datamodule, model, trainer


def _best_checkpoint(trainer: L.Trainer) -> tuple[str | None, str | None]:
    from lightning.pytorch.callbacks import ModelCheckpoint

    for callback in trainer.callbacks:
        if isinstance(callback, ModelCheckpoint):
            best, last = callback.best_model_path, callback.last_model_path
            return (best if best and Path(best).is_file() else None), (
                last if last and Path(last).is_file() else None
            )
    return None, None


def train(cfg: DictConfig) -> dict[str, Any]:
    """Run one training job from a composed config.

    Returns:
        A dict with ``metrics`` (the final ``val/*`` values as floats), ``best_checkpoint``,
        ``last_checkpoint`` and ``wall_time_s``.
    """
    import lightning as L

    start = time.perf_counter()
    L.seed_everything(int(cfg.seed), workers=True)
    datamodule, model, trainer = build(cfg)
    ckpt_path = resolve_resume(cfg)
    if ckpt_path and trainer.is_global_zero:
        print(f"resuming from {ckpt_path}")
    trainer.fit(model, datamodule=datamodule, ckpt_path=ckpt_path)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
    best, last = _best_checkpoint(trainer)
    wall = time.perf_counter() - start
    if trainer.is_global_zero:
        _report(metrics, best, last, wall, trainer)
    return {"metrics": metrics, "best_checkpoint": best, "last_checkpoint": last, "wall_time_s": wall}


def _report(metrics: dict[str, float], best: str | None, last: str | None, wall: float, trainer) -> None:
    order = ["val/precision@100", "val/f1", "val/precision", "val/recall", "val/pixel_error", "val/loss"]
    names = [k for k in order if k in metrics] + sorted(k for k in metrics if k not in order)
    print(f"\ntraining done in {wall:.1f} s ({trainer.current_epoch} epochs, {trainer.global_step} steps)")
    if names:
        print("final validation:")
        for name in names:
            print(f"  {name:<20} {metrics[name]:.4f}")
    else:
        print("final validation: none (no validation ran)")
    print(f"best checkpoint: {best or 'none'}")
    if last:
        print(f"last checkpoint: {last}")


@hydra.main(config_path=config_dir(), config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    """Hydra entry point; returns the final val/f1 (for Hydra's sweepers)."""
    result = train(cfg)
    return result["metrics"].get("val/f1")


if __name__ == "__main__":
    main()
