"""What a camera or a renderer other than this project's may do to a frame: named, composable changes.

The generator's frames are linear in radiance, with shot and read noise and 8- or 16-bit quantisation
(``coffee.data.render``). A user's frames may not be: a renderer that writes 8-bit PNG (Blender, mitsuba's
``Bitmap`` conversion) encodes them with the sRGB curve, optics blur them, a longer exposure saturates the
lit side, a sensor adds more noise. ``python -m coffee.bench photometric`` applies these to rendered pairs
and measures what each costs COFFEE and the baselines. Every change maps a (H,W) float frame in [0, 1] to
another:

- ``none``: the frame as it is;
- ``srgb``: the sRGB transfer curve (IEC 61966-2-1) and 8-bit quantisation, what a PNG writer stores;
- ``linear``: the inverse sRGB curve, what to do to such a file before COFFEE (:func:`srgb_to_linear`;
  ``srgb+linear`` measures it);
- ``blur:S``: a Gaussian point-spread function of standard deviation S px;
- ``gain:F``: the exposure times F, clipped at full scale (F > 1 saturates the lit side);
- ``noise:S``: added Gaussian noise of standard deviation S (full scale 1), clipped to [0, 1];
- ``offset:B``: a black level B in [0, 1) (a sensor's pedestal left in, stray light): ``B + (1 - B) x``,
  so that space reads B and full scale stays 1.

A spec joins steps with ``+`` and applies them left to right (``blur:1+srgb``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CHANGES",
    "RGB_LUMINANCE",
    "PhotometricChange",
    "linear_to_srgb",
    "parse_change",
    "srgb_to_linear",
]

# The relative luminance of linear Rec. 709 / sRGB primaries (IEC 61966-2-1): the grey frame of a linear
# colour render, the quantity COFFEE's frames hold. (BT.601's 0.299 / 0.587 / 0.114 weigh gamma-encoded
# video signals.)
RGB_LUMINANCE = (0.2126, 0.7152, 0.0722)

# IEC 61966-2-1: the linear segment below these values, the power segment above.
_SRGB_LINEAR_MAX, _SRGB_ENCODED_MAX = 0.0031308, 0.04045


def _check_values(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.size and (not np.isfinite(x).all() or x.min() < 0.0 or x.max() > 1.0):
        raise ValueError("values must be finite and in [0, 1]")
    return x


def _check_frame(x: np.ndarray) -> np.ndarray:
    if np.ndim(x) != 2:
        raise ValueError(f"a frame must be (H,W), got shape {np.shape(x)}")
    return _check_values(x)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear intensities in [0, 1], any shape -> sRGB-encoded values in [0, 1] (float64, not quantised)."""
    x = _check_values(x)
    return np.where(x <= _SRGB_LINEAR_MAX, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1], any shape (an 8-bit PNG divided by 255) -> linear intensities (float64).

    COFFEE's detector works on linear frames (its thresholds are fractions of the lit side's brightness);
    decode a gamma-encoded file with this before ``Coffee.relative_pose`` (``python -m coffee.pose
    --srgb`` does).
    """
    x = _check_values(x)
    return np.where(x <= _SRGB_ENCODED_MAX, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def _srgb_png(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.round(linear_to_srgb(x) * 255.0) / 255.0


def _linear(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return srgb_to_linear(x)


def _blur(sigma: float) -> Callable:
    import cv2  # lazy: only this change needs OpenCV

    def blur(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)

    return blur


def _gain(factor: float) -> Callable:
    def gain(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.clip(x * factor, 0.0, 1.0)

    return gain


def _noise(sigma: float) -> Callable:
    def noise(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.clip(x + rng.normal(0.0, sigma, x.shape), 0.0, 1.0)

    return noise


def _offset(level: float) -> Callable:
    def offset(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return level + (1.0 - level) * x

    return offset


# name -> (takes a value, builder); a builder without a value returns the change itself. A step gets the
# frame checked once by PhotometricChange (float64, (H,W), in [0, 1]) and keeps it in [0, 1].
CHANGES: dict[str, tuple[bool, Callable]] = {
    "none": (False, lambda x, rng: x),
    "srgb": (False, _srgb_png),
    "linear": (False, _linear),
    "blur": (True, _blur),
    "gain": (True, _gain),
    "noise": (True, _noise),
    "offset": (True, _offset),
}


@dataclass(frozen=True)
class PhotometricChange:
    """A chain of changes, parsed from a spec such as ``"srgb"``, ``"blur:1.5"`` or ``"blur:1+srgb"``.

    Calling it on a (H,W) frame in [0, 1] returns the changed frame, float32 in [0, 1]; ``rng`` seeds the
    noise (a change without noise ignores it).
    """

    spec: str
    steps: tuple[Callable, ...]

    def __call__(self, frame: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        x = _check_frame(frame)
        rng = np.random.default_rng(0) if rng is None else rng
        for step in self.steps:
            x = step(x, rng)
        return np.asarray(np.clip(x, 0.0, 1.0), dtype=np.float32)


def parse_change(spec: str) -> PhotometricChange:
    """A :class:`PhotometricChange` from ``STEP[+STEP...]``, each ``NAME`` or ``NAME:VALUE`` of
    :data:`CHANGES` (``blur:S`` S > 0 px, ``gain:F`` F > 0, ``noise:S`` S >= 0, ``offset:B`` 0 < B < 1).

    Raises:
        ValueError: an unknown name, a missing, extra or out-of-range value.
    """
    steps: list[Callable] = []
    for part in spec.split("+"):
        name, _, value = part.strip().partition(":")
        if name not in CHANGES:
            raise ValueError(f"unknown change {name!r} in {spec!r}; choose from {sorted(CHANGES)}")
        takes_value, build = CHANGES[name]
        if not takes_value:
            if value:
                raise ValueError(f"change {name!r} takes no value, got {part!r}")
            steps.append(build)
            continue
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"change {name!r} needs a number, as {name}:1, got {part!r}") from None
        if not np.isfinite(v) or v < 0.0 or (v == 0.0 and name != "noise"):
            raise ValueError(f"change {name!r} needs a positive value, got {part!r}")
        if name == "offset" and v >= 1.0:
            raise ValueError(f"change 'offset' needs a black level below full scale (1), got {part!r}")
        steps.append(build(v))
    return PhotometricChange(spec, tuple(steps))
