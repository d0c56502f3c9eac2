"""``python -m coffee.pose``: frames in every stored form, the shipped model through the CLI, bad inputs."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import tifffile

from coffee import pose as cli
from coffee.data import AsteroidPairs, make_tiny_split
from coffee.pipeline import PoseEstimate

TINY = {"subdivisions": 3, "spp": 1, "pairs_per_shape": 2, "progress": False}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """One generated 16-bit test pair at 96 px, and its frames written as files in several forms."""
    root = tmp_path_factory.mktemp("pose_cli")
    make_tiny_split(root, "test", num_pairs=1, image_size=96, seed=7, bit_depth=16, **TINY)
    raw = np.load(root / "test" / "pair_000000.npz")
    sample = AsteroidPairs(root, "test")[0]
    out = {"root": root, "sample": sample, "files": {}}
    for k in (0, 1):
        a16 = raw[f"image{k}"]
        a8 = np.round(a16 / 257.0).astype(np.uint8)
        forms = {
            "png16": (a16, "png"),
            "png8": (a8, "png"),
            "tif16": (a16, "tif"),
            "tif8": (a8, "tif"),
            "png16rgb": (np.dstack([a16] * 3), "png"),
            "tif8rgb": (np.dstack([a8] * 3), "tif"),
            "png8rgba": (np.dstack([a8] * 3 + [np.full_like(a8, 255)]), "png"),
        }
        for name, (a, ext) in forms.items():
            path = root / f"{name}_{k}.{ext}"
            if ext == "png":  # OpenCV writes BGR(A) order; grey frames are the same in any order
                cv2.imwrite(str(path), a[..., [2, 1, 0, *range(3, a.shape[2])]] if a.ndim == 3 else a)
            else:
                tifffile.imwrite(path, a)
            out["files"][name, k] = path
    return out


def _k_args(sample) -> list[str]:
    K = sample["K0"].double().numpy()
    return ["--K", *(f"{v:.9g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))]


def _sun_args(sample, key: str = "sun0", flag: str = "--sun") -> list[str]:
    return [flag, *(f"{v:.9g}" for v in sample[key].double().numpy())]


def _run(argv: list[str]) -> int:
    try:
        return cli.main(argv)
    except SystemExit as e:  # argparse's own errors
        return int(e.code)


@pytest.mark.parametrize("form", ["png16", "png8", "tif16", "tif8", "png16rgb", "tif8rgb", "png8rgba"])
def test_read_frame_forms(pair, form):
    img = cli.read_frame(pair["files"][form, 0])
    ref = pair["sample"]["image0"][0].numpy()
    assert img.dtype == np.float32 and img.shape == ref.shape
    assert img.min() >= 0.0 and img.max() <= 1.0
    # 16-bit forms are the dataset's frame exactly (RGB through luma weights summing to 1); 8-bit ones
    # lose only the 8-bit rounding.
    tol = 1e-6 if "16" in form else 0.5 / 255 + 1e-6
    assert np.abs(img - ref).max() <= tol


def test_read_frame_colour_and_white(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint16)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 1000, 2001, 30003  # not representable in 8 bits
    cv2.imwrite(str(tmp_path / "c.png"), rgb[..., ::-1])
    expected = (0.2126 * 1000 + 0.7152 * 2001 + 0.0722 * 30003) / 65535
    assert np.allclose(cli.read_frame(tmp_path / "c.png"), expected, atol=1e-6)  # 16 bits kept
    twelve = np.array([[0, 2048, 4095, 4095]], np.uint16)
    tifffile.imwrite(tmp_path / "12bit.tif", twelve)
    assert np.allclose(cli.read_frame(tmp_path / "12bit.tif", white=4095), twelve / 4095.0)
    tifffile.imwrite(tmp_path / "f.tif", np.array([[0.0, 0.5]], np.float32))
    assert np.allclose(cli.read_frame(tmp_path / "f.tif"), [[0.0, 0.5]])


def test_read_frame_decodes_srgb_per_channel(tmp_path):
    from coffee.data.photometric import srgb_to_linear

    grey = np.array([[0, 10, 118, 255]], np.uint8)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    assert np.allclose(cli.read_frame(tmp_path / "g.png", srgb=True), srgb_to_linear(grey / 255.0), atol=1e-7)
    assert cli.read_frame(tmp_path / "g.png", srgb=True)[0, 2] == pytest.approx(0.18, abs=0.002)  # mid grey
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, 50, 0
    cv2.imwrite(str(tmp_path / "c.png"), rgb[..., ::-1])
    lin = srgb_to_linear(np.array([200, 50, 0]) / 255.0)
    expected = 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]  # decoded, then the luminance
    assert np.allclose(cli.read_frame(tmp_path / "c.png", srgb=True), expected, atol=1e-6)


def test_read_frame_errors(tmp_path):
    with pytest.raises(cli.InputError, match=r"no such file: .*gone\.png"):
        cli.read_frame(tmp_path / "gone.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(cli.InputError, match=r"cannot read .*junk\.png"):
        cli.read_frame(tmp_path / "junk.png")
    (tmp_path / "junk.tif").write_bytes(b"II*\x00 truncated")
    with pytest.raises(cli.InputError, match=r"cannot read .*junk\.tif"):
        cli.read_frame(tmp_path / "junk.tif")
    tifffile.imwrite(tmp_path / "hdr.tif", np.array([[0.0, 7.5]], np.float32))
    with pytest.raises(cli.InputError, match=r"hdr\.tif.*--white"):
        cli.read_frame(tmp_path / "hdr.tif")


def test_intrinsics_and_sun_checks():
    assert np.allclose(cli.check_intrinsics([100, 110, 5, 6]), [[100, 0, 5], [0, 110, 6], [0, 0, 1]])
    for bad in ([0, 1, 2, 3], [1, -1, 2, 3], [np.nan, 1, 2, 3], [1, 1, np.inf, 3]):
        with pytest.raises(cli.InputError, match="--K"):
            cli.check_intrinsics(bad)
    assert np.allclose(cli.check_sun([0, 0, -2]), [0, 0, -1])
    for bad in ([0, 0, 0], [np.nan, 0, 1], [0, 1]):
        with pytest.raises(cli.InputError, match="--sun"):
            cli.check_sun(bad)


def test_shipped_model_through_the_cli(pair, tmp_path, capsys):
    """What the CLI prints and writes is what ``Coffee.relative_pose`` gives on the dataset's arrays."""
    from coffee import Coffee

    s = pair["sample"]
    f = pair["files"]
    argv = [str(f["png16", 0]), str(f["png16rgb", 1]), *_k_args(s), *_sun_args(s),
            *_sun_args(s, "sun1", "--sun1"), "--json", str(tmp_path / "r.json"),
            "--plot", str(tmp_path / "m.png")]  # fmt: skip
    code = _run(argv)
    out = capsys.readouterr().out
    result = json.loads((tmp_path / "r.json").read_text())
    assert code == (0 if result["ok"] else 1)
    for key in ("ok", "reason", "R", "t", "num_matches", "num_inliers", "timings"):
        assert key in result, key
    assert np.asarray(result["R"]).shape == (3, 3) and len(result["t"]) == 3
    assert {"extract0", "extract1", "total"} <= set(result["timings"])
    assert ("no pose:" in out) != result["ok"] and "timings [ms]" in out and "matches:" in out
    assert (tmp_path / "m.png").stat().st_size > 1000
    direct = Coffee.from_pretrained().relative_pose(
        s["image0"][0].numpy(), s["image1"][0].numpy(), s["K0"].numpy(), s["sun0"].numpy(), s["sun1"].numpy()
    )
    assert result["num_matches"] == len(direct.matches) and result["ok"] == direct.ok
    assert np.allclose(result["R"], direct.R, atol=1e-6)
    if direct.ok:  # the pose's uncertainty as the library gives it, null only without a pose
        np.testing.assert_allclose(result["rotation_covariance"], direct.rotation_covariance, rtol=1e-6)
        assert result["rotation_std_deg"] > 0 and np.asarray(result["translation_covariance"]).shape == (3, 3)
    else:
        assert result["rotation_covariance"] is None and result["rotation_std_deg"] is None


def _stub_estimate(n: int = 12) -> PoseEstimate:
    """A found pose: 10 degrees about z, 8 of 12 matches inliers."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    return PoseEstimate(
        R=Rotation.from_rotvec([0.0, 0.0, 10.0], degrees=True).as_matrix(),
        t=np.array([0.6, 0.0, 0.8]),
        ok=True,
        reason="",
        keypoints0=rng.uniform(0, 96, (n, 2)),
        keypoints1=rng.uniform(0, 96, (n, 2)),
        matches=np.stack([np.arange(n), np.arange(n)], 1),
        match_scores=np.ones(n),
        inliers=np.arange(n) < 8,
        timings={"extract0": 0.01, "extract1": 0.01, "match": 0.02, "pose": 0.005, "total": 0.045},
    )


class _StubModel:
    def relative_pose(self, image0, image1, K, sun0, sun1):
        assert image0.dtype == np.float32 and K.shape == (3, 3) and abs(np.linalg.norm(sun1) - 1) < 1e-9
        return _stub_estimate()

    def track(self, frames, K, suns):
        images = list(frames)
        assert len(images) == len(suns) and all(im.shape == images[0].shape for im in images)
        return [_stub_estimate() for _ in images[1:]]


def test_found_pose_is_printed_and_written(pair, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cli, "_load_model", lambda checkpoint: _StubModel())
    s, f = pair["sample"], pair["files"]
    argv = [str(f["tif8", 0]), str(f["tif16", 1]), *_k_args(s), *_sun_args(s),
            "--json", str(tmp_path / "r.json"), "--plot", str(tmp_path / "m.png")]  # fmt: skip
    assert _run(argv) == 0
    out = capsys.readouterr().out
    assert "axis-angle: 10.000 deg about [+0.0000, +0.0000, +1.0000]" in out
    assert "matches: 12, inliers: 8" in out and "translation t (unit): [+0.600000" in out
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["ok"] and r["num_matches"] == 12 and r["num_inliers"] == 8
    assert r["rotation_angle_deg"] == pytest.approx(10.0) and r["t"] == pytest.approx([0.6, 0.0, 0.8])
    assert (tmp_path / "m.png").is_file()


def test_sequence_with_a_sun_csv(pair, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "_load_model", lambda checkpoint: _StubModel())
    s, f = pair["sample"], pair["files"]
    seq = tmp_path / "seq"
    seq.mkdir()
    for name, src in (("f_2.png", f["png16", 1]), ("f_10.tif", f["tif8", 0]), ("f_1.png", f["png8", 0])):
        (seq / name).write_bytes(src.read_bytes())
    (seq / "notes.txt").write_text("not a frame")
    assert [p.name for p in cli.list_frames(seq)] == ["f_1.png", "f_2.png", "f_10.tif"]  # numbers as numbers
    sun = ",".join(f"{v:.6f}" for v in s["sun0"].numpy())
    rows = ["# a comment", "name,x,y,z", f"f_10.tif,{sun}", f"f_1.png,{sun}", "f_2.png,0,0,-1"]
    (tmp_path / "suns.csv").write_text("\n".join(rows) + "\n")
    argv = ["--sequence", str(seq), *_k_args(s), "--suns", str(tmp_path / "suns.csv"),
            "--csv", str(tmp_path / "poses.csv")]  # fmt: skip
    assert _run(argv) == 0
    rows = list(csv.DictReader((tmp_path / "poses.csv").open()))
    assert [(r["i"], r["j"], r["frame0"], r["frame1"]) for r in rows] == [
        ("0", "1", "f_1.png", "f_2.png"),
        ("1", "2", "f_2.png", "f_10.tif"),
    ]
    assert rows[0]["ok"] == "1" and float(rows[0]["angle_deg"]) == pytest.approx(10.0)
    assert float(rows[0]["rotvec_z_deg"]) == pytest.approx(10.0) and rows[0]["num_inliers"] == "8"
    assert "2/2 pairs with a pose" in capsys.readouterr().out
    # Rows without names follow the sorted frames; to stdout without --csv.
    (tmp_path / "plain.csv").write_text("0,0,1\n0,0,1\n0,1,0\n")
    argv = ["--sequence", str(seq / "f_*"), *_k_args(s), "--suns", str(tmp_path / "plain.csv")]
    assert _run(argv) == 0
    assert capsys.readouterr().out.splitlines()[0].startswith("i,j,frame0,frame1,ok,reason,r00")


def test_sequence_with_the_shipped_model(pair, tmp_path, capsys):
    from coffee import Coffee

    s, f = pair["sample"], pair["files"]
    seq = tmp_path / "seq"
    seq.mkdir()
    for i, src in enumerate((f["png16", 0], f["png16", 1], f["tif16", 0])):
        (seq / f"frame_{i:03d}{src.suffix}").write_bytes(src.read_bytes())
    assert _run(["--sequence", str(seq), *_k_args(s), *_sun_args(s), "--csv", str(tmp_path / "p.csv")]) == 0
    rows = list(csv.DictReader((tmp_path / "p.csv").open()))
    img0, img1 = s["image0"][0].numpy(), s["image1"][0].numpy()
    direct = Coffee.from_pretrained().track([img0, img1, img0], s["K0"].numpy(), [s["sun0"].numpy()] * 3)
    assert len(rows) == 2
    for row, est in zip(rows, direct):
        assert row["ok"] == str(int(est.ok)) and int(row["num_matches"]) == len(est.matches)
        assert row["reason"] == est.reason


def _bad_cases(f, s, tmp_path) -> dict[str, list[str]]:
    good = [str(f["png16", 0]), str(f["png16", 1])]
    (tmp_path / "junk.png").write_bytes(b"junk")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((40, 50), np.uint8))
    (tmp_path / "one").mkdir(exist_ok=True)
    (tmp_path / "one" / "a.png").write_bytes(f["png8", 0].read_bytes())
    (tmp_path / "two.csv").write_text("0,0,1\n")
    k, sun = _k_args(s), _sun_args(s)
    return {
        "missing file": [str(tmp_path / "gone.png"), good[1], *k, *sun],
        "unreadable file": [str(tmp_path / "junk.png"), good[1], *k, *sun],
        "zero focal": [*good, "--K", "0", "100", "47.5", "47.5", *sun],
        "negative focal": [*good, "--K", "100", "-100", "47.5", "47.5", *sun],
        "nan in K": [*good, "--K", "100", "100", "nan", "47.5", *sun],
        "inf focal": [*good, "--K", "inf", "100", "47.5", "47.5", *sun],
        "K not a number": [*good, "--K", "100", "abc", "47.5", "47.5", *sun],
        "three K numbers": [*good, "--K", "100", "100", "47.5", *sun],
        "zero sun": [*good, *k, "--sun", "0", "0", "0"],
        "nan sun": [*good, *k, "--sun", "nan", "0", "1"],
        "zero sun1": [*good, *k, *sun, "--sun1", "0", "0", "0"],
        "no sun": [*good, *k],
        "one frame": [good[0], *k, *sun],
        "sizes differ": [good[0], str(small), *k, *sun],
        "missing checkpoint": [*good, *k, *sun, "--checkpoint", str(tmp_path / "none.ckpt")],
        "bad white": [*good, *k, *sun, "--white", "0"],
        "sequence of one frame": ["--sequence", str(tmp_path / "one"), *k, *sun],
        "sequence without sun": ["--sequence", str(tmp_path / "one"), *k],
        "suns csv count": ["--sequence", str(tmp_path / "seq*"), *k, "--suns", str(tmp_path / "two.csv")],
    }


def test_bad_inputs_exit_with_one_line(pair, tmp_path, capsys):
    s, f = pair["sample"], pair["files"]
    (tmp_path / "seq_a.png").write_bytes(f["png8", 0].read_bytes())
    (tmp_path / "seq_b.png").write_bytes(f["png8", 1].read_bytes())
    for case, argv in _bad_cases(f, s, tmp_path).items():
        code = _run(argv)
        err = capsys.readouterr().err
        assert code == 2, (case, code, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("python -m coffee.pose: error:"), (case, err)


def test_subprocess(pair, tmp_path):
    """As a user runs it: a pose (or a reason) and exit 0/1; a bad input exits 2 without a traceback."""
    s, f = pair["sample"], pair["files"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "coffee.pose", str(f["tif16", 0]), str(f["png8rgba", 1]), *_k_args(s),
           *_sun_args(s), "--json", str(tmp_path / "r.json")]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode in (0, 1), run.stderr[-2000:]
    result = json.loads((tmp_path / "r.json").read_text())
    assert run.returncode == (0 if result["ok"] else 1)
    assert "Traceback" not in run.stderr and "timings [ms]" in run.stdout
    bad = [sys.executable, "-m", "coffee.pose", str(tmp_path / "gone.png"), str(f["png8", 1]), *_k_args(s),
           "--sun", "0", "0", "0"]  # fmt: skip
    run = subprocess.run(bad, capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1, run.stderr
