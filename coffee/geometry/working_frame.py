"""The working frame: any camera's frame resampled to the scale and brightness the model was trained at.

The detector measures shadows in pixels, the descriptor encodes them in pixels and the matcher was trained
on 256 px frames where the body fills 0.55-0.85 of the height. A user's camera (512-2048 px, 8 or 16 bit,
a 10-60 degree field of view, the body small or large in the frame) breaks all three. So, before detection:

1. find the body (:func:`measure_body`): the bounding box of the pixels brighter than ``fraction`` times a
   robust maximum. Both are read on the image eroded by a 3x3 minimum, so that isolated hot pixels, stars
   and noise neither set the maximum nor stretch the box; the box grows back by the pixel the erosion took
   from each side.
2. crop a square around the box's centre and resample it (bilinear, antialiased when shrinking) to a
   ``size`` x ``size`` frame in which the body's extent is ``extent`` pixels;
3. scale the intensity so that the robust maximum becomes ``peak``.

The crop is a whole number ``c`` of input pixels starting at the integer pixel ``o``; the resampling
``F.interpolate(crop, (size, size), align_corners=False)`` then maps input pixel centres ``x`` to working
pixel centres ``u`` exactly as ``u = s (x - o + 1/2) - 1/2`` with ``s = size / c`` (pixel origin at the
top-left pixel's centre, docs/concepts.md). The intrinsics follow the same map, ``K' = A K``
with ``A = [[s, 0, s (1/2 - o_x) - 1/2], [0, s, s (1/2 - o_y) - 1/2], [0, 0, 1]]``, so that the sun's
vanishing point, and with it every shadow direction, is where it belongs in the working frame. Keypoints
found there go back to input pixels with the inverse map before the pose solver, which uses the caller's
own ``K``.

``extent`` and ``peak`` are measured on training frames with the same estimator (:class:`WorkingScaleMeter`:
``coffee.lit.CoffeeModule`` runs one over its first training epoch; :func:`calibrate_working_scale` over a
split), so that a frame of the training distribution is resampled by about 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from coffee.checks import as_tensor, check_finite, check_shape

__all__ = [
    "BodyMeasure",
    "NoBodyError",
    "WorkingFrame",
    "WorkingFrameSampler",
    "WorkingScale",
    "WorkingScaleMeter",
    "calibrate_working_scale",
    "measure_body",
    "to_working_frame",
]

# The erosion shrinks the lit region by one pixel on each side; its box grows back by as much.
_EROSION = 3


def _erode(image: torch.Tensor) -> torch.Tensor:
    """(B,1,H,W) 3x3 minimum filter; the border takes the minimum of its in-frame neighbours.

    Equal to ``-F.max_pool2d(-image, 3, 1, 1)``, as two separable passes of in-place ``torch.minimum`` with
    each neighbour: the pool runs 15-25x slower on a CPU (20 ms at 512 px, 300 ms at 2048 px on one core).
    """
    rows = image.clone()
    torch.minimum(rows[..., :, 1:], image[..., :, :-1], out=rows[..., :, 1:])
    torch.minimum(rows[..., :, :-1], image[..., :, 1:], out=rows[..., :, :-1])
    out = rows.clone()
    torch.minimum(out[..., 1:, :], rows[..., :-1, :], out=out[..., 1:, :])
    torch.minimum(out[..., :-1, :], rows[..., 1:, :], out=out[..., :-1, :])
    return out


class NoBodyError(ValueError):
    """The frame holds nothing bright enough to be the body (black, or a few stray pixels)."""


@dataclass(frozen=True)
class WorkingScale:
    """How a frame is brought to the model's working scale (the numbers come from the training frames).

    Attributes:
        extent: the body's extent in the working frame, in pixels (larger side of its bounding box).
        peak: the robust maximum brightness in the working frame, in [0, 1].
        size: side of the square working frame in pixels (the training frames' size).
        fraction: body pixels are brighter than ``fraction`` times the robust maximum.
        min_extent: a body smaller than this many input pixels counts as no body.
    """

    extent: float
    peak: float
    size: int = 256
    fraction: float = 0.15
    min_extent: float = 4.0

    def __post_init__(self) -> None:
        if not self.extent > 0 or not self.size >= 8:
            raise ValueError(f"working scale needs extent > 0 and size >= 8, got {self.extent}, {self.size}")
        if not 0 < self.peak <= 1 or not 0 < self.fraction < 1:
            raise ValueError(f"working scale needs peak in (0, 1] and fraction in (0, 1), got {self}")

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | WorkingScale | None) -> WorkingScale | None:
        """A ``WorkingScale`` from its dict (None stays None: no resampling)."""
        if config is None or isinstance(config, WorkingScale):
            return config
        return cls(**dict(config))

    @property
    def config(self) -> dict[str, Any]:
        return asdict(self)

    def scaled(self, factor: float) -> WorkingScale:
        """The same frame ``factor`` times finer: extent and size times ``factor`` (size rounded).

        A finer working frame puts more keypoints on each shadow edge, closer to their reprojections, than
        the training frames' scale; ``factor`` 2 doubles the resolution (the shipped model's choice).
        """
        if not factor > 0:
            raise ValueError(f"factor must be positive, got {factor}")
        size = max(8, round(self.size * factor))
        return WorkingScale(self.extent * size / self.size, self.peak, size, self.fraction, self.min_extent)


@dataclass
class BodyMeasure:
    """Where the body is in a batch of frames (input pixels).

    Attributes:
        robust_max: (B,) brightest value of the 3x3-eroded image.
        box: (B,4) ``x0, y0, x1, y1`` pixel centres of the body's bounding box, grown back by the erosion.
        extent: (B,) larger side of the box in pixels (``x1 - x0 + 1``, or the same along y).
        found: (B,) bool, False where no pixel is bright enough (a black frame).
    """

    robust_max: torch.Tensor
    box: torch.Tensor
    extent: torch.Tensor
    found: torch.Tensor

    @property
    def centre(self) -> torch.Tensor:
        """(B,2) xy centre of the box."""
        return 0.5 * (self.box[:, :2] + self.box[:, 2:])


def measure_body(image: torch.Tensor, fraction: float = 0.15) -> BodyMeasure:
    """The body's bounding box and robust maximum brightness in each frame.

    Args:
        image: (B,1,H,W) float image.
        fraction: body pixels are brighter than ``fraction`` times the robust maximum.

    Returns:
        A :class:`BodyMeasure`; its box is the whole frame where nothing was found.
    """
    check_shape(image, ["B", "1", "H", "W"], "image")
    if not image.is_floating_point():
        raise TypeError(f"image must be a float tensor, got {image.dtype}")
    b, _, h, w = image.shape
    eroded = _erode(image)
    robust_max = eroded.amax((1, 2, 3))
    mask = eroded[:, 0] > (fraction * robust_max)[:, None, None]
    rows, cols = mask.any(2), mask.any(1)  # (B,H), (B,W)
    found = (robust_max > 0) & rows.any(1)

    def span(hit: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        first = hit.to(torch.int8).argmax(1)
        last = n - 1 - hit.flip(1).to(torch.int8).argmax(1)
        grow = _EROSION // 2
        return (first - grow).clamp(min=0), (last + grow).clamp(max=n - 1)

    x0, x1 = span(cols, w)
    y0, y1 = span(rows, h)
    box = torch.stack([x0, y0, x1, y1], 1).to(image.dtype)
    whole = image.new_tensor([0, 0, w - 1, h - 1]).expand(b, 4)
    box = torch.where(found[:, None], box, whole)
    extent = torch.maximum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]) + 1
    return BodyMeasure(robust_max, box, extent, found)


@dataclass
class WorkingFrame:
    """The map between input pixels and working-frame pixels, per frame of a batch.

    ``u = scale (x - origin + 1/2) - 1/2`` along each axis; :meth:`identity` maps a frame used as it is.

    Attributes:
        scale: (B,) working pixels per input pixel.
        origin: (B,2) integer xy of the input pixel at the crop's top-left corner (may lie outside the frame).
        gain: (B,) factor applied to the intensity.
        image_size: (B,2) (W,H) of the input frame.
        size: (B,2) (W,H) of the working frame.
    """

    scale: torch.Tensor
    origin: torch.Tensor
    gain: torch.Tensor
    image_size: torch.Tensor
    size: torch.Tensor

    @classmethod
    def identity(cls, image: torch.Tensor) -> WorkingFrame:
        """The frame of an image used as it is: scale 1, no crop, gain 1."""
        b, (h, w) = image.shape[0], image.shape[-2:]
        size = image.new_tensor([w, h]).expand(b, 2)
        return cls(image.new_ones(b), image.new_zeros(b, 2), image.new_ones(b), size, size)

    def to_image(self, points: torch.Tensor) -> torch.Tensor:
        """(B,N,2) working-frame pixels -> input pixels."""
        s = self.scale.to(points.dtype)[:, None, None]
        return (points + 0.5) / s + self.origin.to(points.dtype)[:, None] - 0.5

    def to_working(self, points: torch.Tensor) -> torch.Tensor:
        """(B,N,2) input pixels -> working-frame pixels."""
        s = self.scale.to(points.dtype)[:, None, None]
        return s * (points - self.origin.to(points.dtype)[:, None] + 0.5) - 0.5

    def intrinsics(self, K: torch.Tensor) -> torch.Tensor:
        """(B,3,3) intrinsics of the input frames -> those of the working frames, ``A @ K``."""
        s = self.scale.to(K.dtype)
        A = torch.zeros_like(K)
        A[:, 0, 0], A[:, 1, 1], A[:, 2, 2] = s, s, 1.0
        A[:, :2, 2] = s[:, None] * (0.5 - self.origin.to(K.dtype)) - 0.5
        return A @ K


def _crop(image: torch.Tensor, x0: int, y0: int, side: int) -> torch.Tensor:
    """(1,H,W) -> (1,side,side) window at (x0, y0), zero (space) where it leaves the frame."""
    h, w = image.shape[-2:]
    inner = image[:, max(y0, 0) : min(y0 + side, h), max(x0, 0) : min(x0 + side, w)]
    pad = (max(-x0, 0), max(x0 + side - w, 0), max(-y0, 0), max(y0 + side - h, 0))
    return F.pad(inner, pad) if any(pad) else inner


def to_working_frame(
    image: torch.Tensor,
    K: torch.Tensor,
    scale: WorkingScale,
    factor: torch.Tensor | float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, WorkingFrame]:
    """Resample frames to the working scale and adjust their intrinsics.

    Args:
        image: (B,1,H,W) float frames in [0, 1].
        K: (B,3,3) their intrinsics.
        scale: the target :class:`WorkingScale`.
        factor: (B,) or one number, working pixels per input pixel to use instead of each frame's own
            ``scale.extent / extent`` (e.g. the other frame's of a pair); the crop stays centred on each
            frame's body.

    Returns:
        The (B,1,S,S) working frames (S = ``scale.size``), their (B,3,3) intrinsics and the
        :class:`WorkingFrame` that maps between the two.

    Raises:
        NoBodyError: a frame holds no body (nothing above ``fraction`` of its robust maximum, or a body
            smaller than ``scale.min_extent`` pixels).
    """
    check_shape(image, ["B", "1", "H", "W"], "image")
    check_shape(K, [str(image.shape[0]), "3", "3"], "K")
    check_finite(image, "image")
    body = measure_body(image, scale.fraction)
    for i in range(image.shape[0]):
        if not bool(body.found[i]):
            raise NoBodyError(
                f"no body in the frame: nothing brighter than {scale.fraction} x its robust maximum "
                f"({float(body.robust_max[i]):.3g}; a black frame?)"
            )
        if float(body.extent[i]) < scale.min_extent:
            raise NoBodyError(
                f"no body in the frame: the bright region spans {float(body.extent[i]):.0f} px, "
                f"fewer than {scale.min_extent:.0f}"
            )
    side = scale.size
    crops, scales, origins = [], [], []
    for i in range(image.shape[0]):
        # A whole number of input pixels per crop, so that the resampling map (and K') is exact.
        own = scale.extent / float(body.extent[i])
        want = own if factor is None else float(torch.as_tensor(factor).reshape(-1).expand(image.shape[0])[i])
        c = max(1, round(side / want))
        cx, cy = (float(v) for v in body.centre[i])
        x0, y0 = round(cx - (c - 1) / 2), round(cy - (c - 1) / 2)
        crop = _crop(image[i], x0, y0, c)[None]
        if c != side:
            crop = F.interpolate(crop, (side, side), mode="bilinear", align_corners=False, antialias=c > side)
        crops.append(crop)
        scales.append(side / c)
        origins.append((x0, y0))
    gain = scale.peak / body.robust_max
    working = (torch.cat(crops) * gain[:, None, None, None]).clamp(0.0, 1.0)
    b, (h, w) = image.shape[0], image.shape[-2:]
    frame = WorkingFrame(
        scale=image.new_tensor(scales),
        origin=image.new_tensor(origins),
        gain=gain,
        image_size=image.new_tensor([w, h]).expand(b, 2),
        size=image.new_tensor([side, side]).expand(b, 2),
    )
    return working, frame.intrinsics(K), frame


class WorkingFrameSampler(nn.Module):
    """Module twin of :func:`to_working_frame`, holding its :class:`WorkingScale`."""

    def __init__(self, scale: WorkingScale) -> None:
        super().__init__()
        self.scale = scale

    def forward(
        self, image: torch.Tensor, K: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, WorkingFrame]:
        """See :func:`to_working_frame`."""
        return to_working_frame(image, K, self.scale)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.scale.config.items())


class WorkingScaleMeter:
    """Accumulates :func:`measure_body` over training frames; :meth:`compute` gives their working scale.

    ``extent`` and ``peak`` are the medians over the frames, so that the typical training frame is
    resampled by 1 and the spread of the training distribution stays around it.

    Args:
        fraction: the estimator's threshold (see :func:`measure_body`).
        max_frames: frames kept (the first ones; the medians settle long before).
    """

    def __init__(self, fraction: float = 0.15, max_frames: int = 4096) -> None:
        self.fraction, self.max_frames = float(fraction), int(max_frames)
        self.extents: list[float] = []
        self.peaks: list[float] = []
        self.size = 0

    def __len__(self) -> int:
        return len(self.extents)

    @torch.no_grad()
    def update(self, image: torch.Tensor) -> None:
        """Measure a (B,1,H,W) batch of frames (those without a body are left out)."""
        if len(self) >= self.max_frames:
            return
        body = measure_body(image.detach(), self.fraction)
        keep = body.found
        self.extents += body.extent[keep].tolist()
        self.peaks += body.robust_max[keep].tolist()
        self.size = max(self.size, *image.shape[-2:])

    def compute(self, size: int | None = None) -> dict[str, Any]:
        """The :class:`WorkingScale` fields (``extent``, ``peak``, ``size``, ``fraction``) and, for the
        record, ``extent_quantiles`` / ``peak_quantiles`` (5, 25, 50, 75, 95 %) and ``num_frames``.

        Args:
            size: working frame side; None takes the frames' larger side.
        """
        if not self.extents:
            raise ValueError("no frame with a body to calibrate on")
        q = torch.tensor([0.05, 0.25, 0.5, 0.75, 0.95], dtype=torch.float64)
        e = torch.tensor(self.extents, dtype=torch.float64)
        p = torch.tensor(self.peaks, dtype=torch.float64)
        return {
            "extent": round(float(e.median()), 1),
            "peak": round(float(p.median()), 3),
            "size": int(size if size is not None else self.size),
            "fraction": self.fraction,
            "extent_quantiles": [round(float(v), 1) for v in torch.quantile(e, q)],
            "peak_quantiles": [round(float(v), 3) for v in torch.quantile(p, q)],
            "num_frames": len(self),
        }

    def working_scale(self) -> WorkingScale:
        """:meth:`compute` as a :class:`WorkingScale`."""
        cal = self.compute()
        return WorkingScale(cal["extent"], cal["peak"], cal["size"], cal["fraction"])


def calibrate_working_scale(
    images: Iterable[torch.Tensor], fraction: float = 0.15, size: int | None = None
) -> dict[str, Any]:
    """Measure a working scale on training frames, with the estimator :func:`to_working_frame` uses.

    Args:
        images: frames (H,W), (1,H,W) or (1,1,H,W) of the training distribution, one at a time.
        fraction: the estimator's threshold (see :func:`measure_body`).
        size: working frame side; None takes the frames' larger side.

    Returns:
        :meth:`WorkingScaleMeter.compute` over the frames.
    """
    meter = WorkingScaleMeter(fraction, max_frames=2**62)
    for img in images:
        img = as_tensor(img, torch.float64)
        meter.update(img.reshape(1, 1, *img.shape[-2:]))
    return meter.compute(size)
