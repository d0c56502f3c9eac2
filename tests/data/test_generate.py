"""Generated splits: ground truth, reproducibility, resume, errors that name files, splits, CLI, loaders."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from coffee.data import AsteroidPairs, DatasetError, generate_split, make_tiny_split, reprojection_agreement
from coffee.data.generate import GenerateOptions, plan_split
from coffee.data.motion import axis_angle_matrix

TINY = {"subdivisions": 3, "spp": 1, "pairs_per_shape": 2, "model_min_faces": 8000, "progress": False}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("asteroids")
    make_tiny_split(r, "train", num_pairs=4, image_size=96, seed=3)
    make_tiny_split(r, "benchmark", num_pairs=3, image_size=96, seed=3)
    return r


def _agreement(s, T=None):
    return reprojection_agreement(
        s["depth0"][0].numpy(),
        s["depth1"][0].numpy(),
        s["K0"].double().numpy(),
        s["K1"].double().numpy(),
        (s["T_0to1"] if T is None else T).double().numpy(),
    )


@pytest.mark.parametrize("split", ["train", "benchmark"])
def test_ground_truth_reprojects(root, split):
    ds = AsteroidPairs(root, split)
    for i in range(len(ds)):
        s = ds[i]
        r = _agreement(s)
        assert r["landed"] > 500, r
        # Lifted with depth 0, moved by T_0to1, projected into view 1: agrees with depth 1 wherever the
        # point is visible in both (and even counting self-occluded points as failures).
        assert r["agreement"] >= 0.99 and r["agreement_all"] >= 0.95, (split, i, r)
        # The same check fails for a pose off by 2 degrees: it can tell right from wrong.
        T = s["T_0to1"].clone().double()
        T[:3, :3] = torch.from_numpy(axis_angle_matrix([0.0, 1.0, 0.0], np.radians(2.0))) @ T[:3, :3]
        assert _agreement(s, T)["agreement_all"] < 0.9


def test_sample_dict_contract(root):
    s = AsteroidPairs(root, "train")[0]
    for key in ("image0", "image1", "depth0", "depth1"):
        assert s[key].shape == (1, 96, 96) and s[key].dtype == torch.float32
    assert float(s["image0"].min()) >= 0.0 and float(s["image0"].max()) <= 1.0
    assert float(s["image0"].max()) > 0.3  # lit surface is there
    assert (s["depth0"] == 0).any() and (s["depth0"] > 0).any()
    assert s["K0"].shape == (3, 3) and s["T_0to1"].shape == (4, 4) and s["sun0"].shape == (3,)
    assert torch.allclose(s["sun0"].norm(), torch.tensor(1.0), atol=1e-5)
    R = s["T_0to1"][:3, :3].double()
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-5)
    batch = torch.utils.data.default_collate([s, AsteroidPairs(root, "train")[1]])
    assert batch["image0"].shape == (2, 1, 96, 96)


def test_a_split_from_elsewhere_needs_only_the_documented_files(root, tmp_path):
    """docs/training.md's layout for renders from another engine: a manifest naming the files and the
    frame size, frames not square, one float and one 16-bit frame; nothing of the generator's own."""
    import json

    src = AsteroidPairs(root, "train")[0]
    crop = slice(10, 90)  # 96 x 80 frames: the principal point moves with the crop
    K = src["K0"].numpy().astype(np.float64)
    K[0, 2] -= crop.start
    arrays = {
        "image0": src["image0"][0, :, crop].numpy(),  # float in [0, 1]
        "image1": np.round(src["image1"][0, :, crop].numpy() * 65535).astype(np.uint16),
        "depth0": src["depth0"][0, :, crop].numpy(), "depth1": src["depth1"][0, :, crop].numpy(),
        "K0": K, "K1": K, "T_0to1": src["T_0to1"].numpy(), "sun0": src["sun0"].numpy(),
        "sun1": src["sun1"].numpy(),
    }  # fmt: skip
    (tmp_path / "test").mkdir()
    np.savez(tmp_path / "test" / "pair_000000.npz", **arrays)
    manifest = {"split": "test", "image_size": [96, 80], "pairs": [{"file": "pair_000000.npz"}]}
    (tmp_path / "test" / "manifest.json").write_text(json.dumps(manifest))
    s = AsteroidPairs(tmp_path, "test")[0]
    assert s["image0"].shape == s["depth1"].shape == (1, 96, 80) and s["shape"] == -1
    torch.testing.assert_close(s["image0"], src["image0"][..., crop])
    torch.testing.assert_close(s["image1"], src["image1"][..., crop], atol=1 / 65535, rtol=0)
    assert float(s["K0"][0, 2]) == pytest.approx(float(src["K0"][0, 2]) - crop.start)


def test_in_memory_pairs_are_read_once(root, monkeypatch):
    """``in_memory=True``: the second read of a pair touches no file and gives the same tensors."""
    import coffee.data.dataset as dataset

    ds = AsteroidPairs(root, "train", in_memory=True)
    first = ds[1]
    first["image0"] = None  # a caller's edit of its dict must not reach the cache

    def no_read(path):
        raise AssertionError(f"read {path} again")

    monkeypatch.setattr(dataset, "read_sample", no_read)
    again = ds[1]
    fresh = AsteroidPairs(root, "train")
    monkeypatch.undo()
    want = fresh[1]
    assert again.keys() == want.keys()
    for key, value in want.items():
        assert torch.equal(again[key], value) if isinstance(value, torch.Tensor) else again[key] == value
    with pytest.raises(AssertionError, match="read"):
        monkeypatch.setattr(dataset, "read_sample", no_read)
        ds[2]  # never read before: goes to the file


def test_benchmark_frames_tumble_more_than_ten_degrees(root):
    m = json.loads((root / "benchmark" / "manifest.json").read_text())
    assert all(p["angle_deg"] > 10.0 for p in m["pairs"])
    assert [p["frames"] for p in m["pairs"]] == [[0, 1], [1, 2], [2, 3]]
    assert m["tumbling"]["inertia"][0] < m["tumbling"]["inertia"][1] < m["tumbling"]["inertia"][2]


def test_same_seed_same_bytes(root, tmp_path):
    again = make_tiny_split(tmp_path, "train", num_pairs=4, image_size=96, seed=3)
    for name in ("pair_000000.npz", "pair_000003.npz", "manifest.json"):
        assert (again / name).read_bytes() == (root / "train" / name).read_bytes(), name
    other = make_tiny_split(tmp_path / "b", "train", num_pairs=2, image_size=96, seed=4)
    assert (other / "pair_000000.npz").read_bytes() != (again / "pair_000000.npz").read_bytes()


def test_resume_renders_only_missing_or_corrupt(tmp_path):
    out = generate_split(tmp_path, "val", 4, 64, seed=1, **TINY)
    stamp = {p.name: p.stat().st_mtime_ns for p in out.glob("pair_*.npz")}
    (out / "pair_000001.npz").unlink()
    (out / "pair_000002.npz").write_bytes((out / "pair_000002.npz").read_bytes()[:300])  # truncated
    generate_split(tmp_path, "val", 4, 64, seed=1, **TINY)
    assert generate_split.last_stats["pairs"] == 2 and generate_split.last_stats["skipped"] == 2
    for name in ("pair_000000.npz", "pair_000003.npz"):
        assert (out / name).stat().st_mtime_ns == stamp[name]  # untouched
    assert (
        len(AsteroidPairs(tmp_path, "val")) == 4
        and AsteroidPairs(tmp_path, "val")[2]["image0"].shape[-1] == 64
    )
    generate_split(tmp_path, "val", 4, 64, seed=1, **TINY)
    assert generate_split.last_stats["pairs"] == 0
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries


def test_errors_name_the_file(root, tmp_path):
    import shutil

    shutil.copytree(root / "train", tmp_path / "train")
    bad = tmp_path / "train" / "pair_000001.npz"
    bad.write_bytes(b"not a zip archive")
    ds = AsteroidPairs(tmp_path, "train")
    ds[0]
    with pytest.raises(DatasetError, match=r"pair_000001\.npz"):
        ds[1]
    (tmp_path / "train" / "pair_000002.npz").unlink()
    with pytest.raises(DatasetError, match=r"missing dataset file.*pair_000002\.npz"):
        ds[2]
    with pytest.raises(DatasetError, match=r"manifest\.json"):
        AsteroidPairs(tmp_path, "test")
    from coffee.data.io import read_sample, write_sample

    arrays = read_sample(tmp_path / "train" / "pair_000003.npz")
    write_sample(
        tmp_path / "train" / "pair_000003.npz", {**arrays, "image1": arrays["image1"].astype(np.int32)}
    )
    with pytest.raises(DatasetError, match=r"pair_000003\.npz: image1 has dtype int32"):
        ds[3]
    assert issubclass(DatasetError, ValueError)


def test_16_bit_storage(tmp_path):
    out = generate_split(tmp_path, "test", 2, 48, seed=2, bit_depth=16, **TINY)
    raw = np.load(out / "pair_000000.npz")["image0"]
    assert raw.dtype == np.uint16 and raw.max() > 255  # the 16-bit range is used, not 8-bit values widened
    s = AsteroidPairs(tmp_path, "test")[0]
    assert s["image0"].dtype == torch.float32 and 0.3 < float(s["image0"].max()) <= 1.0
    assert torch.equal(s["image0"][0], torch.from_numpy(raw.astype(np.float32) / 65535.0))
    # Same plan and noise draws as 8 bit: the two differ by quantisation only.
    generate_split(tmp_path / "b8", "test", 2, 48, seed=2, **TINY)
    s8 = AsteroidPairs(tmp_path / "b8", "test")[0]
    assert float((s["image0"] - s8["image0"]).abs().max()) <= 0.5 / 255 + 0.5 / 65535 + 1e-6
    assert json.loads((out / "manifest.json").read_text())["options"]["bit_depth"] == 16
    with pytest.raises(ValueError, match="bit_depth"):
        generate_split(tmp_path, "test", 2, 48, bit_depth=10, **TINY)


def test_no_shape_in_two_splits():
    o = GenerateOptions(pairs_per_shape=1)
    seeds = {
        split: {s["seed"] for s in plan_split(split, 30, 64, 0, o)["shapes"]}
        for split in ("train", "val", "test")
    }
    assert not (seeds["train"] & seeds["val"]) and not (seeds["train"] & seeds["test"])
    assert not (seeds["val"] & seeds["test"])
    assert len(seeds["train"]) == 30
    # The plan is a pure function of its arguments, and a bigger split extends a smaller one.
    a, b = plan_split("train", 4, 64, 0, o), plan_split("train", 8, 64, 0, o)
    assert a["frames"] == b["frames"][:8] and a["shapes"] == b["shapes"][:4]


def test_bad_arguments():
    with pytest.raises(TypeError, match="unknown generate options"):
        generate_split("/tmp/never", "train", 1, 64, colour="red")
    with pytest.raises(ValueError, match="unknown split"):
        plan_split("holdout", 1, 64, 0, GenerateOptions())
    with pytest.raises(ValueError, match="shard"):
        generate_split("/tmp/never", "train", 1, 64, shard=2, num_shards=2)


def test_shards_partition_the_split(tmp_path):
    generate_split(tmp_path, "test", 4, 48, seed=2, shard=1, num_shards=2, **TINY)
    names = sorted(p.name for p in (tmp_path / "test").glob("pair_*.npz"))
    assert names == ["pair_000002.npz", "pair_000003.npz"]  # the second shape's pairs
    generate_split(tmp_path, "test", 4, 48, seed=2, shard=0, num_shards=2, **TINY)
    assert len(AsteroidPairs(tmp_path, "test")) == 4 and AsteroidPairs(tmp_path, "test")[0]["index"] == 0


@pytest.mark.slow
def test_cli_and_workers(tmp_path):
    env = dict(os.environ, COFFEE_MITSUBA_VARIANT="scalar_rgb")
    cmd = [
        sys.executable, "-m", "coffee.data.generate", f"root={tmp_path}", "split=train", "num_pairs=4",
        "image_size=48", "seed=5", "workers=2", "options.subdivisions=3", "options.spp=1",
        "options.pairs_per_shape=2",
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "renders/s" in out.stdout
    same = generate_split(tmp_path / "serial", "train", 4, 48, seed=5, variant="scalar_rgb", **TINY)
    for i in range(4):
        name = f"pair_{i:06d}.npz"
        assert (same / name).read_bytes() == (tmp_path / "train" / name).read_bytes()


def test_datamodule_generates_missing_splits(tmp_path):
    from coffee.lit.datamodule import AsteroidDataModule

    dm = AsteroidDataModule(
        tmp_path, image_size=48, batch_size=2, num_pairs={"train": 2, "val": 2}, generate_options=TINY
    )
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["image0"].shape == (2, 1, 48, 48) and batch["T_0to1"].shape == (2, 4, 4)
    assert len(dm.val_dataloader().dataset) == 2
    with pytest.raises(DatasetError, match="generate"):
        AsteroidDataModule(
            tmp_path / "none", num_pairs={"train": 2}, generate_if_missing=False
        ).prepare_data()
