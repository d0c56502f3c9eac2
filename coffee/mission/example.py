"""``python -m coffee.mission.example OUT``: a small mission archive to try the mission tools on.

It renders a steadily spinning body through a distorted wide-field camera (the generator's ``spin`` split,
``coffee.data.generate``), stores the frames as FITS files the way a navigation camera's pipeline writes
them (16-bit integers with ``BZERO``, ``DATE-OBS``, ``EXPTIME`` changing from frame to frame, the pixels
scaled by it) and writes the SPICE kernels of the same geometry (``coffee.mission.kernels``): an IK with the
camera and its distortion, an FK, a PCK, an SCLK, an SPK, a CK and the meta-kernel. Then::

    python -m coffee.pose --sequence OUT/frames --spice OUT/kernels/mission.tm \\
        --target COFFEEROCK --camera COFFEESC_NAVCAM --csv OUT/poses.csv

reads the frames, takes K and the distortion from the IK, the sun vector and the frames' times from the
kernels and the headers, and writes a CSV of poses with their errors against the kernels' truth
(docs/mission.md).
"""

from __future__ import annotations

import argparse
import json
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

__all__ = ["main", "write_example"]

DISTORTION = (0.2, -0.05, -0.002, 0.001)
START = datetime(2030, 3, 1, 12, 0, 0)


def write_example(
    out: str | Path,
    num_frames: int = 6,
    image_size: int = 512,
    fov_deg: float = 60.0,
    step_deg: float = 12.0,
    seed: int = 0,
    cadence_s: float = 60.0,
    km_per_unit: float = 0.25,
) -> dict:
    """Render the frames, write them as FITS and write the kernels; returns where (and the camera)."""
    from astropy.io import fits

    from coffee.data.generate import generate_split
    from coffee.mission.kernels import SyntheticMission, write_kernels

    out = Path(out)
    split = generate_split(
        out / "render", "spin", num_frames - 1, image_size, seed=seed, workers=1, fov_deg=fov_deg,
        step_deg=step_deg, distortion=list(DISTORTION), subdivisions=6, spp=4, bit_depth=16, progress=False,
    )  # fmt: skip
    manifest = json.loads((split / "manifest.json").read_text())
    images = [np.load(split / p["file"])["image0"] for p in manifest["pairs"]]
    images.append(np.load(split / manifest["pairs"][-1]["file"])["image1"])
    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    utc, exposures = [], []
    for k, img in enumerate(images):
        t = START + timedelta(seconds=k * cadence_s)
        utc.append(t.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3])
        exposure = float(rng.choice([0.05, 0.08, 0.12]))  # the auto-exposure's choice
        exposures.append(exposure)
        # A linear sensor: the signal scales with the exposure (the render stands for 0.12 s).
        dn = np.round(img.astype(np.float64) * exposure / 0.12).astype(np.uint16)
        hdu = fits.PrimaryHDU(dn)
        hdu.header["DATE-OBS"] = (utc[-1], "UTC, start of exposure")
        hdu.header["EXPTIME"] = (exposure, "s")
        hdu.header["INSTRUME"] = "COFFEESC_NAVCAM"
        hdu.writeto(frames_dir / f"navcam_{k:04d}.fits", overwrite=True)
    f = manifest["frames"]
    meta = write_kernels(
        out / "kernels", utc, [np.array(x["R"]) for x in f], [np.array(x["t"]) for x in f],
        [np.array(x["sun"]) for x in f], np.array(manifest["K"]), (image_size, image_size),
        dist=DISTORTION, km_per_unit=km_per_unit,
    )  # fmt: skip
    names = SyntheticMission()
    return {
        "frames": str(frames_dir),
        "metakernel": str(meta),
        "target": names.target,
        "camera": names.camera,
        "utc": utc,
        "exposures_s": exposures,
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m coffee.mission.example", description=__doc__)
    p.add_argument("out", help="the folder to write (frames/, kernels/, render/)")
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--image-size", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    info = write_example(a.out, num_frames=a.frames, image_size=a.image_size, seed=a.seed)
    print(json.dumps(info, indent=1))
    print(
        f"python -m coffee.pose --sequence {info['frames']} --spice {info['metakernel']} "
        f"--target {info['target']} --camera {info['camera']} --csv {Path(a.out) / 'poses.csv'}"
    )


if __name__ == "__main__":
    main()
