"""``python -m coffee.train``: a fast_dev_run, resume, weights-only fine-tune, typos, and a wheel install."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path, env: dict | None = None, timeout: int = 600):
    env = {**os.environ, "PYTHONWARNINGS": "ignore", **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "coffee.train", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow  # two interpreter starts: ~10 s idle, much more on a loaded 2-core machine
def test_config_typo_exits_with_hydra_error(tmp_path):
    out = _run(["--cfg", "job", "+experiment=smoke", "model.lrr=1"], cwd=tmp_path)
    assert out.returncode != 0
    assert "Could not override 'model.lrr'" in out.stderr, out.stderr[-2000:]
    out = _run(["--cfg", "job", "+experiment=smokee"], cwd=tmp_path)
    assert out.returncode != 0 and "experiment/smokee" in out.stderr, out.stderr[-2000:]


@pytest.mark.slow  # two interpreter starts
@pytest.mark.parametrize("spelling", ["experiment=smoke", "+experiment=smoke"])
def test_both_experiment_spellings_on_the_command_line(spelling, tmp_path):
    """lightning-hydra-template's ``experiment=NAME`` and the ``+experiment=NAME`` of earlier versions."""
    out = _run(["--cfg", "job", spelling], cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "root: data/smoke" in out.stdout and "n_layers: 1" in out.stdout


def test_metric_value_reads_the_logged_metric():
    import torch

    from coffee.train import metric_value

    logged = {"val/f1": torch.tensor(0.25), "val/precision@100": torch.tensor(0.5)}
    assert metric_value(logged, "val/precision@100") == 0.5 and metric_value(logged, None) is None
    with pytest.warns(UserWarning, match=r"val/f2.*val/f1"):  # a typo, or no validation ran
        assert metric_value(logged, "val/f2") is None


@pytest.mark.slow
def test_fast_dev_run_cli(tiny_pairs_root, tmp_path):
    """One training and one validation batch of the smoke experiment, through the real command line."""
    run_dir = tmp_path / "run"
    out = _run(
        ["+experiment=smoke", "trainer.fast_dev_run=true", f"data.root={tiny_pairs_root}",
         f"hydra.run.dir={run_dir}"],
        cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "training done" in out.stdout and "val/f1" in out.stdout, out.stdout[-3000:]


@pytest.mark.slow
def test_main_returns_the_optimized_metric(tiny_pairs_root, tmp_path):
    """``main`` (what Hydra's sweepers call) returns the final value of ``optimized_metric``."""
    from hydra import compose, initialize_config_dir

    from coffee.config import config_dir
    from coffee.train import main

    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=["experiment=smoke", "trainer.fast_dev_run=true", "optimized_metric=val/precision@100",
                       f"data.root={tiny_pairs_root}", f"paths.output_dir={tmp_path}",
                       "~callbacks.progress_bar"],
        )  # fmt: skip
    value = main(cfg)  # a composed config runs the task function directly
    assert isinstance(value, float) and 0.0 <= value <= 1.0


@pytest.mark.slow
def test_train_checkpoint_resume_and_finetune(tiny_pairs_root, tmp_path):
    """Train one epoch, resume it to two from last.ckpt, then fine-tune its weights with the pose loss."""
    from coffee.lit import CoffeeModule

    root = tiny_pairs_root
    run_dir = tmp_path / "run"
    common = ["+experiment=smoke", f"data.root={root}", f"hydra.run.dir={run_dir}"]
    out = _run(common, cwd=tmp_path)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    last = run_dir / "checkpoints" / "last.ckpt"
    assert last.is_file() and "best checkpoint:" in out.stdout
    best = out.stdout.split("best checkpoint:")[1].split()[0]
    assert Path(best).is_file()

    out = _run([*common, "trainer.max_epochs=2"], cwd=tmp_path)  # same run dir: auto-resume
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert f"resuming from {last}" in out.stdout
    assert CoffeeModule.load_from_checkpoint(last, map_location="cpu") is not None

    import torch

    assert torch.load(last, map_location="cpu", weights_only=False)["epoch"] == 1  # two epochs: 0 and 1
    # Each start logs into its own folder: the resumed run keeps the first one's metrics.
    import csv

    logged = {}
    for version in ("version_0", "version_1"):
        with (run_dir / "logs" / version / "metrics.csv").open() as f:
            logged[version] = {int(r["epoch"]) for r in csv.DictReader(f) if r.get("val/f1")}
    assert logged == {"version_0": {0}, "version_1": {1}}, logged
    # A run that stops at max_steps within an epoch (2 steps an epoch here) keeps its last step in
    # last.ckpt (the callback saves after validations only) with its place in the epoch, and the next
    # start resumes there: step 4 ends epoch 1, step 5 is epoch 2's first.
    steps_dir = tmp_path / "steps"
    by_steps = [
        "+experiment=smoke",
        f"data.root={root}",
        f"hydra.run.dir={steps_dir}",
        "trainer.max_epochs=5",
    ]
    steps_last = steps_dir / "checkpoints" / "last.ckpt"
    for steps, epoch, place in ((3, 1, 1), (4, 1, 0), (5, 2, 1)):
        out = _run([*by_steps, f"trainer.max_steps={steps}"], cwd=tmp_path)
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
        assert steps == 3 or f"resuming from {steps_last}" in out.stdout
        state = torch.load(steps_last, map_location="cpu", weights_only=False)
        (loader,) = state["loops"]["fit_loop"]["state_dict"].get("combined_loader", [None])
        assert loader is not None, (steps, list(state["loops"]["fit_loop"]["state_dict"]))
        assert (state["global_step"], state["epoch"], loader["batches"]) == (steps, epoch, place)
    # An explicit ckpt= resumes the network it saved even when the command's model group says another
    # (a fine-tune of the shipped 256-d model resumed with its recipe's 128-d group crashed in Lightning).
    from hydra import compose, initialize_config_dir

    from coffee.config import config_dir
    from coffee.train import _build_model

    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=["experiment=smoke", f"data.root={root}", f"paths.output_dir={tmp_path / 'other'}",
                       f"ckpt={last}", "model.matcher.descriptor_dim=32", "model.optimizer.lr=1e-4"],
        )  # fmt: skip
    resumed = _build_model(cfg)
    saved = torch.load(last, map_location="cpu", weights_only=False)
    assert resumed.hparams.matcher == saved["hyper_parameters"]["matcher"]
    assert resumed.hparams.matcher["descriptor_dim"] == 64 != cfg.model.matcher.descriptor_dim
    assert resumed.hparams.optimizer["lr"] == 1e-4  # how it trains on is the command's
    resumed.load_state_dict(saved["state_dict"])  # what Lightning does next: every shape fits

    ft_dir = tmp_path / "ft"
    out = _run(
        ["+experiment=finetune", f"ckpt={best}", f"data.root={root}", "trainer.max_epochs=1",
         f"hydra.run.dir={ft_dir}", "model.min_gt_matches=1", "model.pose_loss_weight=1.0",
         "model.train_detector=true"],
        cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    # validate_first: the start's validation at step 0, then the epoch's at its last step.
    with (ft_dir / "logs" / "version_0" / "metrics.csv").open() as f:
        val_steps = [int(r["step"]) for r in csv.DictReader(f) if r.get("val/f1")]
    assert len(val_steps) == 2 and val_steps[0] == 0 < val_steps[1], val_steps
    assert "start validation: val/f1 " in out.stdout, out.stdout[-3000:]
    tuned = CoffeeModule.load_from_checkpoint(ft_dir / "checkpoints" / "last.ckpt", map_location="cpu")
    assert tuned.hparams.pose_loss_weight > 0 and tuned.hparams.train_detector
    assert (
        tuned.hparams.matcher == CoffeeModule.load_from_checkpoint(best, map_location="cpu").hparams.matcher
    )


@pytest.mark.slow
def test_conf_ships_in_the_wheel_and_works_from_a_plain_install(tmp_path):
    """pip wheel, unpack into a site dir, and compose the quickstart config from outside the checkout."""
    import shutil

    # Build from a clean copy: setuptools leaves build/ behind, and a stale one would leak into the wheel.
    src = tmp_path / "src"
    top = {".git", "build", "dist", "outputs", "data", "notebooks", "multirun"}

    def junk(folder: str, names: list[str]) -> set[str]:
        here = {n for n in names if n.endswith(".egg-info") or n == "__pycache__" or n.startswith(".")}
        return here | (top & set(names) if Path(folder) == REPO else set())

    shutil.copytree(REPO, src, ignore=junk)
    wheels = tmp_path / "wheels"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels),
         str(src)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = wheels.glob("coffee-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    # setuptools' package list is explicit: every subpackage of the checkout must be on it.
    packages = {init.parent.relative_to(REPO).as_posix() for init in (REPO / "coffee").rglob("__init__.py")}
    missing = sorted(p for p in packages if f"{p}/__init__.py" not in names)
    assert not missing, f"{missing} are not in {wheel.name}: add them to pyproject.toml's packages"
    for needed in ["coffee/conf/train.yaml", "coffee/conf/model/coffee.yaml", "coffee/conf/trainer/ddp.yaml",
                   "coffee/conf/experiment/quickstart.yaml", "coffee/conf/experiment/paper.yaml",
                   "coffee/conf/experiment/finetune.yaml", "coffee/conf/experiment/smoke.yaml",
                   "coffee/conf/experiment/shipped.yaml", "coffee/conf/experiment/reference.yaml",
                   "coffee/conf/model/reference.yaml", "coffee/conf/methods/coffee.yaml",
                   "coffee/train.py", "coffee/data/models/apophis.obj",
                   "coffee/weights/coffee-reference.pt",
                   "coffee/weights/coffee-reference.json", "coffee/weights/coffee-fast.pt",
                   "coffee/weights/coffee-fast.json"]:  # fmt: skip
        assert needed in names, f"{needed} is not in {wheel.name}"
    assert len([n for n in names if n.startswith("coffee/conf/experiment/")]) == 6
    assert not [n for n in names if n.startswith("coffee/weights/") and n.endswith(".ckpt")]

    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)  # what pip install does with a pure-Python wheel
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = {"PYTHONPATH": str(site)}
    where = subprocess.run(
        [sys.executable, "-c", "import coffee.config as c; print(c.__file__); print(c.config_dir())"],
        cwd=cwd, env={**os.environ, **env}, capture_output=True, text=True,
    )  # fmt: skip
    assert where.returncode == 0, where.stderr
    assert str(site) in where.stdout.splitlines()[0], "the test imported the checkout, not the wheel"
    assert where.stdout.splitlines()[1] == str(site / "coffee" / "conf")  # the shipped copy
    out = _run(["--cfg", "job", "+experiment=quickstart"], cwd=cwd, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "coffee.lit.CoffeeModule" in out.stdout and "ckpt: reference" in out.stdout


def test_weights_only_start_from_the_shipped_model(tmp_path):
    """``ckpt=reference ckpt_weights_only=true`` (the quickstart) starts from the shipped weights exactly,
    with the weights' architecture and this config's training knobs."""
    import torch
    from hydra import compose, initialize_config_dir

    from coffee.config import config_dir
    from coffee.train import _build_model
    from coffee.weights import default_checkpoint, load_weights

    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=["experiment=quickstart", f"paths.output_dir={tmp_path}", "model.optimizer.lr=3e-5"],
        )
    module = _build_model(cfg)
    shipped = load_weights(default_checkpoint())
    assert module.hparams.optimizer == {
        "_target_": "torch.optim.AdamW", "_partial_": True, "lr": 3e-5, "weight_decay": 0.0,
    }  # fmt: skip
    assert module.hparams.scheduler is None and module.hparams.min_gt_matches == 16
    assert module.hparams.train_at_working_scale  # the shipped model trains on the frames it runs on
    assert module.model.config == shipped.config
    theirs = shipped.state_dict()
    for key, value in module.model.state_dict().items():
        assert torch.equal(value, theirs[key]), key
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=["experiment=quickstart", f"paths.output_dir={tmp_path}", f"ckpt={tmp_path}/no.pt"],
        )
    with pytest.raises(FileNotFoundError, match=r"no\.pt"):
        _build_model(cfg)
    # The other shipped name starts from the other shipped file: the 6-layer LighterGlue matcher.
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=["experiment=quickstart", f"paths.output_dir={tmp_path}", "ckpt=fast"],
        )
    assert _build_model(cfg).model.config == load_weights(default_checkpoint("fast")).config


def test_resuming_from_weights_only_says_how_to_start_from_them(tmp_path):
    """``ckpt=`` without ``ckpt_weights_only`` resumes a run: a file without training state gets a clear
    error at the start (Lightning's own is a KeyError after the model is built)."""
    from omegaconf import OmegaConf

    from coffee.train import resolve_resume
    from coffee.weights import default_checkpoint

    with pytest.raises(ValueError, match="ckpt_weights_only=true"):
        resolve_resume(OmegaConf.create({"ckpt": str(default_checkpoint())}))
    with pytest.raises(ValueError, match="ckpt_weights_only=true"):  # a shipped name, not a missing file
        resolve_resume(OmegaConf.create({"ckpt": "fast"}))
    corrupt = tmp_path / "corrupt.ckpt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        resolve_resume(OmegaConf.create({"ckpt": str(corrupt)}))


@pytest.mark.slow
def test_quickstart_prints_coffee_beside_sift(tmp_path):
    """The quickstart's recipe on a tiny split: fine-tunes the shipped model, then one table of COFFEE,
    the shipped model it started from and SIFT measured by the evaluation on the same validation pairs;
    the fine-tune leaves the detector as it was, so the shipped match refiner still fits."""
    from coffee.data import make_tiny_split

    root = tmp_path / "pairs"  # its own: other tests' experiments regenerate the shared tiny splits
    make_tiny_split(root, "train", num_pairs=4, image_size=128, seed=0)
    make_tiny_split(root, "val", num_pairs=2, image_size=128, seed=1)
    out = _run(
        ["+experiment=quickstart", f"data.root={root}", "data.image_size=128",
         "data.num_pairs.train=4", "data.num_pairs.val=2", "data.generate_if_missing=false",
         "data.batch_size=2", "model.min_gt_matches=1", f"hydra.run.dir={tmp_path / 'run'}"],
        cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    table = out.stdout.split("as `python -m coffee.evaluate` measures them:")[1].splitlines()
    rows = {line.split()[0]: line.split() for line in table[2:] if line.strip()}
    assert {"COFFEE", "start", "SIFT"} <= set(rows), out.stdout[-2000:]
    assert "without match refinement" not in out.stdout
    for name in ("COFFEE", "start", "SIFT"):
        assert 0.0 <= float(rows[name][1]) <= 1.0  # P@100
        assert rows[name][-1].endswith("/2")  # failures out of the 2 validation pairs
