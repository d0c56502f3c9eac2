"""Mission frames as archives hold them: FITS, PDS4 and PDS3 images, read as floats linear in radiance.

A frame is a :class:`MissionFrame`: the pixels as float64 with the file's own scaling applied (FITS
``BSCALE`` / ``BZERO``, PDS4 ``scaling_factor`` / ``value_offset``, PDS3 ``SCALING_FACTOR`` / ``OFFSET``),
the exposure time in seconds, the observation time and the header keywords. Rows are returned as stored
(row 0 first): calibrate ``K`` (or the IK's ``CCD_CENTER``) in the same order.

The readers:

- FITS: astropy (``astropy.io.fits``), the primary HDU or the first image extension.
- PDS4: pds4-tools, the Small Bodies Node's reader (numpy only, applies the label's scaling and masks its
  special constants). pdr reads PDS4 too, but through a heavier stack (pandas); pds4-tools is the
  reference implementation of the standard.
- PDS3: pdr (the Planetary Data Reader), which pds4-tools does not cover: attached or detached labels,
  ``IMAGE`` objects with ``SCALING_FACTOR`` / ``OFFSET``.

All three need the ``mission`` extra (``pip install "coffee[mission]"``); each is imported when a reader is
called, with a clear error naming the extra when it is not installed.
"""

from __future__ import annotations

import importlib
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "MISSION_SUFFIXES",
    "MissionFrame",
    "is_mission_frame",
    "read_fits",
    "read_mission_frame",
    "read_pds3",
    "read_pds4",
]

_FITS = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz")
_PDS4 = (".xml",)
_PDS3 = (".lbl", ".img")
MISSION_SUFFIXES = (*_FITS, *_PDS4, *_PDS3)
_EXTRA = 'pip install "coffee[mission]"'


def _require(module: str, what: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"{what} needs {module.split('.')[0]}, which comes with the extra: {_EXTRA}"
        ) from err


@dataclass
class MissionFrame:
    """One frame of a mission archive.

    Attributes:
        image: (H,W) float64, the stored values with the file's scaling applied (DN or radiance, linear);
            missing pixels (NaN, masked special constants) are 0.
        exposure_s: exposure time in seconds, None when the file does not say.
        time: observation (start) time as the file writes it (UTC), None when absent.
        full_scale: for integer-stored frames, the scaled value of the type's largest integer (what a
            saturated pixel reads, e.g. 65535 for uint16 stored as int16 with ``BZERO = 32768``); None for
            floats.
        path: the file read.
        meta: the header keywords (FITS) or the label's values (PDS).
    """

    image: np.ndarray
    exposure_s: float | None
    time: str | None
    full_scale: float | None
    path: Path
    meta: dict[str, Any] = field(default_factory=dict)

    def normalised(self, white: float | None = None) -> np.ndarray:
        """(H,W) float32 in [0, 1] as the pipeline takes it: divided by ``white`` (default: ``full_scale``
        for integers; for floats 1 when the values lie in [0, 1], else their maximum), clipped to [0, 1].

        COFFEE normalises each frame's brightness itself (``coffee.geometry.working_frame``): a gain or an
        exposure time, the same for all pixels, changes nothing but the division here.
        """
        img = self.image
        if white is None:
            if self.full_scale is not None and self.full_scale > 0:
                white = self.full_scale
            else:
                top = float(img.max()) if img.size else 1.0
                white = 1.0 if top <= 1.0 or top <= 0.0 else top
        return np.clip(img / float(white), 0.0, 1.0).astype(np.float32)


def is_mission_frame(path: str | Path) -> bool:
    """Whether ``path`` names a FITS, PDS4 (``.xml`` label) or PDS3 (``.lbl`` / ``.img``) file."""
    name = Path(path).name.lower()
    return name.endswith(MISSION_SUFFIXES)


def _as_frame_array(data: Any, path: Path) -> np.ndarray:
    a = np.ma.filled(np.ma.asarray(data).astype(np.float64), 0.0)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise ValueError(f"{path}: expected a 2-D image, got an array of shape {a.shape}")
    return np.where(np.isfinite(a), a, 0.0)


def _integer_full_scale(bits: int, scale: float, offset: float, signed: bool) -> float:
    top = 2 ** (bits - 1) - 1 if signed else 2**bits - 1
    return float(offset + scale * top)


def _exposure_seconds(value: Any, unit: str | None) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    unit = (unit or "s").strip().strip("<>").lower()
    return v * {"ms": 1e-3, "msec": 1e-3, "millisecond": 1e-3, "us": 1e-6, "microsecond": 1e-6}.get(unit, 1.0)


# --- FITS ------------------------------------------------------------------------------------------------

_FITS_EXPOSURE = ("EXPTIME", "EXPOSURE", "EXP_TIME", "XPOSURE", "EXPOSURE_DURATION")
_FITS_TIME = ("DATE-OBS", "DATE-BEG", "DATE_OBS", "START_TIME", "UTC-OBS")


def read_fits(path: str | Path, hdu: int | str | None = None) -> MissionFrame:
    """A FITS frame: the primary HDU, or the first image extension when the primary holds no image.

    Args:
        path: the file (``.fits``, ``.fit``, ``.fts``, optionally gzipped).
        hdu: an HDU index or name to read instead.

    Returns:
        A :class:`MissionFrame`; ``exposure_s`` from ``EXPTIME`` / ``EXPOSURE`` (seconds), ``time`` from
        ``DATE-OBS`` (with ``TIME-OBS`` when the date holds no time).

    Raises:
        ImportError: astropy is missing (the ``mission`` extra).
        ValueError: no image in the file, or not 2-D.
    """
    fits = _require("astropy.io.fits", "reading FITS frames")
    path = Path(path)
    with fits.open(path, memmap=False) as hdul:
        if hdu is not None:
            chosen = hdul[hdu]
        else:
            images = [h for h in hdul if getattr(h, "is_image", False) and int(h.header.get("NAXIS", 0)) >= 2]
            if not images:
                raise ValueError(f"{path}: no image HDU (primary or extension) holds a 2-D array")
            chosen = images[0]
        # The header as stored: astropy rewrites BITPIX and drops BSCALE / BZERO once the data are scaled.
        header = chosen.header.copy()
        primary = hdul[0].header.copy()
        image = _as_frame_array(chosen.data, path)
    bitpix = int(header.get("BITPIX", -32))
    full = None
    if bitpix > 0:
        full = _integer_full_scale(
            bitpix, float(header.get("BSCALE", 1.0)), float(header.get("BZERO", 0.0)), True
        )
    meta = {**{k: v for k, v in primary.items() if k}, **{k: v for k, v in header.items() if k}}
    exposure = next((_exposure_seconds(meta[k], None) for k in _FITS_EXPOSURE if k in meta), None)
    time = next((str(meta[k]) for k in _FITS_TIME if k in meta), None)
    if time is not None and "T" not in time and "TIME-OBS" in meta:
        time = f"{time}T{meta['TIME-OBS']}"
    return MissionFrame(image, exposure, time, full, path, meta)


# --- PDS4 ------------------------------------------------------------------------------------------------


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _pds4_label_values(label: Path) -> tuple[float | None, str | None, dict[str, Any]]:
    """Exposure (s), start time and the label's leaf values (by local element name) of a PDS4 label."""
    meta: dict[str, Any] = {}
    exposure, unit = None, None
    for el in ET.parse(label).getroot().iter():
        if len(el) or el.text is None or not el.text.strip():
            continue
        name = _local(el.tag)
        meta.setdefault(name, el.text.strip())
        if exposure is None and name in ("exposure_duration", "exposure_time"):
            exposure, unit = el.text.strip(), el.get("unit")
    return _exposure_seconds(exposure, unit), meta.get("start_date_time"), meta


def read_pds4(label: str | Path) -> MissionFrame:
    """A PDS4 product's first 2-D array, read through its XML label with pds4-tools.

    The array comes with the label's ``scaling_factor`` and ``value_offset`` applied (special constants
    are 0); ``exposure_s`` from any ``exposure_duration`` element (its ``unit``: s or ms), ``time`` from
    ``start_date_time``.

    Raises:
        ImportError: pds4-tools is missing (the ``mission`` extra).
        ValueError: the product holds no 2-D array.
    """
    pds4 = _require("pds4_tools", "reading PDS4 products")
    label = Path(label)
    product = pds4.read(str(label), quiet=True, lazy_load=True)
    arrays = [s for s in product.structures if s.is_array() and len(s.meta_data.dimensions()) >= 2]
    if not arrays:
        raise ValueError(f"{label}: the product holds no 2-D array")
    struct = arrays[0]
    image = _as_frame_array(struct.data, label)
    exposure, time, meta = _pds4_label_values(label)
    full = None
    element = struct.meta_data.get("Element_Array", {})
    # PDS4 integer types: SignedByte, UnsignedByte, SignedMSB2, UnsignedLSB4, ... (the digit counts bytes).
    match = re.fullmatch(r"(Signed|Unsigned)(Byte|[ML]SB(\d))", str(element.get("data_type", "")))
    if match:
        full = _integer_full_scale(
            8 * int(match.group(3) or 1),
            float(element.get("scaling_factor", 1.0)),
            float(element.get("value_offset", 0.0)),
            match.group(1) == "Signed",
        )
    return MissionFrame(image, exposure, time, full, label, meta)


# --- PDS3 ------------------------------------------------------------------------------------------------


def read_pds3(path: str | Path) -> MissionFrame:
    """A PDS3 ``IMAGE`` (attached label, or the ``.lbl`` of a detached one) with pdr.

    The image comes with ``SCALING_FACTOR`` and ``OFFSET`` applied and the label's ``MISSING_CONSTANT`` /
    ``NULL`` / ``INVALID_CONSTANT`` pixels 0 (saturated ones stay at full scale); ``exposure_s`` from
    ``EXPOSURE_DURATION`` (its unit, ``<MS>`` or ``<S>``), ``time`` from ``START_TIME``.

    Raises:
        ImportError: pdr is missing (the ``mission`` extra).
        ValueError: the product holds no IMAGE object.
    """
    pdr = _require("pdr", "reading PDS3 products")
    path = Path(path)
    data = pdr.read(str(path))
    names = [k for k in data.keys() if k == "IMAGE" or k.endswith("_IMAGE")]  # noqa: SIM118 (a pdr.Data)
    if not names:
        raise ValueError(f"{path}: no IMAGE object in the product")
    block = data.metablock_(names[0])
    raw = np.asarray(data[names[0]])
    # The label's scaling by hand: pdr's get_scaled also masks PDS3's special constants, among them the
    # saturation value of unsigned integers, and a saturated pixel is lit, not missing.
    image = raw.astype(np.float64) * float(block.get("SCALING_FACTOR", 1.0)) + float(block.get("OFFSET", 0.0))
    for key in ("MISSING_CONSTANT", "NULL", "INVALID_CONSTANT"):
        if isinstance(block.get(key), (int, float)):
            image[raw == block[key]] = 0.0
    image = _as_frame_array(image, path)
    meta = dict(data.metadata)
    exposure = None
    duration = meta.get("EXPOSURE_DURATION")  # pdr: {"value": 12.5, "units": "MS"} when it has a unit
    if isinstance(duration, dict):
        exposure = _exposure_seconds(duration.get("value"), duration.get("units"))
    elif duration is not None:
        exposure = _exposure_seconds(duration, None)
    time = meta.get("START_TIME")
    full = None
    sample_type, bits = str(block.get("SAMPLE_TYPE", "")), block.get("SAMPLE_BITS")
    if bits is not None and "REAL" not in sample_type and "FLOAT" not in sample_type:
        full = _integer_full_scale(
            int(bits),
            float(block.get("SCALING_FACTOR", 1.0)),
            float(block.get("OFFSET", 0.0)),
            "UNSIGNED" not in sample_type,
        )
    return MissionFrame(image, exposure, None if time is None else str(time), full, path, meta)


def read_mission_frame(path: str | Path) -> MissionFrame:
    """Read a FITS, PDS4 (its ``.xml`` label) or PDS3 (``.lbl`` / ``.img``) frame by its suffix."""
    name = Path(path).name.lower()
    if name.endswith(_FITS):
        return read_fits(path)
    if name.endswith(_PDS4):
        return read_pds4(path)
    if name.endswith(_PDS3):
        return read_pds3(path)
    raise ValueError(f"{path}: not a mission frame (suffixes: {', '.join(MISSION_SUFFIXES)})")
