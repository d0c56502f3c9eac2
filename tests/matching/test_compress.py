"""Low-rank compression of the matcher: exact where the outputs are low-rank, factored, and usable."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from coffee import Coffee
from coffee.matching import CoffeeGlue, LowRankLinear
from coffee.matching.compress import (
    calibration_inputs,
    compress_model,
    fit_low_rank,
    low_rank_targets,
    transformer_macs,
)
from coffee.model import CoffeeModel
from coffee.weights import load_weights, save_weights

DIM, IN, LAYERS, HEADS = 32, 16, 2, 4
SIZE = torch.tensor([80.0, 60.0])


def _matcher(**kwargs) -> CoffeeGlue:
    m = CoffeeGlue(DIM, LAYERS, HEADS, IN, **kwargs).double().eval()
    with torch.no_grad():
        for p in m.parameters():  # not kornia's zero biases: the factors must carry them
            p.add_(0.05 * torch.randn_like(p))
    return m


def _pair(n=40, m=33, seed=0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "kpts0": torch.rand(1, n, 2, generator=g, dtype=torch.float64) * (SIZE - 1),
        "kpts1": torch.rand(1, m, 2, generator=g, dtype=torch.float64) * (SIZE - 1),
        "desc0": torch.randn(1, n, IN, generator=g, dtype=torch.float64),
        "desc1": torch.randn(1, m, IN, generator=g, dtype=torch.float64),
        "image_size0": SIZE[None].double(),
        "image_size1": SIZE[None].double(),
    }


def _make_low_rank(matcher: CoffeeGlue, k: int) -> None:
    """Give every map :func:`fit_low_rank` fits a weight of rank ``k``: its outputs then span ``k`` dims."""
    with torch.no_grad():
        for name in low_rank_targets(matcher):
            w = matcher.get_submodule(name).weight
            u, s, vh = torch.linalg.svd(w, full_matrices=False)
            w.copy_(u[:, :k] @ torch.diag(s[:k]) @ vh[:k])


def _run(matcher: CoffeeGlue, pair: dict, grad: bool = False):
    with torch.set_grad_enabled(grad):
        return matcher(**pair)


def test_rank_above_every_output_width_is_the_original() -> None:
    m = _matcher()
    out = fit_low_rank(m, [_pair(seed=1)], 3 * DIM)
    assert out.low_rank == {} and out is not m
    want, got = _run(m, _pair(seed=2)), _run(out, _pair(seed=2))
    torch.testing.assert_close(got.log_assignment, want.log_assignment, atol=1e-12, rtol=1e-12)


def test_factored_maps_are_exact_where_the_outputs_are_low_rank() -> None:
    """Outputs in a k-dim affine subspace: rank k keeps them exactly, through the fused inference layers and
    through kornia's, while every map is stored as two factors."""
    m = _matcher(depth_confidence=-1, width_confidence=-1)
    _make_low_rank(m, 4)
    out = fit_low_rank(m, [_pair(seed=1), _pair(30, 50, seed=3)], 4)
    assert set(out.low_rank) == set(low_rank_targets(m)) and set(out.low_rank.values()) == {4}
    pair = _pair(seed=2)
    want = _run(m, pair)
    for grad in (False, True):  # fused layers, then kornia's (eval with gradients)
        got = _run(out, pair, grad)
        torch.testing.assert_close(got.log_assignment, want.log_assignment, atol=1e-9, rtol=1e-9)
        assert torch.equal(got.matches0, want.matches0)


def test_the_fused_layers_run_the_factors_as_kornia_does() -> None:
    """An approximate compression: the inference path (factors, folded projections) equals kornia's layers
    on the same compressed weights, and the original is left as it was."""
    m = _matcher(depth_confidence=-1, width_confidence=-1)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    out = fit_low_rank(m, [_pair(seed=1)], 5)
    pair = _pair(seed=2)
    fused, kornia = _run(out, pair), _run(out, pair, grad=True)
    torch.testing.assert_close(fused.log_assignment, kornia.log_assignment, atol=1e-9, rtol=1e-9)
    assert not torch.allclose(fused.log_assignment, _run(m, pair).log_assignment, atol=1e-3)
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in before.items())


def test_factors_have_the_rank_and_cost_fewer_multiply_adds() -> None:
    m = _matcher()
    r = 3
    out = fit_low_rank(m, [_pair(seed=1)], r)
    for name in low_rank_targets(m):
        original, new = m.get_submodule(name), out.get_submodule(name)
        assert isinstance(new, LowRankLinear) and new.rank == r
        assert new.down.weight.shape == (r, original.in_features)
        assert new.up.weight.shape == (original.out_features, r)
    assert isinstance(out.transformers[0].self_attn.out_proj, nn.Linear)  # folded at inference: kept
    d = DIM
    # Per layer as the fused layers run it: qkv, self ffn (folded 2d -> 2d, then 2d -> d), qk | v, cross ffn.
    per_layer = r * (d + 3 * d) + r * (4 * d) + r * (3 * d) + 2 * r * (2 * d) + r * (4 * d) + r * (3 * d)
    assert transformer_macs(out) == LAYERS * per_layer
    assert transformer_macs(m) == LAYERS * 17 * d * d
    assert transformer_macs(out) < transformer_macs(m) / 4


def test_a_rank_where_factors_cost_more_keeps_one_matrix() -> None:
    """rank 20 of a 32 x 32 map would cost 20 * 64 > 32 * 32 as factors: projected, one matrix."""
    m = _matcher()
    out = fit_low_rank(m, [_pair(seed=1)], 20)
    qk = out.transformers[0].cross_attn.to_qk
    assert isinstance(qk, nn.Linear) and "transformers.0.cross_attn.to_qk" not in out.low_rank
    assert torch.linalg.matrix_rank(qk.weight).item() == 20
    assert isinstance(out.transformers[0].self_attn.Wqkv, LowRankLinear)  # 20 * 128 < 96 * 32


@pytest.mark.parametrize("rank", [0, -3, 1.5, True, "64", None])
def test_bad_rank_raises(rank) -> None:
    with pytest.raises(ValueError, match="rank must be a whole number >= 1"):
        fit_low_rank(_matcher(), [_pair()], rank)


def test_bad_calibration_and_names_raise() -> None:
    with pytest.raises(ValueError, match="at least one calibration pair"):
        fit_low_rank(_matcher(), [], 4)
    with pytest.raises(ValueError, match="missing"):
        fit_low_rank(_matcher(), [{"kpts0": torch.zeros(1, 3, 2)}], 4)
    with pytest.raises(ValueError, match="rank must be"):
        LowRankLinear(4, 4, 0)
    with pytest.raises(ValueError, match="not a linear map"):
        CoffeeGlue(DIM, LAYERS, HEADS, IN, low_rank={"transformers.0.self_attn.nope": 4})


@pytest.fixture(scope="module")
def pair_samples(tmp_path_factory):
    from coffee.data import AsteroidPairs, make_tiny_split

    root = tmp_path_factory.mktemp("compress_pairs")
    make_tiny_split(root, "val", num_pairs=2, image_size=128, seed=1)
    ds = AsteroidPairs(root, "val")
    return [ds[0], ds[1]]


def test_compressed_model_round_trips_and_matches_through_coffee(pair_samples, tmp_path) -> None:
    """A model whose matcher's maps are rank 6 (random weights): compressed at 6, its weights file loads,
    and ``Coffee.match`` gives the original's matches."""
    torch.manual_seed(0)
    config = {
        "descriptor": {"descriptor_dim": 64, "block_widths": [8, 16, 32, 64], "decoder_widths": [32, 32, 32]},
        "matcher": {"descriptor_dim": DIM, "input_dim": 64, "n_layers": LAYERS, "num_heads": HEADS},
    }
    model = CoffeeModel.from_config({**config, "working_scale": None}).double().eval()
    _make_low_rank(model.matcher, 6)
    assert len(calibration_inputs(model, pair_samples[:1])[0]["kpts0"][0]) > 6
    small = compress_model(model, pair_samples[:1], 6)
    assert set(small.config["matcher"]["low_rank"]) == set(low_rank_targets(model.matcher))
    path = save_weights(small, tmp_path / "small.pt")
    loaded = load_weights(path).double()
    assert isinstance(loaded.matcher.transformers[1].cross_attn.ffn[0], LowRankLinear)
    s = pair_samples[1]
    frames = (s["image0"][0].numpy(), s["image1"][0].numpy(), s["K0"].numpy(), s["sun0"].numpy())
    results = []
    for m in (model, loaded):
        coffee = Coffee(m).eval()
        f0 = coffee.extract(frames[0], frames[2], frames[3])
        f1 = coffee.extract(frames[1], frames[2], s["sun1"].numpy())
        results.append(coffee.match(f0, f1))
    assert len(results[0]) > 0
    np.testing.assert_array_equal(results[1].pairs, results[0].pairs)
    np.testing.assert_allclose(results[1].probabilities, results[0].probabilities, atol=1e-8)


def test_export_writes_a_compressed_weights_file(pair_samples, tmp_path) -> None:
    from coffee.lit.export import export_weights

    config = {
        "descriptor": {"descriptor_dim": 64, "block_widths": [8, 16, 32, 64], "decoder_widths": [32, 32, 32]},
        "matcher": {"descriptor_dim": DIM, "input_dim": 64, "n_layers": LAYERS, "num_heads": HEADS},
        "working_scale": None,
    }
    src = save_weights(CoffeeModel.from_config(config), tmp_path / "src.pt")
    with pytest.raises(ValueError, match="calibration"):
        export_weights(src, tmp_path / "bad.pt", matcher_rank=4)
    out = export_weights(src, tmp_path / "r4.pt", matcher_rank=4, calibration=pair_samples[:1])
    loaded = Coffee.from_pretrained(out)
    assert set(loaded.matcher.low_rank) == set(low_rank_targets(CoffeeModel.from_config(config).matcher))
    assert transformer_macs(loaded.matcher) < transformer_macs(CoffeeModel.from_config(config).matcher) / 4
