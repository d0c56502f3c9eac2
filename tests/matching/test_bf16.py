"""The matcher in bfloat16 (``TorchKernels(glue, torch.bfloat16)``, ``runtime="bf16"``): its attention
against PyTorch's, its output against float32's, the weights' copy, the runtime's choice; and the shipped
model's poses under the reduced-precision runtimes (bf16, int8) against float32's."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from coffee.matching import CoffeeGlue
from coffee.matching.glue import TorchKernels, _attention

DIM, LAYERS, HEADS = 64, 3, 4
SIZE = torch.tensor([[80.0, 60.0]])


def _inputs(n=40, m=33, seed=0):
    g = torch.Generator().manual_seed(seed)
    k0 = torch.rand(1, n, 2, generator=g) * (SIZE[0] - 1)
    k1 = torch.rand(1, m, 2, generator=g) * (SIZE[0] - 1)
    return k0, k1, torch.randn(1, n, DIM, generator=g), torch.randn(1, m, DIM, generator=g), SIZE, SIZE


def _glue(seed=0, **kw) -> CoffeeGlue:
    torch.manual_seed(seed)
    glue = CoffeeGlue(DIM, LAYERS, HEADS, DIM, **kw).eval()
    with torch.no_grad():
        for p in glue.parameters():  # away from the initial zeros, so that every map carries something
            p.add_(0.05 * torch.randn_like(p))
    return glue


@pytest.mark.parametrize("masked", [False, True])
def test_bfloat16_attention_equals_pytorchs(masked: bool) -> None:
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(2, HEADS, 30, 16, generator=g).bfloat16() for _ in range(3))
    keys = None
    if masked:
        keys = torch.ones(2, 1, 1, 30, dtype=torch.bool)
        keys[0, ..., 20:] = False
        keys[1] = False  # no real key: zeros, as the float path gives
    got = _attention(q, k, v, keys)
    assert got.dtype == torch.bfloat16
    want = F.scaled_dot_product_attention(q.double(), k.double(), v.double(), attn_mask=keys)
    want = want if keys is None else want.nan_to_num()
    torch.testing.assert_close(got.double(), want, atol=3e-2, rtol=3e-2)
    if masked:
        assert bool((got[1] == 0).all())


@pytest.mark.parametrize("adaptive", [False, True])
def test_bfloat16_matcher_agrees_with_float32(adaptive: bool) -> None:
    kw = {} if adaptive else {"depth_confidence": -1, "width_confidence": -1}
    glue = _glue(**kw)
    with torch.inference_mode():
        want = glue(*_inputs())
        glue.runtime = TorchKernels(glue, torch.bfloat16)
        got = glue(*_inputs())
    assert got.log_assignment.dtype == torch.float32  # the heads run in float32
    assert not torch.equal(got.log_assignment, want.log_assignment)  # it did run in bfloat16
    torch.testing.assert_close(got.log_assignment.exp(), want.log_assignment.exp(), atol=0.05, rtol=0)
    assert got.stop_layer == want.stop_layer


def test_bfloat16_weights_are_converted_once_and_follow_updates() -> None:
    glue = _glue()
    kernels = TorchKernels(glue, torch.bfloat16)
    glue.runtime = kernels
    with torch.inference_mode():
        before = glue(*_inputs()).log_assignment
        copies = [kernels._cast[i][1] for i in range(LAYERS)]
        glue(*_inputs())
    assert all(kernels._cast[i][1] is c for i, c in enumerate(copies))  # no new copy on the second call
    assert (
        copies[0]["qkv"][0][0].dtype == torch.bfloat16 and copies[0]["self_norm"][0].dtype == torch.bfloat16
    )
    with torch.no_grad():
        glue.transformers[0].self_attn.Wqkv.weight.mul_(3.0)  # an optimiser step, in place
        with torch.inference_mode():
            after = glue(*_inputs()).log_assignment
        glue.runtime = None
        want = glue(*_inputs()).log_assignment
    assert kernels._cast[0][1] is not copies[0]
    assert not torch.allclose(after, before, atol=1e-2)
    torch.testing.assert_close(after.exp(), want.exp(), atol=0.05, rtol=0)


def test_training_and_gradients_run_float32() -> None:
    glue = _glue(depth_confidence=-1, width_confidence=-1)
    glue.runtime = TorchKernels(glue, torch.bfloat16)
    k0, k1, d0, d1, s0, s1 = _inputs()
    d0.requires_grad_(True)
    out = glue(k0, k1, d0, d1, s0, s1)
    out.log_assignment[:, :-1, -1].sum().backward()
    assert d0.grad is not None and float(d0.grad.abs().sum()) > 0
    glue.runtime = None
    with torch.no_grad():
        torch.testing.assert_close(glue(k0, k1, d0, d1, s0, s1).log_assignment, out.log_assignment.detach())


def test_bad_dtype() -> None:
    with pytest.raises(ValueError, match="floating"):
        TorchKernels(_glue(), torch.int8)


def test_the_reduced_precision_runtimes_are_asked_for(tmp_path) -> None:
    """``runtime="auto"`` stays float32 on any CPU (int8 and bfloat16 let through wrong poses that float32
    declares not found); ``"bf16"`` converts the matcher and the refiner."""
    from coffee import Coffee

    weights = Coffee.from_pretrained(runtime="torch").save_pretrained(tmp_path / "mine.pt")  # not shipped
    assert Coffee.from_pretrained(weights).runtime == "torch"
    bf16 = Coffee.from_pretrained(weights, runtime="bf16")
    assert bf16.runtime == "bf16" and bf16.refiner.inference_dtype == torch.bfloat16
    assert isinstance(bf16.model.matcher.runtime, TorchKernels)
    with pytest.raises(ValueError, match="onnx_dir"):
        Coffee.from_pretrained(runtime="bf16", onnx_dir="somewhere")
    with pytest.raises(ValueError, match="runtime must be one of"):
        Coffee.from_pretrained(runtime="bfloat16")


@pytest.mark.slow
@pytest.mark.parametrize("runtime", ["bf16", "int8"])
def test_reduced_precision_relative_pose_agrees_with_float32(rendered_frames, runtime: str) -> None:
    """The shipped model under ``runtime="bf16"`` or ``"int8"`` on a rendered pair: most of float32's
    matches, and its pose within float32's uncertainty."""
    from coffee import Coffee
    from coffee.geometry.rotation import rotation_vector

    frames = rendered_frames
    want = Coffee.from_pretrained(runtime="torch").relative_pose(*frames)
    low = Coffee.from_pretrained(runtime=runtime)
    assert low.runtime == runtime
    got = low.relative_pose(*frames)
    assert want.ok and got.ok
    same = {tuple(p) for p in got.matches.tolist()} & {tuple(p) for p in want.matches.tolist()}
    assert len(same) >= 0.8 * len(want.matches), (len(same), len(want.matches))
    # The rounding moves a few matches, so the pose moves within its own uncertainty (about 1 degree a
    # side on this pair), not to float rounding: w = log(R_low R_float32^T) against float32's covariance.
    w = rotation_vector(got.R @ want.R.T)
    assert float(w @ np.linalg.solve(want.rotation_covariance, w)) < 11.34, w  # chi-square 3, 99 %


def test_the_refiner_runs_its_bfloat16_copy_without_gradients() -> None:
    from coffee.matching import MatchRefiner

    torch.manual_seed(0)
    refiner = MatchRefiner(radius=6, widths=(8, 16), hidden=16).eval()
    g = torch.Generator().manual_seed(2)
    p0, p1 = torch.rand(20, 13, 13, generator=g), torch.rand(20, 13, 13, generator=g)
    with torch.no_grad():
        want = refiner(p0, p1)
        refiner.inference_dtype = torch.bfloat16
        got = refiner(p0, p1)
    assert got.dtype == torch.float32 and not torch.equal(got, want)
    torch.testing.assert_close(got, want, atol=0.05 * refiner.max_offset, rtol=0)
    assert all(p.dtype == torch.float32 for p in refiner.parameters())  # the weights stay float32
    assert "_copy" not in "".join(refiner.state_dict())
    p0.requires_grad_(True)  # with gradients: float32, and they flow
    refiner(p0, p1).sum().backward()
    assert p0.grad is not None and float(p0.grad.abs().sum()) > 0
