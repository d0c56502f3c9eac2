"""Learned refinement of matches: where in frame 1 the surface point of a match's frame-0 keypoint lies.

COFFEE's keypoints sit on shadow-casting edges and are localised across the edge (along the light's ray),
not along it, and the edge itself shifts on the surface as the body turns under the sun. So the keypoint
the matcher pairs in frame 1 can lie a pixel or more from the true position of the frame-0 point, on the
right edge (``python -m coffee.bench bias --oracle 0.5 1 --ceiling`` measures what that costs the pose).
Both neighbourhoods show where along the edge the two keypoints sit. :class:`MatchRefiner` reads a patch
around each keypoint of a match, sampled in axes aligned with the light's image direction at that keypoint
(:func:`light_patches`: an orientation that turns with the camera and the sun, not with the image axes),
and regresses the offset from the frame-1 keypoint to the true position, in the frame-1 patch's axes and
bounded by ``max_offset``. It works in the model's working frame (the scale it was trained at), after the
matcher, before the pose solver; ``python -m coffee.lit.refiner`` trains it on a frozen model's matches
against the depth's ground truth. Not in the paper: a learned sub-keypoint refinement of the kind
Keypt2Subpx (Kim et al., 2024) adds to detector-based matchers.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from coffee.checks import check_finite, check_shape

__all__ = [
    "MatchRefiner",
    "from_light_axes",
    "light_patches",
    "limit_shadow_context",
    "move_confidence",
    "to_light_axes",
]


def light_patches(
    image: torch.Tensor, points: torch.Tensor, directions: torch.Tensor, radius: int, step: float = 1.0
) -> torch.Tensor:
    """Square patches around points, their first axis across the light and their second along it.

    Patch ``P[m, v, u]`` is the image (bilinear, zero outside) at ``points[m] + (u - radius) * step * d +
    (v - radius) * step * n`` with ``d = directions[m]`` (where light travels in the image) and ``n = (-d_y,
    d_x)``: the light runs left to right in every patch, whatever the camera and the sun.

    Args:
        image: (1,1,H,W) or (H,W) float frame.
        points: (M,2) xy pixels of the frame.
        directions: (M,2) unit image directions of the light at the points (``ShadowKeypoints.directions``).
        radius: patch half-size in samples; the patch is (2 radius + 1) samples a side.
        step: pixels between samples.

    Returns:
        (M,S,S) patches, S = 2 radius + 1.

    Raises:
        ValueError: bad shapes, non-finite points or directions, or a radius / step that is not positive.
    """
    if image.dim() == 2:
        image = image[None, None]
    check_shape(image, ["1", "1", "H", "W"], "image")
    check_shape(points, ["M", "2"], "points")
    check_shape(directions, [str(points.shape[0]), "2"], "directions")
    check_finite(points, "points")
    check_finite(directions, "directions")
    if int(radius) != radius or radius < 1 or not step > 0:
        raise ValueError(f"radius must be a positive integer and step positive, got {radius}, {step}")
    M, (H, W) = points.shape[0], image.shape[-2:]
    if M == 0:
        return image.new_zeros(0, 2 * radius + 1, 2 * radius + 1)
    d = directions.to(image.dtype)
    n = torch.stack([-d[:, 1], d[:, 0]], 1)
    t = torch.arange(-radius, radius + 1, device=image.device, dtype=image.dtype) * step
    # (M,S,S,2): row v runs across the light (n), column u along it (d).
    loc = (
        points.to(image.dtype)[:, None, None]
        + t[None, None, :, None] * d[:, None, None]
        + t[None, :, None, None] * n[:, None, None]
    )
    grid = torch.stack([loc[..., 0] * (2 / max(W - 1, 1)) - 1, loc[..., 1] * (2 / max(H - 1, 1)) - 1], -1)
    out = F.grid_sample(
        image.expand(M, -1, -1, -1), grid, mode="bilinear", padding_mode="zeros", align_corners=True
    )
    return out[:, 0]


def _check_shadow_context(shadow_context: int | None, radius: int) -> None:
    if shadow_context is not None and (
        int(shadow_context) != shadow_context or not 0 <= shadow_context <= radius
    ):
        raise ValueError(
            f"shadow_context must be a whole number in [0, {radius}] or None, got {shadow_context}"
        )


def limit_shadow_context(patches: torch.Tensor, shadow_context: int | None) -> torch.Tensor:
    """Light-aligned patches with the shadow side cut ``shadow_context`` samples past the keypoint.

    Column ``u = radius + shadow_context`` (the light runs left to right, the keypoint at the centre) is
    repeated to the patch's right edge, so that nothing farther down the light reaches a refiner: the
    shadow's far end and its sides, which slide over the surface as the body turns under a fixed sun
    (docs/notes/2026-12-25-pair-rotation-bias.md). The lit side and the casting edge are kept.

    Args:
        patches: (M,S,S) patches of :func:`light_patches`, S = 2 radius + 1 odd.
        shadow_context: samples past the centre column to keep, in [0, radius]; None: the patches as
            they are.

    Returns:
        (M,S,S) patches (a new tensor when cut).

    Raises:
        ValueError: patches that are not (M,S,S) with S odd, or ``shadow_context`` out of range.
    """
    check_shape(patches, ["M", "S", "S"], "patches")
    size = patches.shape[-1]
    if size % 2 != 1 or patches.shape[-2] != size:
        raise ValueError(f"patches must be square with an odd side, got {tuple(patches.shape[1:])}")
    if shadow_context is None:
        return patches
    radius = size // 2
    _check_shadow_context(shadow_context, radius)
    last = radius + int(shadow_context)
    if last == size - 1:
        return patches
    edge = patches[..., last : last + 1]
    return torch.cat([patches[..., : last + 1], edge.expand(*edge.shape[:-1], size - 1 - last)], -1)


def move_confidence(offsets: torch.Tensor, scale: float | None) -> torch.Tensor:
    """(M,2) image vectors a refinement moved matches by (working-frame pixels) -> (M,) confidences in
    (0, 1]: ``exp(-(|offset| / scale)^2)``, or ones when ``scale`` is None."""
    check_shape(offsets, ["M", "2"], "offsets")
    if scale is None:
        return offsets.new_ones(offsets.shape[0])
    return torch.exp(-((offsets.norm(dim=1) / scale) ** 2))


def to_light_axes(vectors: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """(M,2) image vectors -> their (along, across) components in the light's axes: ``d`` the (M,2) unit
    light directions, ``n = (-d_y, d_x)`` (the axes of :func:`light_patches`)."""
    d = directions.to(vectors.dtype)
    return torch.stack([(vectors * d).sum(1), vectors[:, 1] * d[:, 0] - vectors[:, 0] * d[:, 1]], 1)


def from_light_axes(offsets: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """(M,2) (along, across) components -> image vectors: the inverse of :func:`to_light_axes`."""
    d = directions.to(offsets.dtype)
    n = torch.stack([-d[:, 1], d[:, 0]], 1)
    return offsets[:, :1] * d + offsets[:, 1:] * n


class MatchRefiner(nn.Module):
    """Regress where a match's frame-0 point lies in frame 1, from the two keypoints' light-aligned patches.

    Each match's two patches (:func:`light_patches`, ``radius`` samples ``step`` px apart) are normalised
    together (zero mean, unit standard deviation: the working frame's gain varies), stacked with their
    difference, and go through a small strided CNN and two linear layers to an offset ``(along, across)``
    the frame-1 light direction, in pixels, each component bounded by ``max_offset`` (a tanh): a refinement
    moves a right match along its edge, it does not turn a wrong match into a right one.

    Args:
        radius: patch half-size in samples (patches are 2 radius + 1 a side).
        step: pixels between patch samples.
        widths: channels of the convolutions; every one after the first halves the resolution.
        hidden: width of the hidden linear layer.
        max_offset: bound of each offset component, pixels.
        iterations: :meth:`refine` applies the refiner this many times, each time from the position it
            moved to. Training fits one pass; ``python -m coffee.lit.refiner`` then writes the number of
            passes that brings the validation matches closest to the truth (the shipped refiner: 2).
        confidence_scale: how far (working-frame pixels) a refinement may move a match before it counts
            against the match: :meth:`confidence` is ``exp(-(|offset| / confidence_scale)^2)``. A match whose
            frame-1 keypoint needs a large correction is less often the keypoint that truly corresponds;
            ``Coffee`` multiplies the matcher's probabilities by it. None: no confidence (all ones). Chosen
            on validation sets by ``python -m coffee.eval.calibrate refiner-confidence``.
        shadow_context: samples past the keypoint along the light that :meth:`patches` keeps
            (:func:`limit_shadow_context`); None (default, what the shipped refiner was trained on): the
            whole patch. Cutting the shadow side takes about 40 % off the pair rotation bias on a steady
            spin (a body turning under a fixed sun: the shadows slide over the surface, and a refiner that
            aligns them follows them) at the cost of pose accuracy on random pairs for a refiner trained
            on whole patches (docs/notes/2026-12-25-pair-rotation-bias.md); training reads
            :meth:`patches` too, so a refiner can be trained with it.
    """

    def __init__(
        self,
        radius: int = 14,
        step: float = 1.0,
        widths: Sequence[int] = (32, 32, 64, 64),
        hidden: int = 128,
        max_offset: float = 4.0,
        iterations: int = 2,
        confidence_scale: float | None = None,
        shadow_context: int | None = None,
    ) -> None:
        super().__init__()
        if int(radius) != radius or radius < 1 or not step > 0 or not max_offset > 0:
            raise ValueError(
                f"radius must be a positive integer, step and max_offset positive; got {radius}, {step}, "
                f"{max_offset}"
            )
        if not widths or any(int(w) < 1 for w in widths) or int(hidden) < 1 or int(iterations) < 1:
            raise ValueError(
                f"widths, hidden and iterations must be positive, got {list(widths)}, {hidden}, {iterations}"
            )
        if confidence_scale is not None and not confidence_scale > 0:
            raise ValueError(f"confidence_scale must be positive or None, got {confidence_scale}")
        _check_shadow_context(shadow_context, radius)
        self.shadow_context = None if shadow_context is None else int(shadow_context)
        self.iterations = int(iterations)
        self.confidence_scale = None if confidence_scale is None else float(confidence_scale)
        self.radius, self.step, self.max_offset = int(radius), float(step), float(max_offset)
        self.widths, self.hidden = [int(w) for w in widths], int(hidden)
        layers: list[nn.Module] = []
        c = 3
        for i, w in enumerate(self.widths):
            layers += [nn.Conv2d(c, w, 3, stride=1 if i == 0 else 2, padding=1), nn.ReLU(inplace=True)]
            c = w
        self.features = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(4), nn.Flatten())
        self.head = nn.Sequential(
            nn.Linear(c * 16, self.hidden), nn.ReLU(inplace=True), nn.Linear(self.hidden, 2)
        )
        # Not part of the config: the dtype inference runs in on the CPU without gradients (a copy of the
        # network, made once), e.g. bfloat16 for Coffee.from_pretrained(runtime="bf16"); None: the weights'.
        self.inference_dtype: torch.dtype | None = None

    @property
    def config(self) -> dict[str, Any]:
        """The keyword arguments that rebuild this refiner."""
        return {
            "radius": self.radius,
            "step": self.step,
            "widths": list(self.widths),
            "hidden": self.hidden,
            "max_offset": self.max_offset,
            "iterations": self.iterations,
            "confidence_scale": self.confidence_scale,
            "shadow_context": self.shadow_context,
        }

    @property
    def patch_size(self) -> int:
        return 2 * self.radius + 1

    def forward(self, patches0: torch.Tensor, patches1: torch.Tensor) -> torch.Tensor:
        """(M,S,S) patches of the frame-0 and frame-1 keypoints -> (M,2) offsets (along, across) the frame-1
        light direction, pixels."""
        S = self.patch_size
        check_shape(patches0, ["M", str(S), str(S)], "patches0")
        check_shape(patches1, [str(patches0.shape[0]), str(S), str(S)], "patches1")
        if patches0.shape[0] == 0:
            return patches0.new_zeros(0, 2)
        x = torch.stack([patches0, patches1], 1)
        x = (x - x.mean((1, 2, 3), keepdim=True)) / (x.std((1, 2, 3), keepdim=True) + 1e-3)
        # Channels-last: oneDNN's convolutions on these small patches run about a quarter faster.
        x = torch.cat([x, x[:, 1:] - x[:, :1]], 1).contiguous(memory_format=torch.channels_last)
        features, head = self.features, self.head
        if self.inference_dtype is not None and not torch.is_grad_enabled() and x.device.type == "cpu":
            features, head = self._inference_copy()
            x = x.to(self.inference_dtype)
        return self.max_offset * torch.tanh(head(features(x)).to(patches0.dtype))

    def _inference_copy(self) -> tuple[nn.Module, nn.Module]:
        """The network in :attr:`inference_dtype`, made once (again after the weights change)."""
        key = (self.inference_dtype, *((p.data_ptr(), p._version) for p in self.parameters()))
        if getattr(self, "_copy_key", None) != key:
            with torch.no_grad():
                nets = copy.deepcopy(nn.ModuleList([self.features, self.head])).to(self.inference_dtype)
            self._copy, self._copy_key = (nets[0], nets[1]), key
        return self._copy

    def confidence(self, offsets: torch.Tensor) -> torch.Tensor:
        """:func:`move_confidence` at this refiner's ``confidence_scale``."""
        return move_confidence(offsets, self.confidence_scale)

    def patches(self, image: torch.Tensor, points: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """This refiner's :func:`light_patches` (its radius and step), cut to its ``shadow_context``."""
        patches = light_patches(image, points, directions, self.radius, self.step)
        return limit_shadow_context(patches, self.shadow_context)

    def refine(
        self,
        image0: torch.Tensor,
        image1: torch.Tensor,
        points0: torch.Tensor,
        points1: torch.Tensor,
        directions0: torch.Tensor,
        directions1: torch.Tensor,
        iterations: int | None = None,
    ) -> torch.Tensor:
        """The frame-1 positions of matches, moved by the predicted offsets (``iterations`` times).

        Args:
            image0, image1: (1,1,H,W) frames (the model's working frames).
            points0, points1: (M,2) xy pixels of the matched keypoints, ``points1[m]`` matched to
                ``points0[m]``.
            directions0, directions1: (M,2) unit light directions at them.
            iterations: passes to make; None: this refiner's :attr:`iterations`.

        Returns:
            (M,2) refined frame-1 positions.
        """
        p0 = self.patches(image0, points0, directions0)
        for _ in range(self.iterations if iterations is None else int(iterations)):
            # The frame-1 patch is read again where the last pass put the point, along the same light.
            offset = self(p0, self.patches(image1, points1, directions1)).to(points1.dtype)
            points1 = points1 + from_light_axes(offset, directions1)
        return points1
