"""The COFFEE descriptor: a sparse submanifold ResNet over the shadow keypoints (paper, Feature Description).

Keypoints are quantised to pixel sites; the shadow size of each site is its one input channel. An encoder of
ResNet bottleneck blocks pools the sparse curve structure to stride 16, a decoder of transposed sparse convs
brings it back to exactly the input sites, and each keypoint reads the L2-normalised 256-d vector of its
site. Only the active sites are ever touched (about one pixel in 500), never the full image. With
``support="edges"`` the sites are every lit-to-dark edge site, not only the keypoints (the paper's "coordinate
locations of the negative edges"), and the keypoints read the vectors of theirs.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from coffee.checks import check_finite, check_shape
from coffee.feature.shadow import ShadowKeypoints
from coffee.sparse import (
    SparseBatchNorm,
    SparseConv2d,
    SparseConvTranspose2d,
    SparseInstanceNorm,
    SparseMaxPool2d,
    SparseTensor,
    SubmanifoldConv2d,
    sparse_relu,
)

__all__ = ["SparseBottleneck", "SparseResNetDescriptor", "keypoints_to_sparse"]

SUPPORTS = ("keypoints", "edges")
_CONVS = (SubmanifoldConv2d, SparseConv2d, SparseConvTranspose2d)


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return SparseBatchNorm(channels)
    if kind == "instance":
        return SparseInstanceNorm(channels)
    raise ValueError(f"norm must be 'batch' or 'instance', got {kind!r}")


class SparseBottleneck(nn.Module):
    """ResNet bottleneck on sparse sites: 1x1 reduce, 3x3 (strided when ``stride > 1``), 1x1 expand.

    The shortcut is the identity when shape and sites are kept, else a (strided) projection conv plus norm;
    the strided 3x3 and the strided shortcut land on the same coarse set ``{floor(site / stride)}``.

    Args:
        in_channels: input width.
        out_channels: output width (``expansion`` times the bottleneck width).
        stride: 1 (submanifold) or the down-sampling factor.
        expansion: out_channels / bottleneck width.
        norm: ``"batch"`` or ``"instance"``.
        shortcut_kernel: kernel of the strided projection shortcut (1 as in ResNet; 1x1 at stride 2 reads
            only the fine site at ``2 * o``, ``stride`` reads every child of ``o``).

    Shape:
        ``forward(x (N, in_channels)) -> (M, out_channels)``; M = N when ``stride == 1``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        expansion: int = 4,
        norm: str = "batch",
        shortcut_kernel: int = 1,
    ) -> None:
        super().__init__()
        if out_channels % expansion:
            raise ValueError(f"out_channels ({out_channels}) must be a multiple of expansion ({expansion})")
        planes = out_channels // expansion
        self.stride = int(stride)
        self.conv1 = SubmanifoldConv2d(in_channels, planes, 1, bias=False)
        self.norm1 = _norm(norm, planes)
        self.conv2 = (
            SubmanifoldConv2d(planes, planes, 3, bias=False)
            if stride == 1
            else SparseConv2d(planes, planes, 3, stride, bias=False)
        )
        self.norm2 = _norm(norm, planes)
        self.conv3 = SubmanifoldConv2d(planes, out_channels, 1, bias=False)
        self.norm3 = _norm(norm, out_channels)
        self.shortcut: nn.Module | None = None
        self.shortcut_norm: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.shortcut = (
                SubmanifoldConv2d(in_channels, out_channels, 1, bias=False)
                if stride == 1
                else SparseConv2d(in_channels, out_channels, shortcut_kernel, stride, bias=False)
            )
            self.shortcut_norm = _norm(norm, out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = sparse_relu(self.norm1(self.conv1(x)))
        out = sparse_relu(self.norm2(self.conv2(out)))
        out = self.norm3(self.conv3(out))
        skip = x if self.shortcut is None else self.shortcut_norm(self.shortcut(x))
        if skip.set_id != out.set_id:  # both paths must sit on one coordinate set, row for row
            raise RuntimeError("bottleneck shortcut and main path landed on different coordinate sets")
        return out.replace_feats(F.relu(out.feats + skip.feats))


def keypoints_to_sparse(
    keypoints: torch.Tensor,
    features: torch.Tensor,
    mask: torch.Tensor,
    image_size: tuple[int, int],
) -> tuple[SparseTensor, torch.Tensor, torch.Tensor]:
    """Quantise keypoints to pixel sites, one row per distinct site (features averaged).

    Args:
        keypoints: (B, N, 2) xy pixels, origin at the top-left pixel centre; rounded to the nearest pixel
            and clamped into the image.
        features: (B, N, C) per-keypoint features (already encoded).
        mask: (B, N) bool, False rows are ignored.
        image_size: (H, W).

    Returns:
        ``(sites, flat, inverse)``: the SparseTensor of distinct sites (sorted by (batch, y, x)), the
        ``b * N + n`` index of each valid keypoint and the row of its site in ``sites``.
    """
    height, width = image_size
    bsz, n = keypoints.shape[:2]
    b_idx, n_idx = mask.nonzero(as_tuple=True)
    xy = keypoints[b_idx, n_idx]
    check_finite(xy, "keypoints (valid rows)")
    x = xy[:, 0].round().long().clamp_(0, width - 1)
    y = xy[:, 1].round().long().clamp_(0, height - 1)
    keys, inverse = torch.unique((b_idx * height + y) * width + x, return_inverse=True)
    feats = features[b_idx, n_idx]
    count = torch.bincount(inverse, minlength=keys.numel()).to(feats.dtype)[:, None]
    site_feats = feats.new_zeros(keys.numel(), feats.shape[1]).index_add_(0, inverse, feats) / count.clamp(
        min=1
    )
    coords = torch.stack([keys // (height * width), (keys // width) % height, keys % width], dim=1)
    sites = SparseTensor(coords, site_feats, (height, width), batch_size=bsz, check=False)
    return sites, b_idx * n + n_idx, inverse


class SparseResNetDescriptor(nn.Module):
    """COFFEE's sparse submanifold ResNet descriptor.

    Default layout (the paper's; 17 sparse conv layers counted the ResNet way, i.e. along the main path,
    projection shortcuts not counted, as ResNet-50 counts 50):

    ====================  ===========================================================  =====  ======
    stage                 layers                                                       convs  stride
    ====================  ===========================================================  =====  ======
    stem                  3x3 submanifold conv in->8, norm, ReLU, 2x2 max pool            1      2
    bottleneck 1          1x1, 3x3, 1x1 (8-8-32), projection shortcut 1x1                3      2
    bottleneck 2          1x1, 3x3 stride 2, 1x1 (32-16-64), strided 1x1 shortcut        3      4
    bottleneck 3          1x1, 3x3 stride 2, 1x1 (64-32-128), strided 1x1 shortcut       3      8
    bottleneck 4          1x1, 3x3 stride 2, 1x1 (128-64-256), strided 1x1 shortcut      3     16
    decoder               four 3x3 stride-2 transposed convs 256-128-128-128-256,       4      1
                          norm + ReLU between them, each back onto the sites its
                          encoder stage started from
    total                 17 (plus 4 projection shortcuts: 21 convs in all)             17
    ====================  ===========================================================  =====  ======

    The authors' public code counts differently and reaches 17 too: three strided bottleneck blocks of
    three convs plus a strided 1x1 shortcut each (1 + 3 * 4 + 4 = 17 convs in all). Build it with
    ``SparseResNetDescriptor.authors_layout()``. :attr:`num_layers` gives the main-path count and
    :attr:`num_conv_layers` every conv.

    The last transposed conv has a bias and no norm or ReLU (a ReLU would confine the descriptors to the
    positive orthant); its output is L2-normalised per site.

    Args:
        in_channels: feature channels per keypoint (1: the shadow size).
        descriptor_dim: output width D.
        stem_width: stem conv width.
        block_widths: output width of each bottleneck block (multiples of ``expansion``).
        block_strides: stride of each block (1 or 2).
        decoder_widths: width of each transposed conv except the last, which is ``descriptor_dim``; one
            entry fewer than the number of down-sampling stages (stem pool + strided blocks).
        expansion: bottleneck expansion.
        norm: ``"batch"`` (paper) or ``"instance"``.
        stem_pool: 2x2 max pool after the stem.
        shortcut_kernel: kernel of the strided shortcuts (1, as the paper's ResNet blocks).
        feature_scale: raw features (shadow sizes in px) enter as ``atan(size / feature_scale)``.
        support: the sites the net convolves over: ``"keypoints"`` (the selected keypoints only) or
            ``"edges"`` (the paper's sparse representation: every lit-to-dark edge site with its shadow
            size, the continuous curves that the 2D non-max suppression of the keypoints breaks up;
            descriptors are still read at the keypoints). With ``"edges"`` the caller passes the sites as
            ``support`` (``ShadowKeypointDetector.edge_sites``; ``CoffeeModel`` does).
        max_support_sites: at most this many edge sites per frame, strongest first.

    Shape:
        ``forward(keypoints (B, N, 2), features (B, N) or (B, N, C), mask (B, N) | None, image_size (H, W),
        support | None) -> (B, N, D)``, unit rows in the keypoints' order, zero rows where ``mask`` is
        False.
    """

    def __init__(
        self,
        in_channels: int = 1,
        descriptor_dim: int = 256,
        stem_width: int = 8,
        block_widths: Sequence[int] = (32, 64, 128, 256),
        block_strides: Sequence[int] = (1, 2, 2, 2),
        decoder_widths: Sequence[int] = (128, 128, 128),
        expansion: int = 4,
        norm: str = "batch",
        stem_pool: bool = True,
        shortcut_kernel: int = 1,
        feature_scale: float = 1.0,
        support: str = "keypoints",
        max_support_sites: int = 4096,
    ) -> None:
        super().__init__()
        if support not in SUPPORTS:
            raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
        if max_support_sites < 1:
            raise ValueError(f"max_support_sites must be positive, got {max_support_sites}")
        if len(block_widths) != len(block_strides):
            raise ValueError(
                f"block_widths {block_widths} and block_strides {block_strides} differ in length"
            )
        if any(s not in (1, 2) for s in block_strides):
            raise ValueError(f"block_strides must be 1 or 2, got {block_strides}")
        stages = int(stem_pool) + sum(s == 2 for s in block_strides)
        if len(decoder_widths) != stages - 1:
            raise ValueError(
                f"{stages} down-sampling stages need {stages - 1} decoder_widths (the last transposed conv "
                f"outputs descriptor_dim), got {len(decoder_widths)}"
            )
        if feature_scale <= 0:
            raise ValueError(f"feature_scale must be positive, got {feature_scale}")
        # The constructor's arguments as plain values (:attr:`config`).
        self._config = {
            "in_channels": int(in_channels),
            "descriptor_dim": int(descriptor_dim),
            "stem_width": int(stem_width),
            "block_widths": [int(w) for w in block_widths],
            "block_strides": [int(s) for s in block_strides],
            "decoder_widths": [int(w) for w in decoder_widths],
            "expansion": int(expansion),
            "norm": norm,
            "stem_pool": bool(stem_pool),
            "shortcut_kernel": int(shortcut_kernel),
            "feature_scale": float(feature_scale),
            "support": support,
            "max_support_sites": int(max_support_sites),
        }
        self.in_channels = int(in_channels)
        self.descriptor_dim = int(descriptor_dim)
        self.feature_scale = float(feature_scale)
        self.support = support
        self.max_support_sites = int(max_support_sites)
        self.stem = SubmanifoldConv2d(in_channels, stem_width, 3, bias=False)
        self.stem_norm = _norm(norm, stem_width)
        self.stem_pool = SparseMaxPool2d(2, 2) if stem_pool else None
        blocks, width = [], stem_width
        for w, s in zip(block_widths, block_strides):
            blocks.append(SparseBottleneck(width, w, s, expansion, norm, shortcut_kernel))
            width = w
        self.blocks = nn.ModuleList(blocks)
        widths = [width, *decoder_widths, descriptor_dim]
        self.decoder = nn.ModuleList(SparseConvTranspose2d(a, b, 3, 2) for a, b in itertools.pairwise(widths))
        self.decoder_norms = nn.ModuleList(_norm(norm, w) for w in decoder_widths)
        if stages == 0:
            # No down-sampling: the "decoder" is one submanifold conv to the descriptor width.
            self.head = SubmanifoldConv2d(width, descriptor_dim, 3)
        else:
            self.head = None

    @classmethod
    def authors_layout(cls, **kwargs) -> SparseResNetDescriptor:
        """The authors' code: stem + pool, three strided blocks 32-64-128, four transposed convs to 256."""
        defaults = {
            "block_widths": (32, 64, 128),
            "block_strides": (2, 2, 2),
            "decoder_widths": (128, 128, 128),
        }
        return cls(**{**defaults, **kwargs})

    @property
    def config(self) -> dict:
        """The constructor's arguments as plain values."""
        return dict(self._config)

    @property
    def num_conv_layers(self) -> int:
        """Every sparse conv, projection shortcuts included."""
        return sum(isinstance(m, _CONVS) for m in self.modules())

    @property
    def num_layers(self) -> int:
        """Sparse convs along the main path (ResNet's count: projection shortcuts left out)."""
        shortcuts = sum(b.shortcut is not None for b in self.blocks)
        return self.num_conv_layers - shortcuts

    def forward_sparse(self, x: SparseTensor) -> SparseTensor:
        """The network on a SparseTensor of (already encoded) site features -> (N, D), not normalised."""
        targets = []
        h = sparse_relu(self.stem_norm(self.stem(x)))
        if self.stem_pool is not None:
            targets.append(h)
            h = self.stem_pool(h)
        for block in self.blocks:
            if block.stride > 1:
                targets.append(h)
            h = block(h)
        if self.head is not None:
            return self.head(h)
        for i, (up, target) in enumerate(zip(self.decoder, reversed(targets))):
            h = up(h, target)
            if i < len(self.decoder_norms):
                h = sparse_relu(self.decoder_norms[i](h))
        return h

    def forward(
        self,
        keypoints: torch.Tensor,
        features: torch.Tensor,
        mask: torch.Tensor | None,
        image_size: Sequence[int] | torch.Tensor,
        support: ShadowKeypoints | None = None,
    ) -> torch.Tensor:
        """Describe every keypoint.

        Args:
            keypoints: (B, N, 2) float xy pixels; quantised to the nearest pixel (clamped into the image).
                Keypoints on one pixel share that site and so its descriptor.
            features: (B, N) or (B, N, C) RAW features (shadow sizes in pixels); encoded here.
            mask: (B, N) bool, False = padding (zero output rows); None = all valid.
            image_size: (H, W) of the image the keypoints live in.
            support: the edge sites (B,M) of the same frames, when built with ``support="edges"``: convolved
                over with the keypoints (a keypoint on an edge site shares its row), never described.

        Returns:
            (B, N, D) L2-normalised descriptors in the keypoints' order.
        """
        check_shape(keypoints, ["B", "N", "2"], "keypoints")
        bsz, n = keypoints.shape[:2]
        if features.dim() == 2:
            features = features.unsqueeze(-1)
        check_shape(features, [str(bsz), str(n), str(self.in_channels)], "features")
        if mask is None:
            mask = torch.ones(bsz, n, dtype=torch.bool, device=keypoints.device)
        check_shape(mask, [str(bsz), str(n)], "mask")
        if mask.dtype != torch.bool:
            raise TypeError(f"mask must be bool, got {mask.dtype}")
        if (support is None) != (self.support == "keypoints"):
            raise ValueError(
                f"this descriptor's support is {self.support!r}: pass support (the frames' edge sites) "
                "exactly when it is 'edges'"
            )
        if support is not None:
            keypoints, features, mask = _with_support(keypoints, features, mask, support)
        size = (
            torch.as_tensor(image_size).flatten().tolist()
            if isinstance(image_size, torch.Tensor)
            else image_size
        )
        if len(size) != 2 or min(int(s) for s in size) <= 0:
            raise ValueError(f"image_size must be (H, W), two positive ints, got {image_size}")
        height, width = int(size[0]), int(size[1])
        encoded = torch.atan(features / self.feature_scale)
        sites, flat, inverse = keypoints_to_sparse(keypoints, encoded, mask, (height, width))
        desc = F.normalize(self.forward_sparse(sites).feats, dim=1)
        rows = keypoints.shape[1]  # n, plus the support's sites
        out = desc.new_zeros(bsz * rows, self.descriptor_dim)
        out.index_copy_(0, flat, desc.index_select(0, inverse))  # in place on fresh zeros: no clone
        return out.view(bsz, rows, self.descriptor_dim)[:, :n]


def _with_support(
    keypoints: torch.Tensor,
    features: torch.Tensor,
    mask: torch.Tensor,
    support: ShadowKeypoints,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The keypoints' rows followed by the support's: (B, N + M, ...) inputs of one sparse pass."""
    bsz = keypoints.shape[0]
    check_shape(support.keypoints, [str(bsz), "M", "2"], "support.keypoints")
    m = str(support.keypoints.shape[1])
    check_shape(support.shadow_size, [str(bsz), m], "support.shadow_size")
    check_shape(support.mask, [str(bsz), m], "support.mask")
    if features.shape[-1] != 1:
        raise ValueError(
            f"edge support carries shadow sizes only: features must have 1 channel, got {features.shape[-1]}"
        )
    keypoints = torch.cat([keypoints, support.keypoints.to(keypoints.dtype)], 1)
    features = torch.cat([features, support.shadow_size.to(features.dtype).unsqueeze(-1)], 1)
    mask = torch.cat([mask, support.mask], 1)
    return keypoints, features, mask
