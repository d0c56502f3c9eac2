"""Exporting a training checkpoint keeps exactly what inference needs, and refuses what is not one."""

from __future__ import annotations

import pytest
import torch

from coffee.lit import CoffeeModule
from coffee.lit.export import export_checkpoint

SMALL = {
    "detector": {"max_keypoints": 64},
    "descriptor": {"descriptor_dim": 32, "block_widths": [8, 8, 16, 32], "decoder_widths": [16, 16, 16]},
    "matcher": {"descriptor_dim": 32, "input_dim": 32, "n_layers": 1, "num_heads": 2},
    "min_gt_matches": 1,
}


@pytest.mark.slow
def test_export_round_trip(tiny_pairs_root, tmp_path, quiet_trainer):
    from torch.utils.data import DataLoader

    from coffee.data import AsteroidPairs
    from coffee.pipeline import Coffee

    model = CoffeeModule(**SMALL)
    trainer = quiet_trainer(2)
    trainer.fit(model, DataLoader(AsteroidPairs(tiny_pairs_root, "train"), batch_size=2))
    full = tmp_path / "full.ckpt"
    trainer.save_checkpoint(full)
    slim = export_checkpoint(full, tmp_path / "slim.ckpt", {"seed": 0})
    assert slim.stat().st_size < full.stat().st_size  # the optimiser's moments are gone
    assert "optimizer_states" not in torch.load(slim, weights_only=False)
    assert (tmp_path / "slim.json").read_text().strip() == '{\n  "seed": 0\n}'
    loaded = CoffeeModule.load_from_checkpoint(slim, map_location="cpu")
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    assert Coffee.from_pretrained(slim).matcher.n_layers == 1


def test_export_refuses_what_is_not_a_checkpoint(tmp_path):
    bad = tmp_path / "weights.pt"
    torch.save({"weights": torch.zeros(3)}, bad)
    with pytest.raises(ValueError, match="not a CoffeeModule checkpoint"):
        export_checkpoint(bad, tmp_path / "out.ckpt")
