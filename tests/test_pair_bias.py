"""The refiner's shadow context (a spin's pair rotation bias, docs/notes/2026-12-25-pair-rotation-bias.md):
what a cut patch keeps, that a refiner with a cut reads nothing farther down the light, and its config."""

from __future__ import annotations

import pytest
import torch

from coffee.matching.refine import MatchRefiner, light_patches, limit_shadow_context


def _image(seed: int = 0, H: int = 64, W: int = 64) -> torch.Tensor:
    return torch.rand(1, 1, H, W, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


@pytest.mark.parametrize("context", [0, 2, 5])
def test_cut_keeps_the_lit_side_and_repeats_the_last_column(context):
    P = torch.rand(3, 11, 11, dtype=torch.float64)
    cut = limit_shadow_context(P, context)
    last = 5 + context
    assert torch.equal(cut[..., : last + 1], P[..., : last + 1])
    assert torch.equal(cut[..., last:], P[..., last : last + 1].expand(-1, -1, 11 - last))
    assert limit_shadow_context(P, None) is P
    assert torch.equal(limit_shadow_context(P, 5), P)


def test_cut_refuses_bad_input():
    P = torch.zeros(2, 9, 9)
    for bad in (-1, 5, 1.5):
        with pytest.raises(ValueError, match="shadow_context"):
            limit_shadow_context(P, bad)
    with pytest.raises(ValueError, match="odd"):
        limit_shadow_context(torch.zeros(2, 8, 8), 1)
    with pytest.raises(ValueError, match="shadow_context"):
        MatchRefiner(radius=4, widths=(4,), hidden=8, shadow_context=5)


def test_refiner_with_a_cut_reads_nothing_farther_down_the_light():
    """Changing the frames more than ``shadow_context`` px down the light from both keypoints moves
    nothing; without a cut (the shipped default) it does."""
    torch.manual_seed(0)
    cut = MatchRefiner(radius=6, widths=(4, 4), hidden=8, shadow_context=2).double().eval()
    whole = MatchRefiner(radius=6, widths=(4, 4), hidden=8).double().eval()
    whole.load_state_dict(cut.state_dict())
    image0, image1 = _image(0), _image(1)
    p0 = torch.tensor([[30.0, 32.0], [20.5, 40.0]], dtype=torch.float64)
    p1 = p0 + torch.tensor([[0.6, -0.4], [0.3, 0.2]], dtype=torch.float64)
    d = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)  # light along +x
    # Far down the light (x beyond every point + a patch's reach after the moves) and nothing else.
    far0, far1 = image0.clone(), image1.clone()
    far0[..., 36:] = 1 - far0[..., 36:]
    far1[..., 40:] = 1 - far1[..., 40:]
    with torch.no_grad():
        a = cut.refine(image0, image1, p0, p1, d, d, iterations=1)
        b = cut.refine(far0, far1, p0, p1, d, d, iterations=1)
        c = whole.refine(image0, image1, p0, p1, d, d, iterations=1)
        e = whole.refine(far0, far1, p0, p1, d, d, iterations=1)
    assert torch.allclose(a, b, atol=0, rtol=0)
    assert not torch.allclose(c, e)
    assert cut.patches(image0, p0, d).shape == light_patches(image0, p0, d, 6).shape


def test_shadow_context_is_in_the_config():
    refiner = MatchRefiner(radius=4, widths=(4,), hidden=8, shadow_context=1)
    assert refiner.config["shadow_context"] == 1
    assert MatchRefiner(**refiner.config).shadow_context == 1
    assert MatchRefiner(radius=4, widths=(4,), hidden=8).config["shadow_context"] is None
