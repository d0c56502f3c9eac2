"""Geometry from SPICE kernels (spiceypy): the sun vector in the camera frame, the camera from its IK, and the
true relative pose where the kernels hold the body's rotation and the camera's attitude.

COFFEE's conventions (docs/concepts.md) in SPICE's terms:

- the camera frame is the FK frame named by ``camera`` and must have OpenCV's axes: x along the rows
  (samples), y down the columns (lines), z the boresight. An instrument frame defined otherwise needs a TK
  frame on top of it that turns it so;
- the sun vector of a frame is the position of the sun relative to the target body in that camera frame
  at the frame's time (``spkpos("SUN", et, camera, abcorr, target)``), normalised;
- the pose of a frame maps body-fixed points (the body's PCK frame) to camera coordinates,
  ``X_cam = R @ X_body + t`` with ``R = pxform(body_frame, camera, et)`` and ``t = -R @ c``, where ``c`` is
  the camera's position (the centre of its frame: the spacecraft) in the body frame. Between frames 0 and 1
  the body is what moves, ``X1 = R10 @ X0 + t10`` with ``R10 = R1 @ R0^T`` and ``t10 = t1 - R10 @ t0``
  (km): what :meth:`coffee.Coffee.relative_pose` estimates, up to the scale of ``t``.

The camera from the IK (:meth:`SpiceGeometry.camera`) reads the instrument's keywords ``INS<id>_...``
(``<id>`` the camera frame's ID code): ``FOCAL_LENGTH`` (mm), ``PIXEL_SIZE`` (micrometres, one value or
x y), ``CCD_CENTER`` (principal point, pixels, sample line, origin at the first pixel's centre),
``PIXEL_SAMPLES`` and ``PIXEL_LINES``, and the optional ``OPENCV_DISTORTION`` (``k1 k2 p1 p2 [k3]``).
Missions name their distortion keywords their own way: map them to OpenCV's model once, in such a line.

Every failure (a missing kernel or file, an unknown body or frame, a missing keyword, a time outside the
kernels' coverage) raises :class:`SpiceError` with one line that names it.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SpiceError", "SpiceGeometry"]

_EXTRA = 'pip install "coffee[mission]"'


class SpiceError(ValueError):
    """A kernel, body, frame, keyword or time that SPICE cannot give: one line naming it."""


def _spice() -> Any:
    try:
        return importlib.import_module("spiceypy")
    except ImportError as err:
        raise ImportError(
            f"geometry from SPICE kernels needs spiceypy, which comes with the extra: {_EXTRA}"
        ) from err


def _message(err: BaseException) -> str:
    short = getattr(err, "short", "") or ""
    long = getattr(err, "long", "") or ""
    text = f"{short} {long}".strip() if (short or long) else str(err)
    text = " ".join(text.split())
    return text if len(text) <= 300 else text[:297] + "..."


class SpiceGeometry:
    """The SPICE geometry of one camera looking at one body, from a meta-kernel.

    Loading the meta-kernel adds its kernels to SPICE's global pool; :meth:`close` (or ``with``) unloads
    them.

    Args:
        metakernel: a meta-kernel (``KERNELS_TO_LOAD``) or any single kernel SPICE's ``furnsh`` loads.
        target: the body's name or NAIF ID (e.g. ``"BENNU"``, ``"2101955"``).
        camera: the camera's frame name (OpenCV axes, see the module's doc).
        observer: the body whose position is the camera's (default: the camera frame's centre, the
            spacecraft).
        abcorr: aberration correction of the sun's position (``"NONE"``, ``"LT"``, ``"LT+S"``, ...); the
            pose is always geometric (``"NONE"``).

    Raises:
        SpiceError: a missing file or kernel, an unknown body or frame.
        ImportError: spiceypy is missing (the ``mission`` extra).
    """

    def __init__(
        self,
        metakernel: str | Path,
        target: str,
        camera: str,
        observer: str | None = None,
        abcorr: str = "NONE",
    ) -> None:
        self._sp = sp = _spice()
        self.metakernel = Path(metakernel)
        if not self.metakernel.is_file():
            raise SpiceError(f"no such meta-kernel: {self.metakernel}")
        self._loaded = True
        try:
            self._call(sp.furnsh, str(self.metakernel), what=f"loading {self.metakernel}")
        except SpiceError:
            self.close()  # a meta-kernel that failed half-way: the kernels it did load go too
            raise
        try:
            self.target = str(target)
            self.target_id = self._body_code(self.target)
            self.camera = str(camera)
            self.camera_id = int(sp.namfrm(self.camera))
            if self.camera_id == 0:
                raise SpiceError(
                    f"frame '{self.camera}' is not defined in the loaded kernels "
                    f"(no FRAME_{self.camera} in an FK)"
                )
            centre = int(self._call(sp.frinfo, self.camera_id, what=f"frame '{self.camera}'")[0])
            self.observer = str(centre) if observer is None else str(observer)
            self.observer_id = self._body_code(self.observer)
            self.abcorr = str(abcorr)
            self.body_frame = self._body_frame()
        except Exception:
            self.close()
            raise

    # -- plumbing -----------------------------------------------------------------------------------------

    def _call(self, fn, *args, what: str):
        try:
            return fn(*args)
        except self._sp.utils.exceptions.SpiceyError as err:
            raise SpiceError(f"{what}: {_message(err)}") from err

    def _body_code(self, name: str) -> int:
        try:
            return int(self._sp.bods2c(name))
        except self._sp.utils.exceptions.SpiceyError as err:
            raise SpiceError(
                f"body '{name}' is not known to the loaded kernels (NAIF_BODY_NAME / NAIF_BODY_CODE or a "
                "built-in name)"
            ) from err

    def _body_frame(self) -> str | None:
        sp = self._sp
        try:
            code, name = sp.cidfrm(self.target_id)[:2]
        except sp.utils.exceptions.SpiceyError:
            return None
        return str(name) if int(code) != 0 else None

    def close(self) -> None:
        """Unload the meta-kernel's kernels."""
        if getattr(self, "_loaded", False):
            self._sp.unload(str(self.metakernel))
            self._loaded = False

    def __enter__(self) -> SpiceGeometry:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- time and geometry --------------------------------------------------------------------------------

    def et(self, utc: str | float) -> float:
        """Ephemeris time (TDB seconds past J2000) of a UTC string; a number is taken as ET already."""
        if isinstance(utc, (int, float, np.floating)):
            return float(utc)
        return float(self._call(self._sp.str2et, str(utc), what=f"time '{utc}'"))

    def sun(self, utc: str | float) -> np.ndarray:
        """(3,) unit vector from the target towards the sun in the camera frame at ``utc``."""
        et = self.et(utc)
        pos = self._call(
            self._sp.spkpos, "SUN", et, self.camera, self.abcorr, self.target,
            what=f"the sun seen from {self.target} in {self.camera} at {utc}",
        )[0]  # fmt: skip
        pos = np.asarray(pos, dtype=np.float64)
        return pos / np.linalg.norm(pos)

    @property
    def has_pose(self) -> bool:
        """Whether the kernels define the body's fixed frame (its rotation): the truth needs it."""
        return self.body_frame is not None

    def body_to_camera(self, utc: str | float) -> tuple[np.ndarray, np.ndarray]:
        """The camera pose of a frame: ``X_cam = R @ X_body + t``, R (3,3), t (3,) km.

        Raises:
            SpiceError: no body-fixed frame for the target, or no attitude / ephemeris at that time.
        """
        if self.body_frame is None:
            raise SpiceError(
                f"no body-fixed frame for {self.target} in the loaded kernels (a PCK and OBJECT_<id>_FRAME)"
            )
        et = self.et(utc)
        R = np.asarray(
            self._call(self._sp.pxform, self.body_frame, self.camera, et,
                       what=f"the rotation {self.body_frame} -> {self.camera} at {utc}"),
            dtype=np.float64,
        )  # fmt: skip
        c = self._call(
            self._sp.spkpos, self.observer, et, self.body_frame, "NONE", self.target,
            what=f"the position of {self.observer} relative to {self.target} at {utc}",
        )[0]  # fmt: skip
        return R, -R @ np.asarray(c, dtype=np.float64)

    def relative_pose(self, utc0: str | float, utc1: str | float) -> tuple[np.ndarray, np.ndarray]:
        """The true relative pose from frame 0 to frame 1, ``X1 = R @ X0 + t`` (camera coordinates, km)."""
        R0, t0 = self.body_to_camera(utc0)
        R1, t1 = self.body_to_camera(utc1)
        R = R1 @ R0.T
        return R, t1 - R @ t0

    # -- the camera from the IK ---------------------------------------------------------------------------

    def _keyword(self, key: str, n: int | None = None, required: bool = True) -> np.ndarray | None:
        name = f"INS{self.camera_id}_{key}"
        try:
            values = np.asarray(self._sp.gdpool(name, 0, 16), dtype=np.float64).ravel()
        except self._sp.utils.exceptions.SpiceyError:
            values = np.zeros(0)
        if values.size == 0:
            if required:
                raise SpiceError(f"keyword {name} is not in the kernel pool (the camera's IK)")
            return None
        if n is not None and values.size not in ((n,) if isinstance(n, int) else n):
            raise SpiceError(f"keyword {name} holds {values.size} values, expected {n}")
        return values

    def camera_model(self) -> tuple[np.ndarray, np.ndarray | None, tuple[int, int]]:
        """The camera of the IK: K (3,3) in pixels, its distortion (k1 k2 p1 p2 [k3]) or None, and (H, W).

        Raises:
            SpiceError: a required keyword missing (named), or with the wrong number of values.
        """
        focal_mm = float(self._keyword("FOCAL_LENGTH", 1)[0])
        pixel = self._keyword("PIXEL_SIZE", (1, 2)) * 1e-3  # micrometres -> mm
        px, py = (float(pixel[0]), float(pixel[-1]))
        cx, cy = (float(v) for v in self._keyword("CCD_CENTER", 2))
        width = int(self._keyword("PIXEL_SAMPLES", 1)[0])
        height = int(self._keyword("PIXEL_LINES", 1)[0])
        dist = self._keyword("OPENCV_DISTORTION", (4, 5), required=False)
        K = np.array([[focal_mm / px, 0.0, cx], [0.0, focal_mm / py, cy], [0.0, 0.0, 1.0]])
        return K, dist, (height, width)
