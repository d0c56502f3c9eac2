"""``python -m coffee.train [experiment=NAME] [key=value ...]``: train COFFEE with Lightning and Hydra.

The configuration is ``conf/train.yaml`` (shipped in the wheel as ``coffee.conf``) with the groups data,
model, trainer, logger and callbacks (and ``schedule``, which replaces the model's learning-rate schedule when
an experiment or ``+schedule=NAME`` asks); ``conf/experiment/*.yaml`` bundles recipes (quickstart, smoke,
paper, reference, finetune, shipped), chosen with ``experiment=NAME`` or ``+experiment=NAME``.
``main`` returns the final value of ``optimized_metric`` for Hydra's sweepers.

``ckpt=PATH`` resumes a run from a checkpoint, with the network it saved whatever the model group says;
with ``ckpt_weights_only=true`` only the network is taken from it and a new run starts (what
``finetune`` and ``quickstart`` do): then ``ckpt`` may also be a weights file of
``Coffee.save_pretrained`` or ``reference``, the model shipped in the package. Without ``ckpt``, a run
whose output directory already holds ``checkpoints/last.ckpt`` resumes from it (fix the directory with
``hydra.run.dir=DIR``).

``validate_first=true`` validates the start before a new run trains (logged at step 0: the first point of
a fine-tune's learning curve).

``train(cfg)`` is the same job without the command line, for tests and notebooks that compose a config.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import hydra
from hydra.utils import instantiate
from omegaconf import DictConfig

from coffee.config import config_dir

if TYPE_CHECKING:  # Lightning and the model load when a job runs, not for --help or --cfg.
    import lightning as L

    from coffee.lit.module import CoffeeModule

__all__ = ["build", "cli", "main", "metric_value", "plain_experiment_overrides", "resolve_resume", "train"]


def resolve_resume(cfg: DictConfig) -> str | None:
    """The checkpoint to resume from: ``cfg.ckpt`` unless weights-only, else ``last.ckpt`` of this run."""
    if cfg.get("ckpt") and not cfg.get("ckpt_weights_only", False):
        from coffee.weights import weights_path

        # A shipped name too, so that `ckpt=reference` alone is told to add ckpt_weights_only.
        path = weights_path(str(cfg.ckpt))
        if not path.is_file():
            raise FileNotFoundError(f"ckpt={cfg.ckpt} does not exist")
        _read_resumable(path)  # a clear error now, not Lightning's KeyError after the build
        return str(path)
    if cfg.get("auto_resume", True):
        last = Path(str(cfg.paths.checkpoint_dir)) / "last.ckpt"
        if last.is_file():
            return str(last)
    return None


def _read_resumable(path: Path) -> dict[str, Any]:
    """The training checkpoint at ``path``, memory-mapped (only its keys are read; Lightning loads the
    tensors once, later). Resuming needs the training state; a weights file holds only weights."""
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception as err:  # whatever makes it unreadable, the same clear message
        raise ValueError(f"ckpt={path} is not a readable checkpoint: {err}") from err
    if not isinstance(state, dict) or "optimizer_states" not in state:
        raise ValueError(
            f"ckpt={path} holds weights only (no optimiser state to resume from): to start a new run "
            "from these weights add ckpt_weights_only=true"
        )
    return state


# What a resumed run takes from its checkpoint rather than from the command's model group.
_SAVED_NETWORK = ("detector", "descriptor", "matcher", "match_rule", "working_scale")


def _start_weights(cfg: DictConfig) -> Path | None:
    """The weights a fine-tune starts from (``ckpt=PATH`` or a shipped name, ``reference`` or ``fast``, with
    ``ckpt_weights_only``)."""
    if not (cfg.get("ckpt") and cfg.get("ckpt_weights_only", False)):
        return None
    from coffee.weights import weights_path

    return weights_path(str(cfg.ckpt))


def _build_model(cfg: DictConfig, resume: str | None = "auto") -> CoffeeModule:
    if cfg.get("ckpt_weights_only", False) and not cfg.get("ckpt"):
        raise ValueError(
            "ckpt_weights_only=true fine-tunes a trained network: give it with ckpt=PATH (a checkpoint "
            "or weights file) or ckpt=reference (the shipped model)"
        )
    if resume == "auto":
        resume = resolve_resume(cfg)
    if resume is not None:
        # A resumed run continues the network it saved (a fine-tune of a wider shipped model included,
        # whose architecture the command's model group does not say); how it trains is the config's.
        saved = _read_resumable(Path(resume)).get("hyper_parameters") or {}
        network = {name: saved[name] for name in _SAVED_NETWORK if name in saved}
        return instantiate(cfg.model, _partial_=True)(**network)
    if (path := _start_weights(cfg)) is not None:
        from coffee.weights import load_weights

        if not path.is_file():
            raise FileNotFoundError(f"ckpt={cfg.ckpt} does not exist ({path})")
        # The weights' architecture, match rule and working scale (CoffeeModel.config); this config's way
        # of training them (loss, pose term, optimiser, ...): every other argument of the module.
        # Lightning checkpoints and weights files load the same way.
        network = load_weights(path)
        module = instantiate(cfg.model, _partial_=True)(**network.config)
        module.model.load_state_dict(network.state_dict())
        return module
    return instantiate(cfg.model)


def build(
    cfg: DictConfig, resume: str | None = "auto"
) -> tuple[L.LightningDataModule, CoffeeModule, L.Trainer]:
    """Instantiate the data module, the model and the trainer (with its callbacks and logger).

    ``resume``: the checkpoint the run will resume from (its network is built), None for none, or
    ``"auto"`` to find it as :func:`resolve_resume` does.
    """
    datamodule = instantiate(cfg.data)
    model = _build_model(cfg, resume)
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None]
    logger = instantiate(cfg.logger) if cfg.get("logger") else False
    trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=logger)
    return datamodule, model, trainer


def _save_last(trainer: L.Trainer) -> None:
    """Write ``last.ckpt`` once more at the end of a run that has one: the ``last`` callback saves after a
    validation, so a run that reaches ``max_steps`` (or ``max_time``) between two would lose the steps since
    (every rank calls this: saving is collective under DDP, rank 0 writes)."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    if trainer.interrupted or trainer.global_step == 0:
        return
    for callback in trainer.callbacks:
        if isinstance(callback, ModelCheckpoint) and callback.filename == "last" and callback.dirpath:
            # The step it last saved at, which every rank's copy of the callback agrees on (a file read
            # would not, across nodes); an epoch's end is saved already, with the loops as resuming needs.
            if getattr(callback, "_last_global_step_saved", -1) != trainer.global_step:
                trainer.save_checkpoint(Path(callback.dirpath) / f"last{callback.FILE_EXTENSION}")
            return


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
        A dict with ``metrics`` (the final ``val/*`` values as floats), ``callback_metrics`` (every final
        value the trainer holds, as floats), ``best_checkpoint``, ``last_checkpoint``, ``wall_time_s`` and
        ``comparison``.
    """
    import lightning as L

    start = time.perf_counter()
    L.seed_everything(int(cfg.seed), workers=True)
    ckpt_path = resolve_resume(cfg)
    datamodule, model, trainer = build(cfg, ckpt_path)
    if ckpt_path and trainer.is_global_zero:
        print(f"resuming from {ckpt_path}")
    if cfg.get("validate_first", False) and not ckpt_path:
        # The start's validation, logged at step 0: where a fine-tune's learning curve begins.
        (first,) = trainer.validate(model, datamodule=datamodule, verbose=False)
        if trainer.is_global_zero:
            print("start validation: " + ", ".join(f"{k} {float(v):.4f}" for k, v in sorted(first.items())))
    trainer.fit(model, datamodule=datamodule, ckpt_path=ckpt_path)
    _save_last(trainer)
    logged = {k: float(v) for k, v in trainer.callback_metrics.items()}
    metrics = {k: v for k, v in logged.items() if k.startswith("val/")}
    best, last = _best_checkpoint(trainer)
    wall = time.perf_counter() - start
    comparison = None
    if trainer.is_global_zero:
        _report(metrics, best, last, wall, trainer)
        if cfg.get("compare_with"):
            start = _start_weights(cfg)
            comparison = compare_on_validation(model, datamodule, list(cfg.compare_with), start)
    return {
        "metrics": metrics,
        "callback_metrics": logged,
        "best_checkpoint": best,
        "last_checkpoint": last,
        "wall_time_s": wall,
        "comparison": comparison,
    }


def compare_on_validation(
    model: CoffeeModule, datamodule, baselines: list[str], start: str | Path | None = None
) -> dict[str, dict]:
    """The trained model beside baseline methods on the validation pairs, measured by the evaluation.

    COFFEE runs as users get it (``coffee.pipeline.Coffee`` with the model's match rule and working scale,
    and the shipped match refiner when it fits the model, as ``Coffee.from_pretrained`` would load it),
    the baselines as in ``python -m coffee.evaluate`` (untuned Lowe ratio): the same pairs, ground truth,
    P@100, best F1 and rotation error of five-point MAGSAC on the 100 best matches. With ``start`` (the
    weights a fine-tune started from), those weights too, as ``Coffee.from_pretrained(start)`` runs them, in
    the row "start": the table then shows what the run changed.
    Prints one table.

    Returns:
        The evaluation's summary per method name.
    """
    from coffee.eval.baselines import build_method
    from coffee.eval.coffee_method import CoffeeMethod
    from coffee.eval.evaluate import run_evaluation
    from coffee.pipeline import Coffee
    from coffee.weights import fitting_refiner, load_refiner

    pairs = datamodule.datasets["val"]
    refiner = fitting_refiner(model.model)
    coffee = Coffee(model.model, refiner=None if refiner is None else load_refiner(refiner)).eval()
    methods = [CoffeeMethod(coffee=coffee)]
    if start is not None:
        methods.append(CoffeeMethod(coffee=Coffee.from_pretrained(start), name="start"))
    methods += [build_method(name) for name in baselines]
    results, _ = run_evaluation(methods, pairs, ks=(100,), pose_ks=(100,), progress=False)
    summary = results["methods"]
    print(f"\non the {len(pairs)} validation pairs, as `python -m coffee.evaluate` measures them:")
    head = f"{'method':<12} {'P@100':>7} {'best F1':>8} {'rot. err. mean / median (deg)':>31} {'no pose':>8}"
    print(f"  {head}")
    for name, m in summary.items():
        if m.get("unavailable"):
            print(f"  {name:<12} {m['unavailable']}")
            continue
        rot = m["rotation_error"]["100"]
        print(
            f"  {name:<12} {m['precision_at_k']['100']:>7.3f} {m['best_f1']:>8.3f} "
            f"{math.degrees(rot['mean']):>17.2f} / {math.degrees(rot['median']):<11.2f} "
            f"{rot['failures']:>5}/{m['num_pairs']}"
        )
    if refiner is None:
        print("  (COFFEE without match refinement: the shipped refiner does not fit this model's keypoints)")
    return summary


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


def metric_value(metrics: Mapping[str, Any], name: str | None) -> float | None:
    """The final value of a logged metric (``trainer.callback_metrics``) as a float.

    None without a name, and None with a warning (that lists what was logged) when the metric was never
    logged: a typo in ``optimized_metric``, or a run without validation (``trainer.limit_val_batches=0``),
    whose training itself succeeded. A sweeper refuses the None, so a sweep still stops there.
    """
    if not name:
        return None
    if name not in metrics:
        warnings.warn(
            f"optimized_metric={name} was not logged; the run logged {sorted(metrics)} (set optimized_metric "
            "to one of them, or null)",
            stacklevel=2,
        )
        return None
    return float(metrics[name])


@hydra.main(config_path=config_dir(), config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    """Hydra entry point; returns the final ``optimized_metric`` (what Hydra's sweepers maximise)."""
    return metric_value(train(cfg)["callback_metrics"], cfg.get("optimized_metric"))


def plain_experiment_overrides(args: Sequence[str]) -> list[str]:
    """``+experiment=NAME`` as ``experiment=NAME``: both spellings select an experiment.

    ``train.yaml`` lists ``experiment: null`` in its defaults (lightning-hydra-template's layout, where an
    experiment is chosen with ``experiment=NAME``), and Hydra refuses to append (``+``) a group that is
    already in the defaults list; the ``+`` spelling of earlier versions of this command keeps working.
    """
    return [a[1:] if a.startswith("+experiment=") else a for a in args]


def cli() -> float | None:
    """``python -m coffee.train``: :func:`main` on the command line, either experiment spelling taken."""
    sys.argv[1:] = plain_experiment_overrides(sys.argv[1:])
    return main()


if __name__ == "__main__":
    cli()
