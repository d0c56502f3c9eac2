"""Geometry from SPICE: kernels written by spiceypy's own writers from the generator's frames give back the
generator's sun vectors (to 1e-9), poses and relative poses, the camera of the IK, and one clear line for
each missing kernel, frame, body or keyword."""

from __future__ import annotations

import numpy as np
import pytest

from coffee.data.generate import plan_split
from coffee.data.options import GenerateOptions
from coffee.mission import SpiceError, SpiceGeometry, SyntheticMission, write_kernels
from coffee.pose import axis_angle_deg

DIST = [-0.1, 0.02, 0.001, -0.001]


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    """The generator's plan of 3 validation pairs (6 frames, each with its own time) and their kernels."""
    manifest = plan_split("val", 3, 128, 7, GenerateOptions(fov_deg=60))
    frames = manifest["frames"]
    utc = [f"2030-03-0{1 + i // 2}T12:00:{10 * i:02d}.250" for i in range(len(frames))]
    folder = tmp_path_factory.mktemp("kernels")
    meta = write_kernels(
        folder, utc, [np.array(f["R"]) for f in frames], [np.array(f["t"]) for f in frames],
        [np.array(f["sun"]) for f in frames], np.array(manifest["K"]), (128, 128), dist=DIST,
    )  # fmt: skip
    return {"manifest": manifest, "frames": frames, "utc": utc, "meta": meta, "folder": folder}


@pytest.fixture()
def geometry(mission):
    n = SyntheticMission()
    with SpiceGeometry(mission["meta"], n.target, n.camera) as g:
        yield g


def test_sun_vector_matches_the_generator(mission, geometry):
    for u, f in zip(mission["utc"], mission["frames"]):
        np.testing.assert_allclose(geometry.sun(u), f["sun"], atol=1e-9, rtol=0)


def test_poses_and_relative_pose_match_the_generator(mission, geometry):
    from coffee.data.generate import _relative_pose

    assert geometry.has_pose and geometry.body_frame == SyntheticMission().body_frame
    frames, utc = mission["frames"], mission["utc"]
    for u, f in zip(utc, frames):
        R, t = geometry.body_to_camera(u)
        np.testing.assert_allclose(R, f["R"], atol=1e-9)
        np.testing.assert_allclose(t, f["t"], atol=1e-9)
    for pair in mission["manifest"]["pairs"]:
        i, j = pair["frames"]
        R, t = geometry.relative_pose(utc[i], utc[j])
        T = _relative_pose(frames[i], frames[j])  # what the dataset's T_0to1 is
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(t, T[:3, 3], atol=1e-9)
        assert axis_angle_deg(R)[1] == pytest.approx(pair["angle_deg"], abs=1e-6)


def test_the_convention_on_a_body_point(mission, geometry):
    """X1 = R @ X0 + t for a body-fixed point seen in both frames' camera coordinates."""
    frames, utc = mission["frames"], mission["utc"]
    X_body = np.array([0.3, -0.2, 0.5])
    X0 = np.array(frames[0]["R"]) @ X_body + frames[0]["t"]
    X1 = np.array(frames[1]["R"]) @ X_body + frames[1]["t"]
    R, t = geometry.relative_pose(utc[0], utc[1])
    np.testing.assert_allclose(R @ X0 + t, X1, atol=1e-9)


def test_camera_from_the_ik(mission, geometry):
    K, dist, size = geometry.camera_model()
    np.testing.assert_allclose(K, mission["manifest"]["K"], atol=1e-9)
    np.testing.assert_allclose(dist, DIST)
    assert size == (128, 128)


def _one_line(err: pytest.ExceptionInfo) -> str:
    text = str(err.value)
    assert "\n" not in text and len(text) < 450, text
    return text


def test_missing_things_get_one_line_naming_them(mission, tmp_path):
    n = SyntheticMission()
    with pytest.raises(SpiceError) as err:
        SpiceGeometry(tmp_path / "nope.tm", n.target, n.camera)
    assert "nope.tm" in _one_line(err)
    broken = tmp_path / "broken.tm"
    broken.write_text(
        mission["meta"].read_text().replace("'$K/mission.bc'", "'$K/mission.bc'\n  '$K/gone.bsp'")
    )
    with pytest.raises(SpiceError) as err:
        SpiceGeometry(broken, n.target, n.camera)
    assert "gone.bsp" in _one_line(err)
    with pytest.raises(SpiceError) as err:
        SpiceGeometry(mission["meta"], n.target, "NO_SUCH_CAMERA")
    assert "NO_SUCH_CAMERA" in _one_line(err)
    with pytest.raises(SpiceError) as err:
        SpiceGeometry(mission["meta"], "NO_SUCH_ROCK", n.camera)
    assert "NO_SUCH_ROCK" in _one_line(err)
    with SpiceGeometry(mission["meta"], n.target, n.camera) as g:
        with pytest.raises(SpiceError) as err:
            g.sun("1990-01-01T00:00:00")  # before the SPK's coverage
        assert "1990-01-01" in _one_line(err)
        with pytest.raises(SpiceError) as err:
            g.body_to_camera("2030-03-01T11:00:00")  # before the CK's
        assert n.camera in _one_line(err)
    ik = mission["folder"] / "camera.ti"
    text = ik.read_text()
    try:
        ik.write_text("\n".join(line for line in text.splitlines() if "FOCAL_LENGTH" not in line))
        with SpiceGeometry(mission["meta"], n.target, n.camera) as g, pytest.raises(SpiceError) as err:
            g.camera_model()
        assert f"INS{n.camera_id}_FOCAL_LENGTH" in _one_line(err)
    finally:
        ik.write_text(text)
