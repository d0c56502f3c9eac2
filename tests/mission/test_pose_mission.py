"""Mission frames through ``Coffee.relative_pose`` and ``python -m coffee.pose``: FITS and PDS4 frames give
the PNG's pose, ``--dist`` / ``dist0=`` undistort the frames before the detector, ``--spice`` gives the sun
and the truth, gain and exposure differences between the frames change nothing."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
import torch

from coffee import Coffee
from coffee import pose as cli
from coffee.data import AsteroidPairs, make_tiny_split
from coffee.geometry.distortion import distort_points
from coffee.mission import SyntheticMission, write_kernels
from tests.mission.frames import write_fits, write_pds4

TINY = {"subdivisions": 3, "spp": 1, "pairs_per_shape": 2, "progress": False}
DIST = [-0.15, 0.03, 0.001, -0.001]
UTC = ["2030-03-01T12:00:00.000", "2030-03-01T12:00:30.000"]


@pytest.fixture(scope="module")
def model() -> Coffee:
    return Coffee.from_pretrained()


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """One 16-bit test pair at 128 px as PNG, FITS (int16 + BZERO, float32) and PDS4 files, and kernels of
    its geometry."""
    root = tmp_path_factory.mktemp("mission_pose")
    make_tiny_split(root, "test", num_pairs=1, image_size=128, seed=3, bit_depth=16, **TINY)
    raw = np.load(root / "test" / "pair_000000.npz")
    manifest = json.loads((root / "test" / "manifest.json").read_text())
    files: dict = {}
    for k in (0, 1):
        a16 = raw[f"image{k}"]
        cv2.imwrite(str(root / f"f{k}.png"), a16)
        files["png", k] = root / f"f{k}.png"
        # Another exposure time in each frame's header; the pixels are the PNG's.
        files["u16", k] = write_fits(root / f"u16_{k}.fits", a16, "u16", exposure_s=0.1 + k, time=UTC[k])
        files["f32", k] = write_fits(root / f"f32_{k}.fits", a16, "f32", time=UTC[k])
        files["pds4", k] = write_pds4(root, f"pds4_{k}", a16, "s16")
    frames = manifest["frames"][:2]
    meta = write_kernels(
        root / "kernels", UTC, [np.array(f["R"]) for f in frames], [np.array(f["t"]) for f in frames],
        [np.array(f["sun"]) for f in frames], np.array(manifest["K"]), (128, 128),
    )  # fmt: skip
    return {"root": root, "files": files, "sample": AsteroidPairs(root, "test")[0], "meta": meta}


def _k(sample) -> list[str]:
    K = sample["K0"].double().numpy()
    return ["--K", *(f"{v:.12g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))]


def _sun(sample) -> list[str]:
    return ["--sun", *(f"{v:.12g}" for v in sample["sun0"].double().numpy())]


def _run(argv: list[str]) -> int:
    try:
        return cli.main(argv)
    except SystemExit as e:
        return int(e.code)


def _json(pair, form: str, extra: list[str], tmp_path) -> dict:
    f, s = pair["files"], pair["sample"]
    out = tmp_path / f"{form}.json"
    code = _run([str(f[form, 0]), str(f[form, 1]), *_k(s), *extra, "--json", str(out)])
    assert code in (0, 1)
    return json.loads(out.read_text())


def test_fits_and_pds4_give_the_png_pose(pair, tmp_path):
    s = pair["sample"]
    ref = _json(pair, "png", _sun(s), tmp_path)
    for form in ("u16", "f32", "pds4"):
        got = _json(pair, form, _sun(s), tmp_path)
        assert got["ok"] == ref["ok"] and got["num_matches"] == ref["num_matches"], form
        np.testing.assert_allclose(got["R"], ref["R"], atol=1e-9, err_msg=form)
        np.testing.assert_allclose(got["t"], ref["t"], atol=1e-9, err_msg=form)


def test_gain_and_exposure_between_frames_change_nothing(pair, model):
    """Each frame's brightness is normalised before detection (the working frame's robust maximum): a
    frame taken with another exposure or gain gives the same keypoints, matches and pose."""
    s = pair["sample"]
    img0, img1 = s["image0"][0].double().numpy(), s["image1"][0].double().numpy()
    args = (s["K0"].numpy(), s["sun0"].numpy(), s["sun1"].numpy())
    ref = model.relative_pose(img0, img1, *args)
    for g0, g1 in ((0.37, 1.0), (1.0, 0.21), (0.6, 0.13)):
        got = model.relative_pose(img0 * g0, img1 * g1, *args)
        assert len(got.matches) == len(ref.matches) and got.ok == ref.ok
        np.testing.assert_allclose(got.keypoints0, ref.keypoints0, atol=1e-4)
        np.testing.assert_allclose(got.R, ref.R, atol=1e-6)


def test_dist_undistorts_frames_before_the_detector(pair, model):
    s = pair["sample"]
    K = s["K0"].double().numpy()
    img0, img1 = s["image0"][0].double().numpy(), s["image1"][0].double().numpy()
    suns = (s["sun0"].numpy(), s["sun1"].numpy())
    est = model.relative_pose(img0, img1, K, *suns, dist0=DIST)
    again = model.relative_pose(img0, img1, K, *suns, dist0=DIST, dist1=DIST)  # dist1 defaults to dist0
    np.testing.assert_array_equal(est.R, again.R)
    ideal = [cli.undistort_frame(i, K, np.asarray(DIST)) for i in (img0, img1)]
    pinhole = model.relative_pose(*ideal, K, *suns)
    np.testing.assert_allclose(est.R, pinhole.R, atol=1e-6)
    assert len(est.matches) == len(pinhole.matches) and {"undistort0", "undistort1"} <= set(est.timings)
    # The keypoints come back in the recorded (distorted) pixels.
    kt, dt = torch.from_numpy(K)[None], torch.tensor(DIST, dtype=torch.float64)[None]
    back = distort_points(torch.from_numpy(pinhole.keypoints0)[None], kt, dt)[0].numpy()
    np.testing.assert_allclose(est.keypoints0, back, atol=1e-4)
    only1 = model.relative_pose(img0, img1, K, *suns, dist1=DIST)  # frame 0 through a pinhole
    assert {"undistort1"} <= set(only1.timings) and "undistort0" not in only1.timings
    bad = model.relative_pose(img0, img1, K, *suns, dist0=[0.1, 0.2])
    assert not bad.ok and "undistort0" in bad.reason


def test_dist_through_the_cli(pair, model, tmp_path):
    s = pair["sample"]
    got = _json(pair, "u16", [*_sun(s), "--dist", *map(str, DIST)], tmp_path)
    direct = model.relative_pose(
        s["image0"][0].numpy(), s["image1"][0].numpy(), s["K0"].numpy(), s["sun0"].numpy(), s["sun0"].numpy(),
        dist0=DIST,
    )  # fmt: skip
    np.testing.assert_allclose(got["R"], direct.R, atol=1e-6)
    assert got["dist"] == DIST and got["num_matches"] == len(direct.matches)


def test_spice_gives_the_sun_and_the_truth(pair, tmp_path):
    s = pair["sample"]
    n = SyntheticMission()
    spice = ["--spice", str(pair["meta"]), "--target", n.target, "--camera", n.camera]
    got = _json(pair, "u16", spice, tmp_path)  # times from the FITS headers (DATE-OBS)
    np.testing.assert_allclose(got["sun0"], s["sun0"].double().numpy(), atol=1e-6)
    assert got["utc"] == UTC
    truth = got["truth"]
    np.testing.assert_allclose(truth["R"], s["T_0to1"][:3, :3].double().numpy(), atol=1e-6)
    np.testing.assert_allclose(truth["t_km"], s["T_0to1"][:3, 3].double().numpy(), atol=1e-5)
    if got["ok"]:
        assert truth["rotation_error_deg"] >= 0 and truth["translation_error_deg"] >= 0
    ref = _json(pair, "u16", _sun(s), tmp_path)
    np.testing.assert_allclose(got["R"], ref["R"], atol=1e-4)  # the same sun as --sun gives
    # --K from the IK when not given
    out = tmp_path / "ik.json"
    f = pair["files"]
    assert _run([str(f["u16", 0]), str(f["u16", 1]), *spice, "--utc", *UTC, "--json", str(out)]) in (0, 1)
    np.testing.assert_allclose(json.loads(out.read_text())["K"], s["K0"].double().numpy(), atol=1e-9)


def test_sequence_with_spice_and_times(pair, tmp_path, capsys):
    n = SyntheticMission()
    folder = tmp_path / "seq"
    folder.mkdir()
    for k in (0, 1):
        (folder / f"frame_{k}.fits").write_bytes(pair["files"]["u16", k].read_bytes())
    times = tmp_path / "times.csv"
    times.write_text("name,utc\n" + "".join(f"frame_{k}.fits,{UTC[k]}\n" for k in (0, 1)))
    out = tmp_path / "poses.csv"
    spice = ["--spice", str(pair["meta"]), "--target", n.target, "--camera", n.camera]
    code = _run(["--sequence", str(folder), *spice, "--times", str(times), "--dist", *map(str, DIST),
                 "--csv", str(out)])  # fmt: skip
    assert code == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 1 and rows[0]["utc0"] == UTC[0] and rows[0]["utc1"] == UTC[1]
    assert float(rows[0]["true_angle_deg"]) > 0


def test_bad_mission_inputs_exit_with_one_line(pair, tmp_path, capsys):
    f, s = pair["files"], pair["sample"]
    n = SyntheticMission()
    two = [str(f["u16", 0]), str(f["u16", 1])]
    spice = ["--spice", str(pair["meta"]), "--target", n.target, "--camera", n.camera]
    cases = {
        "got 3": [*two, *_k(s), *_sun(s), "--dist", "0.1", "0", "0"],
        "--target BODY": [*two, *_k(s), "--spice", str(pair["meta"])],
        "choose one": [*two, *spice, *_sun(s)],
        "gone.tm": [*two, "--spice", str(tmp_path / "gone.tm"), "--target", n.target, "--camera", n.camera],
        "NOCAM": [*two, "--spice", str(pair["meta"]), "--target", n.target, "--camera", "NOCAM"],
        "no time for": [str(f["png", 0]), str(f["png", 1]), *spice],
        "belongs to --spice": [*two, *_k(s), *_sun(s), "--utc", *UTC],
    }
    for needle, argv in cases.items():
        assert _run(argv) == 2, needle
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, (needle, err)
