"""Sparse 2-D convolutions in pure PyTorch (CPU and GPU, no compiled extension).

``SparseTensor`` holds integer sites (batch, y, x) and one feature row per site; the layers here take and
return SparseTensors. Submanifold convs keep the sites (Graham et al. 2018), strided convs and max pools
down-sample them to ``{floor(site / s)}``, transposed convs restore exactly the sites of the strided layer
they invert. Kernel maps are built once per coordinate set and checked whenever they are shared.
"""

from coffee.sparse.conv import (
    SparseConv2d,
    SparseConvTranspose2d,
    SubmanifoldConv2d,
    sparse_conv2d,
    sparse_conv_transpose2d,
    submanifold_conv2d,
)
from coffee.sparse.kernel_map import KernelMap, downsample, strided_kernel_map, submanifold_kernel_map
from coffee.sparse.norm import SparseBatchNorm, SparseInstanceNorm, sparse_batch_norm, sparse_instance_norm
from coffee.sparse.pool import SparseMaxPool2d, SparseReLU, sparse_max_pool2d, sparse_relu
from coffee.sparse.tensor import SparseTensor

__all__ = [
    "KernelMap",
    "SparseBatchNorm",
    "SparseConv2d",
    "SparseConvTranspose2d",
    "SparseInstanceNorm",
    "SparseMaxPool2d",
    "SparseReLU",
    "SparseTensor",
    "SubmanifoldConv2d",
    "downsample",
    "sparse_batch_norm",
    "sparse_conv2d",
    "sparse_conv_transpose2d",
    "sparse_instance_norm",
    "sparse_max_pool2d",
    "sparse_relu",
    "strided_kernel_map",
    "submanifold_conv2d",
    "submanifold_kernel_map",
]
