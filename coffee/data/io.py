"""Sample files: deterministic, atomically written ``.npz`` archives, and checks that name the bad file.

A pair is one ``pair_XXXXXX.npz`` (a zip of ``.npy`` members, readable with ``numpy.load``). Members are
written in sorted order with a fixed timestamp, so the same arrays always give the same bytes; the file
is written to a temporary name beside its target and moved into place with ``os.replace``, so a reader (or
a resumed run) never sees half a file.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

__all__ = [
    "MANIFEST",
    "SAMPLE_KEYS",
    "DatasetError",
    "check_sample_file",
    "read_json",
    "read_sample",
    "write_json_atomic",
    "write_sample",
]

# Arrays every pair file holds (the pair sample's); images are uint8 / uint16 (8 / 16-bit
# sensor) or float32 (noise off).
SAMPLE_KEYS = ("image0", "image1", "depth0", "depth1", "K0", "K1", "T_0to1", "sun0", "sun1")
MANIFEST = "manifest.json"
_FIXED_TIME = (1980, 1, 1, 0, 0, 0)


class DatasetError(ValueError):
    """A dataset file is missing, truncated or malformed; the message names the file."""


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_sample(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` as a compressed ``.npz`` at ``path``, byte-reproducibly and atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_FIXED_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=6)
    os.replace(tmp, path)
    return path


def read_sample(path: str | Path) -> dict[str, np.ndarray]:
    """Load every array of a pair file.

    Raises:
        DatasetError: naming ``path`` if it is missing, not a valid archive, or lacks a required array.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"missing dataset file: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError, zlib.error, ...
        raise DatasetError(f"corrupt dataset file {path}: {type(e).__name__}: {e}") from e
    missing = [k for k in SAMPLE_KEYS if k not in arrays]
    if missing:
        raise DatasetError(f"dataset file {path} lacks {missing}")
    return arrays


def check_sample_file(path: str | Path, image_size: tuple[int, int] | None = None) -> None:
    """Cheap integrity check for resume: the archive's CRCs, the required members and the image size.

    Raises:
        DatasetError: naming ``path``.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"missing dataset file: {path}")
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            names = set(zf.namelist())
    except Exception as e:
        raise DatasetError(f"corrupt dataset file {path}: {type(e).__name__}: {e}") from e
    if bad is not None:
        raise DatasetError(f"corrupt dataset file {path}: member {bad} fails its CRC")
    missing = [k for k in SAMPLE_KEYS if f"{k}.npy" not in names]
    if missing:
        raise DatasetError(f"dataset file {path} lacks {missing}")
    if image_size is not None:
        arrays = read_sample(path)
        for key in ("image0", "image1", "depth0", "depth1"):
            if tuple(arrays[key].shape) != tuple(image_size):
                raise DatasetError(
                    f"{path}: {key} has shape {arrays[key].shape}, expected {tuple(image_size)}"
                )


def write_json_atomic(path: str | Path, data: dict) -> Path:
    """Write ``data`` as indented, key-sorted JSON via a temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    tmp.write_text(json.dumps(data, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path


def read_json(path: str | Path) -> dict:
    """Load a JSON file; a missing or malformed one raises ``DatasetError`` naming it."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"missing dataset file: {path}")
    try:
        return json.loads(path.read_text())
    except Exception as e:
        raise DatasetError(f"corrupt dataset file {path}: {type(e).__name__}: {e}") from e
