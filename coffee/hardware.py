"""What this CPU multiplies fast, for ``Coffee.from_pretrained(runtime="auto")`` to choose a runtime by.

Each probe reads the CPU's feature flags once (PyTorch's cpuinfo), so that the choice is made at load and
``Coffee.runtime`` can say which one was taken.
"""

from __future__ import annotations

import functools

import torch

__all__ = ["cpu_multiplies_bfloat16", "cpu_multiplies_int8"]


@functools.cache
def cpu_multiplies_bfloat16() -> bool:
    """Whether the CPU has bfloat16 matrix instructions (AVX-512 BF16 or AMX), which make the matcher in
    bfloat16 (``runtime="bf16"``) faster than in float32; without them PyTorch emulates bfloat16, slower
    than float32."""
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


@functools.cache
def cpu_multiplies_int8() -> bool:
    """Whether the CPU has int8 dot-product instructions (AVX-512 VNNI), with which ONNX Runtime's int8
    products (``runtime="int8"``) beat its float32 ones; with AVX2 alone they do not."""
    return bool(torch.cpu._is_vnni_supported())
