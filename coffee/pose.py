"""``python -m coffee.pose``: the relative pose between your own frames, from the command line.

Two frames::

    python -m coffee.pose IMAGE0 IMAGE1 --K FX FY CX CY --sun X Y Z [--sun1 X Y Z]
        [--checkpoint PATH] [--json OUT.json] [--plot OUT.png] [--white VALUE] [--srgb]

A sequence (a folder or a glob of frames, sorted by name; one pose per successive pair)::

    python -m coffee.pose --sequence DIR_OR_GLOB --K FX FY CX CY (--sun X Y Z | --suns suns.csv)
        [--csv OUT.csv] [--json OUT.json] [--plot OUT.png]

With ``--json`` or ``--plot`` a sequence also goes through ``Coffee.track_sequence`` (keyframes, loop
closures, a pose graph, the spin fit; ``coffee.sequence``): the JSON holds its ``rotations``,
``translations``, ``ok``, ``spin_axis``, ``spin_rate``, ``loop_closures`` and more, the figure the graph's
edge residuals along the sequence and the spin axis.

Mission frames and geometry (the ``mission`` extra: pip install "coffee[mission]")::

    python -m coffee.pose IMAGE0.fits IMAGE1.fits --spice META.tm --target BODY --camera FRAME
        [--utc T0 T1] [--K FX FY CX CY] [--dist K1 K2 P1 P2 [K3]]
    python -m coffee.pose --sequence DIR --spice META.tm --target BODY --camera FRAME [--times times.csv]

``--dist`` is the lens distortion in OpenCV's model (k1 k2 p1 p2 [k3]): the frames are undistorted to the
pinhole camera --K before the detector. With ``--spice``, the sun vector of each frame comes from the
kernels at its time (``--utc``, a ``--times`` CSV of name,utc rows, or else the frame's own header time),
--K and --dist default to the camera's IK, and where the kernels hold the body's rotation and the camera's
attitude the true pose and the errors against it are added to the JSON and CSV.

Frames are PNG, TIFF, FITS (primary HDU or the first image extension), PDS4 (the .xml label) or PDS3
(.lbl / .img); PNG and TIFF 8 or 16 bit, grey or RGB(A) (anything OpenCV reads works too): colour becomes
its luminance (``coffee.data.photometric.RGB_LUMINANCE``), alpha is dropped, and integers are divided by
their type's maximum (or by ``--white``, e.g. 4095 for a 12-bit sensor in 16-bit files) into float [0, 1];
mission frames have their scaling (BSCALE / BZERO) applied and are divided by their stored type's full scale.
COFFEE works on frames linear in radiance (as sensors give them); ``--srgb`` decodes gamma-encoded ones
first. ``--sun`` is the vector from the scene towards the sun in
camera coordinates (OpenCV frame: x right, y down, z forward; any length).

Exit status: 0 a pose was found (sequence: the sequence was processed), 1 no pose (the reason is printed
and written), 2 bad input (missing or unreadable file, bad K, zero sun vector, ...): one line on stderr.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import math
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from coffee.data.photometric import RGB_LUMINANCE, srgb_to_linear
from coffee.geometry.uncertainty import rotation_std_rad

__all__ = [
    "InputError",
    "axis_angle_deg",
    "check_distortion",
    "check_intrinsics",
    "check_sun",
    "list_frames",
    "main",
    "plot_matches",
    "read_frame",
    "read_mission",
    "read_suns_csv",
    "read_times_csv",
    "result_dict",
    "truth_errors",
    "undistort_frame",
]

PROG = "python -m coffee.pose"
_TIFF = (".tif", ".tiff")
_FRAME_SUFFIXES = (".png", *_TIFF)
# Mission frames a folder of a sequence lists (PDS3's .img goes with its .lbl; PDS4's data with its .xml).
_MISSION_LISTED = (".fits", ".fit", ".fts", ".fits.gz", ".xml", ".lbl")
_STATUS_POSE, _STATUS_NO_POSE, _STATUS_BAD_INPUT = 0, 1, 2


class InputError(Exception):
    """Bad user input (a file, K, a sun vector): reported as one line, exit status 2."""


def _one_line(err: BaseException | str, limit: int = 300) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --- reading frames ------------------------------------------------------------------------------------


def _read_raw(path: Path) -> np.ndarray:
    """The stored array: (H,W) or (H,W,C) in RGB(A) order, the file's own dtype."""
    if path.suffix.lower() in _TIFF:
        import tifffile

        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            a = page.asarray()
            if a.ndim == 3 and page.planarconfig == tifffile.PLANARCONFIG.SEPARATE:
                a = np.moveaxis(a, 0, -1)
            if page.photometric == tifffile.PHOTOMETRIC.MINISWHITE and a.dtype.kind == "u":
                a = np.iinfo(a.dtype).max - a
        return a
    import cv2

    # OpenCV, not Pillow: Pillow silently reduces 16-bit RGB PNGs to 8 bits.
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise ValueError("not an image OpenCV can decode")
    if a.ndim == 3 and a.shape[2] >= 3:
        a = np.concatenate([a[..., 2::-1], a[..., 3:]], axis=2)  # BGR(A) -> RGB(A)
    return a


def read_frame(path: str | Path, white: float | None = None, srgb: bool = False) -> np.ndarray:
    """Read one frame as the pipeline takes it: (H,W) float32 in [0, 1].

    Args:
        path: a PNG or TIFF file (8/16-bit integers or float; grey, grey+alpha, RGB or RGBA).
        white: the stored value that maps to 1.0 (default: the integer type's maximum, 1.0 for floats);
            brighter values clip to 1.
        srgb: the file holds sRGB-encoded values (most 8-bit PNG writers store a render so): decode them
            to linear intensities (``coffee.data.photometric.srgb_to_linear``), what COFFEE works on.

    Returns:
        (H,W) float32: the luminance of colour frames, alpha dropped.

    Raises:
        InputError: naming the file, if it is missing, unreadable, not 2-D, or holds values out of range.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no such file: {path}")
    if _is_mission(path):
        img = read_mission(path).normalised(white)
        return np.clip(srgb_to_linear(img), 0.0, 1.0).astype(np.float32) if srgb else img
    try:
        a = _read_raw(path)
    except Exception as err:  # every decoder fails in its own way; the user needs the file and the why
        raise InputError(f"cannot read {path}: {_one_line(err)}") from err
    if a.ndim == 3 and a.shape[2] in (2, 4):
        a = a[..., :-1]  # alpha
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2 and not (a.ndim == 3 and a.shape[2] == 3):
        raise InputError(f"{path}: expected a grey or RGB frame, got an array of shape {a.shape}")
    if a.dtype.kind == "u" or a.dtype.kind == "i":
        if a.dtype.kind == "i" and a.min() < 0:
            raise InputError(f"{path}: negative pixel values ({a.min()}) in a {a.dtype} frame")
        scale = float(np.iinfo(a.dtype).max) if white is None else float(white)
    elif a.dtype.kind == "f":
        scale = 1.0 if white is None else float(white)
    else:
        raise InputError(f"{path}: unsupported pixel type {a.dtype}")
    img = a.astype(np.float64) / scale
    if not np.isfinite(img).all():
        raise InputError(f"{path}: NaN or infinite pixel values")
    if white is None and (img.min() < 0.0 or img.max() > 1.0):
        raise InputError(
            f"{path}: float pixel values span [{img.min():.3g}, {img.max():.3g}], not [0, 1]; "
            "pass --white VALUE (the value that maps to 1) or store integers"
        )
    img = np.clip(img, 0.0, 1.0)
    if srgb:  # before the luminance: the encoding is per channel
        img = srgb_to_linear(img)
    if img.ndim == 3:
        img = img @ np.asarray(RGB_LUMINANCE)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _is_mission(path: Path) -> bool:
    return path.name.lower().endswith((*_MISSION_LISTED, ".img"))


def read_mission(path: str | Path):
    """A FITS / PDS4 / PDS3 frame as a ``coffee.mission.MissionFrame``; ``InputError`` naming the file (or
    the missing extra)."""
    from coffee.mission.images import read_mission_frame

    try:
        return read_mission_frame(path)
    except ImportError as err:
        raise InputError(str(err)) from err
    except Exception as err:  # every decoder fails in its own way; the user needs the file and the why
        raise InputError(f"cannot read {path}: {_one_line(err)}") from err


def _natural_key(path: Path) -> list:
    """Sort key: digit runs compare as numbers (frame_2 before frame_10)."""
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", path.name)]


def list_frames(spec: str | Path) -> list[Path]:
    """The frames of a sequence: the PNG/TIFF files of a folder, or the files matching a glob.

    Sorted by name, digit runs as numbers. Raises ``InputError`` when fewer than two frames are found.
    """
    p = Path(spec)
    if p.is_dir():
        files = [
            f
            for f in p.iterdir()
            if f.is_file()
            and (f.suffix.lower() in _FRAME_SUFFIXES or f.name.lower().endswith(_MISSION_LISTED))
        ]
        where = f"PNG/TIFF/FITS/PDS files in {p}"
    else:
        files = [Path(f) for f in glob.glob(str(spec)) if Path(f).is_file()]
        where = f"files matching {spec!r}"
    files.sort(key=_natural_key)
    if len(files) < 2:
        raise InputError(f"a sequence needs at least 2 frames, found {len(files)} {where}")
    return files


class _LazyFrames(Sequence):
    """Frames read on access, so that a long sequence is never all in memory."""

    def __init__(
        self,
        paths: list[Path],
        white: float | None,
        shape: tuple[int, int],
        srgb: bool,
        camera: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.paths, self.white, self.shape, self.srgb, self.camera = paths, white, shape, srgb, camera

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        img = read_frame(self.paths[i], self.white, self.srgb)
        _check_same_size(img.shape, self.shape, self.paths[i], self.paths[0])
        return img if self.camera is None else undistort_frame(img, *self.camera)


def undistort_frame(image: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(H,W) frame of a distorted camera -> the pinhole camera ``K``'s (``coffee.geometry.distortion``)."""
    import torch

    from coffee.geometry.distortion import undistort_image

    img = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float64))[None, None]
    out = undistort_image(img, torch.from_numpy(K)[None], torch.as_tensor(dist, dtype=torch.float64)[None])
    return out[0, 0].clamp(0.0, 1.0).numpy().astype(np.float32)


def _check_same_size(shape, ref, path, ref_path) -> None:
    if tuple(shape) != tuple(ref):
        raise InputError(
            f"{path} is {shape[1]}x{shape[0]} px but {ref_path} is {ref[1]}x{ref[0]}: one --K describes "
            "one camera"
        )


# --- camera and sun --------------------------------------------------------------------------------------


def check_intrinsics(values: Sequence[float]) -> np.ndarray:
    """(3,3) K from ``FX FY CX CY``; ``InputError`` for a non-positive or non-finite focal length."""
    if len(values) != 4:
        raise InputError(f"--K takes 4 numbers FX FY CX CY, got {len(values)}")
    fx, fy, cx, cy = (float(v) for v in values)
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise InputError(f"--K must be finite, got {fx} {fy} {cx} {cy}")
    if fx <= 0 or fy <= 0:
        raise InputError(f"--K focal lengths must be positive pixels, got fx={fx} fy={fy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def check_distortion(values: Sequence[float]) -> np.ndarray:
    """(4,) or (5,) OpenCV distortion ``K1 K2 P1 P2 [K3]``; ``InputError`` for another count or non-finite."""
    if len(values) not in (4, 5):
        raise InputError(f"--dist takes 4 or 5 numbers K1 K2 P1 P2 [K3], got {len(values)}")
    d = np.asarray([float(v) for v in values], dtype=np.float64)
    if not np.isfinite(d).all():
        raise InputError(f"--dist must be finite, got {' '.join(map(str, d))}")
    return d


def check_sun(values: Sequence[float], name: str = "--sun") -> np.ndarray:
    """The unit sun vector from 3 numbers; ``InputError`` for a zero or non-finite vector."""
    if len(values) != 3:
        raise InputError(f"{name} takes 3 numbers X Y Z, got {len(values)}")
    v = np.asarray([float(x) for x in values], dtype=np.float64)
    if not np.isfinite(v).all():
        raise InputError(f"{name} must be finite, got {' '.join(map(str, v))}")
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise InputError(f"{name} is the zero vector: it has no direction")
    return v / n


def read_suns_csv(path: str | Path, frames: Sequence[Path]) -> list[np.ndarray]:
    """Sun vectors of a sequence from a CSV file, one per frame.

    Rows are ``x,y,z`` in frame order, or ``name,x,y,z`` with the frame's file name (any order). Blank lines,
    ``#`` comments and one header row are skipped.

    Raises:
        InputError: naming the file and the row, for a missing file, a bad row, a zero vector, or a count or
            names that do not cover the frames.
    """
    path = Path(path)
    rows = _csv_rows(path)
    if rows and not _is_number(rows[0][1][-1]):
        rows = rows[1:]  # header
    if not rows:
        raise InputError(f"{path}: no sun vectors")
    widths = {len(r) for _, r in rows}
    if not widths <= {3} and not widths <= {4}:
        raise InputError(
            f"{path}: rows must all be x,y,z or all be name,x,y,z (got {sorted(widths)} columns)"
        )
    suns: dict[str, np.ndarray] = {}
    ordered: list[np.ndarray] = []
    for n, r in rows:
        try:
            v = check_sun([float(x) for x in r[-3:]], f"{path} row {n}")
        except ValueError as err:
            raise InputError(f"{path} row {n}: not three numbers: {','.join(r)}") from err
        if len(r) == 4:
            suns[r[0].strip()] = v
        else:
            ordered.append(v)
    return _by_frame(path, frames, suns, ordered, "sun vector")


def _csv_rows(path: Path) -> list[tuple[int, list[str]]]:
    """A per-frame CSV file's rows with their line numbers, blank lines and ``#`` comments left out."""
    if not path.is_file():
        raise InputError(f"no such file: {path}")
    try:
        with path.open(newline="") as f:
            return [(n, r) for n, r in enumerate(csv.reader(f), 1) if r and not r[0].lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise InputError(f"cannot read {path}: {_one_line(err)}") from err


def _by_frame(path: Path, frames: Sequence[Path], named: dict, ordered: list, what: str) -> list:
    """One value a frame: by the frames' file names where the rows were named, else in row order."""
    if named:
        missing = [f.name for f in frames if f.name not in named]
        if missing:
            raise InputError(f"{path} has no {what} for {len(missing)} frame(s), e.g. {missing[0]}")
        return [named[f.name] for f in frames]
    if len(ordered) != len(frames):
        raise InputError(f"{path} holds {len(ordered)} {what}s for {len(frames)} frames")
    return ordered


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


# --- results ---------------------------------------------------------------------------------------------


def axis_angle_deg(R: np.ndarray) -> tuple[np.ndarray, float]:
    """The unit rotation axis and the angle in degrees of a rotation matrix (axis zeros at angle 0)."""
    from coffee.geometry.rotation import rotation_vector  # lazy, as every heavy import here (a quick --help)

    rotvec = np.degrees(rotation_vector(R))
    angle = float(np.linalg.norm(rotvec))
    return (rotvec / angle if angle > 1e-12 else np.zeros(3)), angle


def _num_inliers(est) -> int:
    return int(np.count_nonzero(est.inliers)) if est.ok else 0


def _matrix_or_none(m: np.ndarray) -> list[list[float]] | None:
    """A finite matrix as nested lists; None (JSON null) for an undetermined (infinite) covariance."""
    m = np.asarray(m, dtype=float)
    return m.tolist() if np.isfinite(m).all() else None


def _rotation_std_deg(est) -> float:
    """The rotation's 1-sigma error along its worst axis, in degrees (inf without a pose)."""
    return float(np.degrees(rotation_std_rad(est.rotation_covariance)))


def result_dict(est) -> dict[str, Any]:
    """The JSON form of a ``PoseEstimate``: ``ok, reason, R (3x3), t (3), num_matches, num_inliers,
    timings`` (seconds), the axis-angle and keypoint counts, and ``rotation_covariance`` /
    ``translation_covariance`` (3x3, rad^2; null without a pose) with ``rotation_std_deg``."""
    axis, angle = axis_angle_deg(est.R)
    return {
        "ok": bool(est.ok),
        "reason": str(est.reason),
        "R": np.asarray(est.R, dtype=float).tolist(),
        "t": np.asarray(est.t, dtype=float).reshape(3).tolist(),
        "num_matches": len(est.matches),
        "num_inliers": _num_inliers(est),
        "timings": {k: float(v) for k, v in est.timings.items()},
        "rotation_axis": axis.tolist(),
        "rotation_angle_deg": angle,
        "num_keypoints": [len(est.keypoints0), len(est.keypoints1)],
        "rotation_covariance": _matrix_or_none(est.rotation_covariance),
        "translation_covariance": _matrix_or_none(est.translation_covariance),
        "rotation_std_deg": _rotation_std_deg(est) if est.ok else None,
    }


def _format_result(est) -> str:
    lines = []
    if est.ok:
        axis, angle = axis_angle_deg(est.R)
        lines.append("rotation R (camera 0 -> camera 1, X1 = R @ X0 + t):")
        lines += ["  [" + "  ".join(f"{v:+.6f}" for v in row) + "]" for row in np.asarray(est.R)]
        lines.append(f"  axis-angle: {angle:.3f} deg about [{', '.join(f'{v:+.4f}' for v in axis)}]")
        lines.append(f"translation t (unit): [{', '.join(f'{v:+.6f}' for v in np.asarray(est.t))}]")
        lines.append(f"rotation 1-sigma (worst axis, from the inliers): {_rotation_std_deg(est):.3f} deg")
    else:
        lines.append(f"no pose: {est.reason}")
    lines.append(
        f"matches: {len(est.matches)}, inliers: {_num_inliers(est)}, "
        f"keypoints: {len(est.keypoints0)} / {len(est.keypoints1)}"
    )
    lines.append("timings [ms]: " + ", ".join(f"{k} {1e3 * v:.1f}" for k, v in est.timings.items()))
    return "\n".join(lines)


def plot_matches(image0: np.ndarray, image1: np.ndarray, est, path: str | Path, title: str = "") -> Path:
    """Draw the two frames side by side: keypoints (gold), a line per match (inliers green, others red).

    Args:
        image0, image1: (H,W) frames in [0, 1].
        est: a ``PoseEstimate`` (keypoints, matches, inliers, ok, reason, R).
        path: the PNG to write.
        title: prefix of the title (the pose or the reason follows).

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    h, w = image0.shape
    gap = max(4, w // 50)
    canvas = np.ones((max(h, image1.shape[0]), w + gap + image1.shape[1]), np.float32)
    canvas[:h, :w] = image0
    canvas[: image1.shape[0], w + gap :] = image1
    fig_w = 12.0
    fig, ax = plt.subplots(figsize=(fig_w, fig_w * canvas.shape[0] / canvas.shape[1] + 0.6))
    # Stretched to the frames' own highlights: dark 16-bit frames stay visible (the white gap clips).
    vmax = max(float(np.percentile(np.concatenate([image0.ravel(), image1.ravel()]), 99.9)), 1e-6)
    ax.imshow(canvas, cmap="gray", vmin=0.0, vmax=vmax, interpolation="nearest")
    m = np.asarray(est.matches, dtype=np.int64).reshape(-1, 2)
    inl = (
        np.asarray(est.inliers, dtype=bool)
        if est.ok and len(est.inliers) == len(m)
        else np.zeros(len(m), bool)
    )
    if len(m):
        p0 = np.asarray(est.keypoints0)[m[:, 0]]
        p1 = np.asarray(est.keypoints1)[m[:, 1]] + [w + gap, 0.0]
        segs = np.stack([p0, p1], axis=1)
        ax.add_collection(LineCollection(segs[~inl], colors="tab:red", linewidths=0.5, alpha=0.6))
        ax.add_collection(LineCollection(segs[inl], colors="lime", linewidths=0.8))
    for kp, dx in ((est.keypoints0, 0.0), (est.keypoints1, w + gap)):
        kp = np.asarray(kp).reshape(-1, 2)
        ax.scatter(kp[:, 0] + dx, kp[:, 1], s=3.0, c="gold", linewidths=0)
    status = (
        f"{axis_angle_deg(est.R)[1]:.2f} deg, {int(inl.sum())} inliers of {len(m)} matches"
        if est.ok
        else f"no pose: {est.reason}"
    )
    ax.set_title(f"{title}  {status}".strip(), fontsize=9)
    ax.set_axis_off()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- command line ---------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not argparse's usage block
        self.exit(_STATUS_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG, description=__doc__.replace("``", ""), formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("images", nargs="*", metavar="IMAGE", help="the two frames (PNG/TIFF), unless --sequence")
    p.add_argument("--sequence", metavar="DIR_OR_GLOB", help="a folder or a quoted glob of frames")
    p.add_argument("--K", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                   help="pinhole intrinsics in pixels (origin: the top-left pixel centre); with --spice "
                        "default: the camera's IK")  # fmt: skip
    p.add_argument("--dist", nargs="+", type=float, metavar="K",
                   help="lens distortion K1 K2 P1 P2 [K3], OpenCV's (--spice default: the IK's)")  # fmt: skip
    p.add_argument("--sun", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="towards the sun, camera frame of frame 0 (sequence: of every frame)")  # fmt: skip
    p.add_argument("--sun1", nargs=3, type=float, metavar=("X", "Y", "Z"), help="frame 1's (default: --sun)")
    p.add_argument("--suns", metavar="CSV", help="sequence: one sun vector per frame (x,y,z or name,x,y,z)")
    p.add_argument("--spice", metavar="METAKERNEL", help="geometry from SPICE kernels (the sun; the truth)")
    p.add_argument("--target", metavar="BODY", help="--spice: the body's name or NAIF ID")
    p.add_argument("--camera", metavar="FRAME_NAME", help="--spice: the camera's frame (OpenCV axes)")
    p.add_argument("--utc", nargs=2, metavar=("T0", "T1"),
                   help="--spice: the frames' UTC times (default: their headers')")  # fmt: skip
    p.add_argument("--times", metavar="CSV", help="--spice --sequence: name,utc per frame (default: headers)")
    p.add_argument("--checkpoint", help="model weights (default: the reference model shipped with coffee)")
    p.add_argument("--white", type=float, help="stored value that maps to 1.0 (default: the type's maximum)")
    p.add_argument(
        "--srgb",
        action="store_true",
        help="the frames are sRGB-encoded (as most 8-bit PNG writers store renders): decode to linear first",
    )
    p.add_argument("--json", metavar="OUT", help="write the result as JSON (sequence: the pose graph's)")
    p.add_argument(
        "--plot", metavar="OUT.png", help="draw the matches (sequence: the graph's residuals, spin)"
    )
    p.add_argument("--csv", metavar="OUT", help="sequence: write the rows here instead of to stdout")
    return p


def _check_args(p: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    if a.spice is None:
        if a.K is None:
            p.error("--K FX FY CX CY is required (or --spice with the camera's IK)")
        for flag in ("target", "camera", "utc", "times"):
            if getattr(a, flag) is not None:
                p.error(f"--{flag} belongs to --spice")
    else:
        if a.target is None or a.camera is None:
            p.error("--spice needs --target BODY and --camera FRAME_NAME")
        for flag in ("sun", "sun1", "suns"):
            if getattr(a, flag) is not None:
                p.error(f"--{flag} and --spice both give the sun: choose one")
    if a.sequence is None:
        if len(a.images) != 2:
            p.error(f"give two frames IMAGE0 IMAGE1 (or --sequence), got {len(a.images)}")
        if a.sun is None and a.spice is None:
            p.error("--sun X Y Z is required (or --spice)")
        for flag in ("suns", "csv", "times"):
            if getattr(a, flag) is not None:
                p.error(f"--{flag} belongs to --sequence")
    else:
        if a.images:
            p.error("--sequence takes no IMAGE arguments")
        if a.spice is None and (a.sun is None) == (a.suns is None):
            p.error("--sequence needs one of --sun X Y Z or --suns CSV (or --spice)")
        for flag in ("sun1", "utc"):
            if getattr(a, flag) is not None:
                p.error(f"--{flag} belongs to the two-frame form")
    if a.white is not None and not (math.isfinite(a.white) and a.white > 0):
        p.error(f"--white must be a positive number, got {a.white}")


def _load_model(checkpoint: str | None):
    from coffee.pipeline import Coffee

    if checkpoint is not None and not Path(checkpoint).is_file():
        raise InputError(f"no such checkpoint: {checkpoint}")
    try:
        return Coffee.from_pretrained(checkpoint)
    except Exception as err:  # a corrupt or foreign file: say which and why, not a traceback
        raise InputError(
            f"cannot load the model from {checkpoint or 'the package'}: {_one_line(err)}"
        ) from err


def _write(path: str | Path, text: str) -> None:
    try:
        Path(path).write_text(text)
    except OSError as err:
        raise InputError(f"cannot write {path}: {_one_line(err)}") from err


# --- SPICE ----------------------------------------------------------------------------------------------


def _geometry(a: argparse.Namespace):
    """The ``coffee.mission.SpiceGeometry`` of ``--spice``, or None; its errors as ``InputError``."""
    if a.spice is None:
        return None
    try:
        from coffee.mission.spice import SpiceGeometry

        a.geometry = SpiceGeometry(a.spice, a.target, a.camera)  # main() unloads its kernels at the end
        return a.geometry
    except (ImportError, ValueError) as err:
        raise InputError(_one_line(err)) from err


def _spice(fn, *args):
    try:
        return fn(*args)
    except ValueError as err:  # SpiceError: one line naming the kernel, frame, keyword or time
        raise InputError(_one_line(err)) from err


def _camera(a: argparse.Namespace, geo) -> tuple[np.ndarray, np.ndarray | None]:
    """K and the distortion (or None): --K / --dist, else the IK's."""
    K = check_intrinsics(a.K) if a.K is not None else None
    dist = check_distortion(a.dist) if a.dist is not None else None
    if geo is not None and (K is None or (dist is None and a.K is None)):
        K_ik, dist_ik, _ = _spice(geo.camera_model)
        K = K_ik if K is None else K
        dist = dist_ik if dist is None and a.dist is None else dist
    return K, dist


def _frame_time(path: Path) -> str:
    t = read_mission(path).time if _is_mission(path) else None
    if t is None:
        raise InputError(f"no time for {path}: its header has none (give --utc or --times)")
    return t


def read_times_csv(path: str | Path, frames: Sequence[Path]) -> list[str]:
    """UTC times of a sequence's frames from a CSV file: ``name,utc`` rows (any order) or ``utc`` rows in
    frame order; blank lines, ``#`` comments and a header row (``name,utc``) are skipped."""
    path = Path(path)
    rows = [[c.strip() for c in r] for _, r in _csv_rows(path)]
    if rows and rows[0][-1].lower() in ("utc", "time"):
        rows = rows[1:]
    named = {r[0]: r[1] for r in rows} if rows and len(rows[0]) == 2 else {}
    return _by_frame(path, frames, named, [r[-1] for r in rows], "time")


def _truth(geo, utc0: str, utc1: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The kernels' relative pose, or None (and a note on stderr) where they lack the body or attitude."""
    if geo is None or not geo.has_pose:
        return None
    try:
        return geo.relative_pose(utc0, utc1)
    except ValueError as err:
        print(f"{PROG}: no true pose: {_one_line(err)}", file=sys.stderr)
        return None


def truth_errors(est, R_true: np.ndarray, t_true: np.ndarray) -> dict[str, float | None]:
    """The estimate's rotation error and translation direction error in degrees against a true pose, and the
    true rotation angle (errors None without a pose)."""
    from coffee.geometry.pose import translation_angle_error
    from coffee.geometry.rotation import rotation_angle, rotation_error

    ok = bool(est.ok)
    return {
        "true_angle_deg": float(np.degrees(rotation_angle(np.asarray(R_true)))),
        "rotation_error_deg": float(np.degrees(rotation_error(np.asarray(est.R), R_true))) if ok else None,
        "translation_error_deg": (
            float(np.degrees(translation_angle_error(np.asarray(est.t), t_true))) if ok else None
        ),
    }


def _run_pair(a: argparse.Namespace) -> int:
    geo = _geometry(a)
    K, dist = _camera(a, geo)
    p0, p1 = Path(a.images[0]), Path(a.images[1])
    utc: list[str] | None = None
    if geo is not None:
        utc = list(a.utc) if a.utc is not None else [_frame_time(p0), _frame_time(p1)]
        sun0, sun1 = _spice(geo.sun, utc[0]), _spice(geo.sun, utc[1])
    else:
        sun0 = check_sun(a.sun, "--sun")
        sun1 = sun0 if a.sun1 is None else check_sun(a.sun1, "--sun1")
    img0, img1 = read_frame(p0, a.white, a.srgb), read_frame(p1, a.white, a.srgb)
    _check_same_size(img1.shape, img0.shape, p1, p0)
    t0 = time.perf_counter()
    model = _load_model(a.checkpoint)
    load_s = time.perf_counter() - t0
    est = model.relative_pose(img0, img1, K, sun0, sun1, **({} if dist is None else {"dist0": dist}))
    print(f"frames: {p0} -> {p1} ({img0.shape[1]}x{img0.shape[0]} px); model loaded in {load_s:.1f} s")
    print(_format_result(est))
    truth = None if utc is None else _truth(geo, utc[0], utc[1])
    if truth is not None:
        errors = truth_errors(est, *truth)
        print("against the kernels' truth: " + ", ".join(f"{k} {v}" for k, v in errors.items()))
    if a.json:
        out = {**result_dict(est), "image0": str(p0), "image1": str(p1), "K": K.tolist(),
               "sun0": sun0.tolist(), "sun1": sun1.tolist()}  # fmt: skip
        out["dist"] = None if dist is None else dist.tolist()
        if utc is not None:
            out["utc"] = utc
        if truth is not None:
            out["truth"] = {"R": truth[0].tolist(), "t_km": truth[1].tolist(), **truth_errors(est, *truth)}
        _write(a.json, json.dumps(out, indent=2) + "\n")
    if a.plot:
        try:
            plot_matches(img0, img1, est, a.plot, title=f"{p0.name} -> {p1.name}")
        except OSError as err:
            raise InputError(f"cannot write {a.plot}: {_one_line(err)}") from err
    return _STATUS_POSE if est.ok else _STATUS_NO_POSE


SEQUENCE_COLUMNS = (
    ["i", "j", "frame0", "frame1", "ok", "reason"]
    + [f"r{r}{c}" for r in range(3) for c in range(3)]
    + ["rotvec_x_deg", "rotvec_y_deg", "rotvec_z_deg", "angle_deg", "tx", "ty", "tz"]
    + ["num_matches", "num_inliers", "time_s", "rotation_std_deg"]
    + [f"rcov{r}{c}" for r in range(3) for c in range(3)]
)


TRUTH_COLUMNS = ("true_angle_deg", "rotation_error_deg", "translation_error_deg")


def _sequence_row(i: int, frames: list[Path], est) -> list:
    axis, angle = axis_angle_deg(est.R)
    t = est.timings
    total = t.get("total", sum(v for k, v in t.items() if k != "total"))
    return [
        i, i + 1, frames[i].name, frames[i + 1].name, int(bool(est.ok)), est.reason,
        *(f"{v:.9f}" for v in np.asarray(est.R).ravel()),
        *(f"{v:.6f}" for v in axis * angle), f"{angle:.6f}",
        *(f"{v:.9f}" for v in np.asarray(est.t).ravel()),
        len(est.matches), _num_inliers(est), f"{total:.4f}", f"{_rotation_std_deg(est):.6g}",
        *(f"{v:.6g}" for v in np.asarray(est.rotation_covariance, dtype=float).ravel()),
    ]  # fmt: skip


def _run_sequence(a: argparse.Namespace) -> int:
    geo = _geometry(a)
    K, dist = _camera(a, geo)
    frames = list_frames(a.sequence)
    utc: list[str] | None = None
    if geo is not None:
        utc = read_times_csv(a.times, frames) if a.times else [_frame_time(f) for f in frames]
        suns = [_spice(geo.sun, u) for u in utc]
    else:
        suns = read_suns_csv(a.suns, frames) if a.suns else [check_sun(a.sun, "--sun")] * len(frames)
    first = read_frame(frames[0], a.white, a.srgb)  # fail on a bad first frame before loading the model
    model = _load_model(a.checkpoint)
    camera = None if dist is None else (K, dist)
    results = model.track(_LazyFrames(frames, a.white, first.shape, a.srgb, camera), K, suns)
    rows = [SEQUENCE_COLUMNS] + [_sequence_row(i, frames, est) for i, est in enumerate(results)]
    if utc is not None:  # the frames' times and, where the kernels have it, the truth beside each row
        truths = [_truth(geo, utc[i], utc[i + 1]) for i in range(len(results))]
        extra = ["utc0", "utc1"] + (list(TRUTH_COLUMNS) if any(t is not None for t in truths) else [])
        rows[0] = [*rows[0], *extra]
        for i, (est, truth) in enumerate(zip(results, truths)):
            errors = {} if truth is None else truth_errors(est, *truth)
            cells = ["" if errors.get(k) is None else f"{errors[k]:.6f}" for k in extra[2:]]
            rows[i + 1] = [*rows[i + 1], utc[i], utc[i + 1], *cells]
    if a.csv:
        try:
            with open(a.csv, "w", newline="") as f:
                csv.writer(f).writerows(rows)
        except OSError as err:
            raise InputError(f"cannot write {a.csv}: {_one_line(err)}") from err
    else:
        csv.writer(sys.stdout).writerows(rows)
    ok = sum(bool(r.ok) for r in results)
    # The summary goes beside the rows, never into them: stderr when the rows go to stdout.
    print(
        f"{len(frames)} frames, {ok}/{len(results)} pairs with a pose",
        file=sys.stdout if a.csv else sys.stderr,
    )
    if a.json or a.plot:  # the whole sequence through the pose graph (coffee.sequence), on top of the rows
        _sequence_graph(a, model, _LazyFrames(frames, a.white, first.shape, a.srgb, camera), K, suns, frames)
    return _STATUS_POSE


def _sequence_graph(a: argparse.Namespace, model, frames, K, suns, paths: list[Path]) -> None:
    """``--sequence`` with ``--json`` / ``--plot``: ``Coffee.track_sequence``'s fields and its figure."""
    try:
        est = model.track_sequence(frames, K, suns)
    except ValueError as err:
        raise InputError(_one_line(err)) from err
    if a.json:
        _write(a.json, json.dumps({"frames": [str(f) for f in paths], **est.to_dict()}, indent=1))
    if a.plot:
        from coffee.sequence.plot import plot_sequence

        try:
            plot_sequence(est, a.plot)
        except OSError as err:
            raise InputError(f"cannot write {a.plot}: {_one_line(err)}") from err
    out = sys.stdout if a.csv else sys.stderr
    axis = ", ".join(f"{v:+.4f}" for v in est.spin_axis)
    print(f"graph: {int(est.ok.sum())}/{len(est.ok)} frames, {len(est.loop_closures)} loop closures; spin "
          f"{np.degrees(est.spin_rate):.4f} deg/frame about [{axis}] (camera 0)", file=out)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 pose, 1 no pose, 2 bad input)."""
    p = _parser()
    a = p.parse_args(argv)
    _check_args(p, a)
    try:
        return _run_sequence(a) if a.sequence is not None else _run_pair(a)
    except InputError as err:
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
        return _STATUS_BAD_INPUT
    finally:
        if getattr(a, "geometry", None) is not None:
            a.geometry.close()


if __name__ == "__main__":
    sys.exit(main())
