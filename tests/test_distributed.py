"""The distributed paths run for real on CPU: shards from two processes through Hydra's joblib launcher, and
Lightning DDP (gloo) over two processes. The commands are those of docs/data.md and docs/training.md."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lightning.pytorch.callbacks import Callback

REPO = Path(__file__).resolve().parents[1]
# The cheapest split that still renders real shapes: the make_tiny_split settings at 64 px.
TINY = {"subdivisions": 4, "spp": 2, "pairs_per_shape": 2, "progress": False}


def _python_m(module: str, args: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),  # for RankProbe
        "PYTHONWARNINGS": "ignore",
        "OMP_NUM_THREADS": "1",  # two processes on two cores: one thread each
        "COFFEE_MITSUBA_VARIANT": "scalar_rgb",  # the in-process reference renders with the same variant
    }
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
def test_joblib_shards_equal_a_single_process_run(tmp_path):
    """Two shards written by two joblib processes are the single-process split, byte for byte."""
    from coffee.data import generate_split

    sharded = tmp_path / "sharded"
    out = _python_m(
        "coffee.data.generate",
        ["-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", f"root={sharded}", "split=train",
         "num_pairs=4", "image_size=64", "num_shards=2", "shard=range(0,2)",
         *(f"options.{k}={v}" for k, v in TINY.items())],
        cwd=tmp_path,
    )  # fmt: skip
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-3000:]
    assert "Joblib.Parallel(n_jobs=2," in log and "prefer=processes" in log, log[-3000:]
    assert log.count("train: 2 pairs written") == 2, log[-3000:]  # each shard rendered its own half
    jobs = sorted(p.name for p in (sharded / "logs" / "multirun").glob("train_shard*"))
    assert jobs == ["train_shard0", "train_shard1"]  # one Hydra job per shard

    single = generate_split(tmp_path / "single", "train", 4, 64, variant="scalar_rgb", **TINY)
    names = sorted(p.name for p in single.iterdir())
    assert names == ["manifest.json", *(f"pair_{i:06d}.npz" for i in range(4))]
    assert sorted(p.name for p in (sharded / "train").iterdir()) == names
    for name in names:
        assert (sharded / "train" / name).read_bytes() == (single / name).read_bytes(), name


class RankProbe(Callback):
    """Saves ``rank{N}.pt`` in ``out_dir``: the pair indices rank N trained on and its final parameters.

    Instantiated in every DDP process from ``+callbacks.probe._target_=tests.test_distributed.RankProbe``.
    """

    def __init__(self, out_dir: str) -> None:
        self.out_dir = Path(out_dir)
        self.seen: list[int] = []
        self.sizes: list[list[int]] = []  # each batch's frame widths
        self.initial: dict[str, torch.Tensor] = {}

    def on_train_start(self, trainer, pl_module) -> None:
        self.initial = {n: p.detach().clone() for n, p in pl_module.named_parameters()}

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx: int) -> None:
        self.seen.extend(int(i) for i in batch["index"])
        self.sizes.append([int(batch["image0"].shape[-1])] * len(batch["index"]))

    def on_train_end(self, trainer, pl_module) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        final = {n: p.detach().clone() for n, p in pl_module.named_parameters()}
        torch.save(
            {"world_size": trainer.world_size, "steps": trainer.global_step, "seen": self.seen,
             "sizes": self.sizes, "initial": self.initial, "final": final},
            self.out_dir / f"rank{trainer.global_rank}.pt",
        )  # fmt: skip


def _ddp_smoke_run(tmp_path: Path, data: Path, overrides: list[str]) -> tuple[list[dict], str]:
    """``+experiment=smoke`` on two gloo DDP processes over ``data``, every rank probed (RankProbe):
    the ranks' records and the run's log."""
    probe = tmp_path / "probe"
    out = _python_m(
        "coffee.train",
        ["+experiment=smoke", "trainer=ddp", "trainer.devices=2", "trainer.accelerator=cpu",
         f"data.root={data}", "data.image_size=64", "trainer.limit_val_batches=0",
         "trainer.num_sanity_val_steps=0", "callbacks=none",
         "+callbacks.probe._target_=tests.test_distributed.RankProbe", f"+callbacks.probe.out_dir={probe}",
         f"hydra.run.dir={tmp_path / 'run'}", *overrides],
        cwd=tmp_path,
    )  # fmt: skip
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-4000:]
    return [torch.load(probe / f"rank{r}.pt", weights_only=True) for r in (0, 1)], log


@pytest.mark.slow
def test_ddp_two_cpu_processes_split_the_data_and_agree_on_the_weights(tmp_path):
    """``trainer=ddp trainer.devices=2`` on CPU (gloo): 2 steps per rank on disjoint halves of the split,
    identical parameters at the end (gradients are averaged), and training moved them."""
    from coffee.data import make_tiny_split

    data = tmp_path / "data"
    make_tiny_split(data, "train", num_pairs=4, image_size=64, seed=0)
    make_tiny_split(data, "val", num_pairs=2, image_size=64, seed=1)
    ranks, log = _ddp_smoke_run(tmp_path, data, ["data.batch_size=1"])
    assert "distributed_backend=gloo" in log and "Starting with 2 processes" in log, log[-4000:]
    assert [r["world_size"] for r in ranks] == [2, 2] and [r["steps"] for r in ranks] == [2, 2]
    seen0, seen1 = (set(r["seen"]) for r in ranks)
    assert len(ranks[0]["seen"]) == len(ranks[1]["seen"]) == 2
    assert not seen0 & seen1 and seen0 | seen1 == {0, 1, 2, 3}, (seen0, seen1)

    final0, final1 = ranks[0]["final"], ranks[1]["final"]
    assert final0.keys() == final1.keys() and final0
    differ = [n for n in final0 if not torch.equal(final0[n], final1[n])]
    assert not differ, f"parameters differ between the ranks: {differ[:5]}"
    moved = [n for n in final0 if not torch.equal(final0[n], ranks[0]["initial"][n])]
    assert moved, "no parameter changed: no optimiser step ran"


@pytest.mark.slow
def test_ddp_with_two_frame_sizes_keeps_the_ranks_in_step(tmp_path):
    """An extra training set of another frame size (``data.extra_train``) under DDP: Lightning rebuilds the
    FrameSizeBatchSampler around each rank's DistributedSampler; both ranks take the same number of steps
    (else DDP hangs at the epoch's end), every batch holds one frame size, and the ranks cover every pair."""
    from coffee.data import make_tiny_split

    data, wide = tmp_path / "data", tmp_path / "wide"
    make_tiny_split(data, "train", num_pairs=4, image_size=64, seed=0)
    make_tiny_split(data, "val", num_pairs=2, image_size=64, seed=1)
    make_tiny_split(wide, "train", num_pairs=2, image_size=48, seed=2, fov_deg=30.0, bit_depth=16)
    ranks, _ = _ddp_smoke_run(
        tmp_path, data, ["data.batch_size=2", f"data.extra_train=[{wide}]", "trainer.max_steps=-1"]
    )
    # 3 pairs a rank in batches of 2 and two sizes: ceil(3 / 2) + 1 = 3 batches each
    assert [r["steps"] for r in ranks] == [3, 3], [r["steps"] for r in ranks]
    for r in ranks:
        assert all(len(set(b)) == 1 for b in r["sizes"]), r["sizes"]
    assert set(ranks[0]["seen"]) | set(ranks[1]["seen"]) == set(range(6))
    final0, final1 = ranks[0]["final"], ranks[1]["final"]
    assert all(torch.equal(final0[n], final1[n]) for n in final0)


def test_ddp_trainer_keeps_batch_norms_per_process():
    """``sync_batchnorm`` stays off in trainer/ddp.yaml: Lightning would swap the descriptor's
    SparseBatchNorm (an nn.BatchNorm1d subclass) for torch's dense SyncBatchNorm, which fails on the
    SparseTensor it is given."""
    from omegaconf import OmegaConf

    from coffee.sparse import SparseBatchNorm, SparseTensor

    assert OmegaConf.load(REPO / "conf" / "trainer" / "ddp.yaml").sync_batchnorm is False
    synced = torch.nn.SyncBatchNorm.convert_sync_batchnorm(torch.nn.Sequential(SparseBatchNorm(4)))
    assert isinstance(synced[0], torch.nn.SyncBatchNorm)
    x = SparseTensor(torch.tensor([[0, 0, 0], [0, 1, 1], [0, 2, 2]]), torch.randn(3, 4), (4, 4))
    with pytest.raises(AttributeError):
        synced(x)
