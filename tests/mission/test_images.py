"""Mission frame readers: FITS (BSCALE / BZERO, extensions), PDS4 and PDS3 give the stored pixels as floats,
with the exposure and the time; the core package imports none of their libraries."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from coffee.mission import MissionFrame, is_mission_frame, read_fits, read_mission_frame
from tests.mission.frames import write_fits, write_pds3, write_pds4


@pytest.fixture(scope="module")
def a16() -> np.ndarray:
    a = (np.random.default_rng(0).random((24, 30)) * 65535).astype(np.uint16)
    a[0, 0], a[0, 1] = 0, 65535
    return a


@pytest.mark.parametrize("form", ["u16", "s16", "f32"])
def test_fits_forms(tmp_path, a16, form):
    path = write_fits(tmp_path / f"{form}.fits", a16, form, exposure_s=0.4, time="2030-03-01T12:00:00.5")
    frame = read_fits(path)
    assert isinstance(frame, MissionFrame) and frame.image.dtype == np.float64
    assert frame.image.shape == (24, 30)
    if form == "f32":
        np.testing.assert_array_equal(frame.image, (a16 / 65535.0).astype(np.float32))
        assert frame.full_scale is None
    else:  # scaling applied: the physical values (BSCALE 2 stores them to the nearest even value)
        np.testing.assert_allclose(frame.image, a16, atol=0 if form == "u16" else 1)
        assert frame.full_scale == pytest.approx(65535.0 if form == "u16" else 2 * 32767 + 32768)
    assert frame.exposure_s == 0.4 and frame.time == "2030-03-01T12:00:00.5"
    if form != "s16":  # the pipeline's [0, 1] frame is the PNG's a16 / 65535, to float32's last bit
        np.testing.assert_array_equal(frame.normalised(), (a16 / 65535.0).astype(np.float32))


@pytest.mark.parametrize("form", ["s16", "f32"])
def test_pds4(tmp_path, a16, form):
    frame = read_mission_frame(write_pds4(tmp_path, form, a16, form))
    np.testing.assert_array_equal(frame.normalised(), (a16 / 65535.0).astype(np.float32))
    assert frame.exposure_s == pytest.approx(0.0125) and frame.time.startswith("2030-03-01T12:00:00")
    assert (frame.full_scale is None) == (form == "f32")


def test_pds3(tmp_path, a16):
    frame = read_mission_frame(write_pds3(tmp_path, "p3", a16))
    np.testing.assert_array_equal(frame.image, a16)
    assert frame.full_scale == 65535.0 and frame.exposure_s == pytest.approx(0.0125)


def test_normalised_white_and_missing_pixels(tmp_path):
    from astropy.io import fits

    a = np.full((8, 8), 200.0, np.float32)
    a[0, 0] = np.nan
    fits.PrimaryHDU(a).writeto(tmp_path / "r.fits")
    frame = read_fits(tmp_path / "r.fits")
    assert frame.image[0, 0] == 0.0 and frame.exposure_s is None and frame.time is None
    assert frame.normalised().max() == 1.0  # floats above 1: divided by their maximum
    assert frame.normalised(white=400.0)[1, 1] == 0.5


def test_errors(tmp_path):
    from astropy.io import fits

    fits.PrimaryHDU(np.zeros(5, np.float32)).writeto(tmp_path / "v.fits")
    with pytest.raises(ValueError, match="2-D"):
        read_fits(tmp_path / "v.fits")
    with pytest.raises(ValueError, match="not a mission frame"):
        read_mission_frame(tmp_path / "x.png")
    assert is_mission_frame("a.FITS") and is_mission_frame("a.fits.gz") and not is_mission_frame("a.png")


def test_core_imports_none_of_the_extra():
    code = (
        "import sys, coffee, coffee.pose, coffee.mission, coffee.pipeline; "
        "bad = [m for m in ('astropy', 'spiceypy', 'pds4_tools', 'pdr') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_extra_names_it(monkeypatch, tmp_path):
    import builtins

    real = builtins.__import__

    def fake(name, *args, **kwargs):
        if name.startswith("astropy"):
            raise ImportError("no astropy")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    monkeypatch.delitem(sys.modules, "astropy.io.fits", raising=False)
    monkeypatch.delitem(sys.modules, "astropy.io", raising=False)
    monkeypatch.delitem(sys.modules, "astropy", raising=False)
    with pytest.raises(ImportError, match=r"coffee\[mission\]"):
        read_fits(tmp_path / "a.fits")


def test_the_core_install_has_none_of_the_extra():
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    project = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]
    names = ("astropy", "spiceypy", "pds4-tools", "pdr")
    assert not [d for d in project["dependencies"] if d.split(">")[0].split("=")[0].strip() in names]
    assert {d.split(">")[0] for d in project["optional-dependencies"]["mission"]} == set(names)
