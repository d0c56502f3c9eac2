"""CoffeeModule: augmentation, candidate matches, gradients into the descriptor, and an overfit run."""

from __future__ import annotations

import functools
import math

import pytest
import torch

from coffee.data import AsteroidPairs
from coffee.lit import CoffeeModule, augment_keypoints, candidate_matches

DESCRIPTOR = {"descriptor_dim": 64, "block_widths": [8, 16, 32, 64], "decoder_widths": [32, 32, 32]}
SMALL = {
    "detector": {"max_keypoints": 128},
    "descriptor": DESCRIPTOR,
    "matcher": {"descriptor_dim": 64, "input_dim": 64, "n_layers": 2, "num_heads": 4},
    "min_gt_matches": 1,
}


def _batch(root, split: str, indices) -> dict[str, torch.Tensor]:
    from torch.utils.data import default_collate

    from coffee.data import AsteroidPairs

    data = AsteroidPairs(root, split=split)
    return default_collate([data[i] for i in indices])


# ---- augmentation ----------------------------------------------------------------------------------------


def test_augment_shared_similarity(dtype):
    """One similarity per pair, the same for both frames: pairwise distances scale by one factor."""
    g = torch.Generator().manual_seed(3)
    k0 = torch.rand(3, 20, 2, dtype=dtype) * 100
    k1 = torch.rand(3, 15, 2, dtype=dtype) * 100
    a0, a1 = augment_keypoints(k0, k1, (100, 100), scale=(0.5, 2.0), shift=0.2, rotation=math.pi, generator=g)
    assert a0.shape == k0.shape and a1.shape == k1.shape and a0.dtype == dtype
    both, moved = torch.cat([k0, k1], 1), torch.cat([a0, a1], 1)
    ratio = torch.cdist(moved, moved)[:, 0, 1:] / torch.cdist(both, both)[:, 0, 1:]
    assert torch.allclose(ratio, ratio[:, :1].expand_as(ratio), rtol=1e-4)
    assert not torch.allclose(a0, k0)
    # Identical keypoints in both frames stay identical: the relative geometry is untouched.
    b0, b1 = augment_keypoints(k0, k0.clone(), (100, 100), generator=g)
    assert torch.allclose(b0, b1)


def test_augment_identity_and_bad_input():
    k = torch.rand(2, 5, 2) * 50
    a0, a1 = augment_keypoints(k, k, (50, 50), scale=(1.0, 1.0), shift=0.0, rotation=0.0)
    assert torch.allclose(a0, k, atol=1e-5) and torch.allclose(a1, k, atol=1e-5)
    with pytest.raises(ValueError, match="scale"):
        augment_keypoints(k, k, (50, 50), scale=(0.0, 1.0))
    with pytest.raises(ValueError, match="kpts0"):
        augment_keypoints(k[0], k, (50, 50))
    with pytest.raises(ValueError, match="batch"):
        augment_keypoints(k, k[:1], (50, 50))


def test_candidate_matches_rowwise_best_and_masks():
    la = torch.full((1, 4, 4), -10.0)  # 3 x 3 keypoints + dustbins
    la[0, 0, 2], la[0, 1, 0], la[0, 2, 1] = -0.1, -0.5, -0.2
    j, s = candidate_matches(la)
    assert j.tolist() == [[2, 0, 1]]
    assert torch.allclose(s, torch.tensor([[math.exp(-0.1), math.exp(-0.5), math.exp(-0.2)]]))
    mask0 = torch.tensor([[True, True, False]])
    mask1 = torch.tensor([[True, True, False]])
    j, s = candidate_matches(la, mask0, mask1)
    assert j[0, 2] == -1 and s[0, 2] == 0 and j[0, 0] != 2


@pytest.mark.parametrize("values", [[], [float("nan")], [2.5], [1.0, float("nan"), 3.0, 4.0]])
def test_concatenated_pixel_errors(values):
    """Epochs with no, one or many matches (NaN = a batch without any) all reduce to a 1-D tensor."""
    from torchmetrics import CatMetric

    from coffee.lit.module import concatenated

    metric = CatMetric(nan_strategy="ignore")
    for v in values:
        metric.update(torch.tensor([v]))
    out = concatenated(metric)
    finite = [v for v in values if v == v]
    assert out.dim() == 1 and out.tolist() == finite


def test_bad_configuration_is_refused():
    from coffee.feature import SparseResNetDescriptor

    with pytest.raises(ValueError, match="optimizer"):
        CoffeeModule(**SMALL, optimizer="sgd")  # a name is not a target
    with pytest.raises(TypeError, match="lrr"):
        CoffeeModule(**SMALL, lrr=0.1)
    with pytest.raises(TypeError, match="lr"):  # the learning rate belongs to the optimizer target
        CoffeeModule(**SMALL, optimizer=functools.partial(torch.optim.SGD, lr=0.1), lr=0.1)
    # A layer is its class's keyword arguments: another class, or a built layer, cannot be stored.
    with pytest.raises(ValueError, match="ShadowKeypointDetector"):
        CoffeeModule(**{**SMALL, "detector": functools.partial(SparseResNetDescriptor)})
    with pytest.raises(ValueError, match="keyword arguments"):
        CoffeeModule(**{**SMALL, "descriptor": SparseResNetDescriptor(**DESCRIPTOR)})
    # An optimiser that a checkpoint could not name again.
    with pytest.raises(ValueError, match="cannot be imported"):
        CoffeeModule(**SMALL, optimizer=lambda params: torch.optim.SGD(params, lr=0.1))
    with pytest.raises(ValueError, match="cannot import"):
        CoffeeModule(**SMALL, optimizer={"_target_": "torch.optim.NoSuchOptimizer"})


def test_targets_become_plain_hyper_parameters():
    """Hydra's `_partial_: true` targets (functools.partial) are stored as plain dicts and called back."""
    from coffee.feature import ShadowKeypointDetector

    model = CoffeeModule(
        **{**SMALL, "detector": functools.partial(ShadowKeypointDetector, max_keypoints=96)},
        optimizer=functools.partial(torch.optim.AdamW, lr=3e-3, weight_decay=0.0),
        scheduler={"_target_": "torch.optim.lr_scheduler.StepLR", "_partial_": True, "step_size": 2},
    )
    h = model.hparams
    assert h.detector == {"max_keypoints": 96} and model.detector.max_keypoints == 96
    assert h.optimizer == {
        "_target_": "torch.optim.AdamW",
        "_partial_": True,
        "lr": 3e-3,
        "weight_decay": 0.0,
    }
    assert h.scheduler == {"_target_": "torch.optim.lr_scheduler.StepLR", "_partial_": True, "step_size": 2}
    out = model.configure_optimizers()
    opt, sched = out["optimizer"], out["lr_scheduler"]["scheduler"]
    assert type(opt) is torch.optim.AdamW and opt.defaults["lr"] == 3e-3 and opt.defaults["weight_decay"] == 0
    assert type(sched) is torch.optim.lr_scheduler.StepLR and sched.step_size == 2
    assert out["lr_scheduler"]["interval"] == "epoch"
    assert "lr_scheduler" not in CoffeeModule(**SMALL, scheduler=None).configure_optimizers()
    cosine = {"_target_": "torch.optim.lr_scheduler.CosineAnnealingLR", "_partial_": True, "T_max": 10}
    out = CoffeeModule(**SMALL, scheduler=cosine, scheduler_interval="step").configure_optimizers()
    assert out["lr_scheduler"]["interval"] == "step"
    with pytest.raises(ValueError, match="scheduler_interval"):
        CoffeeModule(**SMALL, scheduler_interval="batch")


def test_the_default_optimiser_is_the_papers():
    """Adam at 1e-5, decayed x0.95 per epoch."""
    model = CoffeeModule(**SMALL)
    assert model.hparams.optimizer == {
        "_target_": "torch.optim.Adam",
        "_partial_": True,
        "lr": 1e-5,
        "weight_decay": 0.0,
    }
    out = model.configure_optimizers()
    assert type(out["optimizer"]) is torch.optim.Adam and out["optimizer"].defaults["lr"] == 1e-5
    assert out["lr_scheduler"]["scheduler"].gamma == 0.95 and out["lr_scheduler"]["interval"] == "epoch"


# ---- the training step -------------------------------------------------------------------------------------


def test_gradient_reaches_descriptor_first_layer(tiny_pairs_root):
    """The matching loss of training_step back-propagates through the matcher into the descriptor's stem."""
    model = CoffeeModule(**SMALL)
    model.train()
    batch = _batch(tiny_pairs_root, "train", [0, 1])
    loss = model.training_step(batch, 0)
    assert loss.requires_grad and torch.isfinite(loss)
    loss.backward()
    first = next(p for p in model.descriptor.parameters() if p.requires_grad)
    assert first.grad is not None, "no gradient reached the descriptor's first layer"
    assert float(first.grad.abs().sum()) > 0
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_pairs_without_enough_ground_truth_get_zero_weight(tiny_pairs_root):
    model = CoffeeModule(**{**SMALL, "min_gt_matches": 10**6})
    model.train()
    batch = _batch(tiny_pairs_root, "train", [0, 1])
    loss = model.training_step(batch, 0)
    # Still part of the graph: under DDP every process must take part in the backward pass.
    assert float(loss.detach()) == 0.0 and loss.requires_grad


@pytest.mark.slow
def test_checkpoint_round_trip(tiny_pairs_root, tmp_path, quiet_trainer):
    """load_from_checkpoint rebuilds the same network from the saved plain hyper-parameters."""
    model = CoffeeModule(**SMALL)
    trainer = quiet_trainer(1)
    from coffee.lit.datamodule import AsteroidDataModule

    dm = AsteroidDataModule(root=tiny_pairs_root, image_size=128, batch_size=2, num_workers=0,
                            num_pairs={"train": 4, "val": 2}, generate_if_missing=False)  # fmt: skip
    trainer.fit(model, datamodule=dm)
    path = tmp_path / "m.ckpt"
    trainer.save_checkpoint(path)
    loaded = CoffeeModule.load_from_checkpoint(path, map_location="cpu")
    assert loaded.hparams.matcher == SMALL["matcher"]
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name


@pytest.mark.slow
def test_overfit_precision_climbs_far_above_chance(tiny_pairs_root):
    """60 steps on 4 pairs: precision at K of the row-wise best matches goes far above chance (1/M).

    K = min(100, number of ground-truth matches). Measured here: 0.0 before, about 0.97 after 30 steps.
    """
    from coffee.matching import metrics

    torch.manual_seed(0)
    model = CoffeeModule(
        detector={"max_keypoints": 128},
        descriptor=DESCRIPTOR,
        matcher={"descriptor_dim": 64, "input_dim": 64, "n_layers": 1, "num_heads": 4},
        optimizer=functools.partial(torch.optim.AdamW, lr=3e-3, weight_decay=0.0),
        scheduler=None,
        min_gt_matches=1,
        augment=False,
    )
    batch = _batch(tiny_pairs_root, "train", [0, 1, 2, 3])
    opt = model.configure_optimizers()["optimizer"]

    def precision() -> tuple[float, float]:
        model.eval()
        with torch.no_grad(), model.full_depth_matcher():
            pair = model.forward_pair(batch)
        la, gt = pair.matches.log_assignment, pair.ground_truth
        j, s = candidate_matches(la, pair.keypoints0.mask, pair.keypoints1.mask)
        hit = sel = 0
        chance = []
        for b in range(la.shape[0]):
            G = gt.assignment[b].numpy()
            i = torch.nonzero(j[b] >= 0).squeeze(-1)
            correct = metrics.match_correctness(G, torch.stack([i, j[b, i]], -1))
            k = min(100, int(G.sum()))
            p, n = metrics.precision_at_k(correct, s[b, i], max(k, 1))
            hit, sel = hit + p * n, sel + n
            chance.append(1.0 / max(int(pair.keypoints1.mask[b].sum()), 1))
        model.train()
        return hit / max(sel, 1), sum(chance) / len(chance)

    before, chance = precision()
    model.train()
    for _ in range(60):
        opt.zero_grad()
        loss = model.training_step(batch, 0)
        loss.backward()
        opt.step()
    after, _ = precision()
    assert after > max(20 * chance, 0.5), f"precision@K {before:.3f} -> {after:.3f}, chance {chance:.4f}"
    assert after > before


# ---- one model: the working scale, validation through the rule -------------------------------------------


def test_working_scale_is_measured_on_the_training_frames(tiny_pairs_root):
    model = CoffeeModule(**SMALL)
    assert model.hparams.working_scale == "auto" and model.model.working is None
    model.train()
    model.training_step(_batch(tiny_pairs_root, "train", [0, 1]), 0)
    scale = model.calibrate_working_scale()
    # 128 px frames whose body spans about half the reference's 133 px.
    assert scale.size == 128 and 40 < scale.extent < 100 and 0.5 < scale.peak <= 1
    assert model.hparams.working_scale == scale.config == model.model.config["working_scale"]
    fixed = CoffeeModule(**SMALL, working_scale=None)
    assert fixed.calibrate_working_scale() is None and fixed.hparams.working_scale is None
    with pytest.raises(ValueError, match="working_scale"):
        CoffeeModule(**SMALL, working_scale="reference")


def _twice_finer(root) -> dict:
    """The working scale of the tiny training frames, made 2 times finer (as the shipped model's)."""
    from coffee.geometry.working_frame import WorkingScale, calibrate_working_scale

    frames = [p[f"image{i}"] for p in AsteroidPairs(root, split="train") for i in (0, 1)]
    fields = {k: v for k, v in calibrate_working_scale(frames).items() if k in ("extent", "peak", "size")}
    return WorkingScale(**fields).scaled(2.0).config


def test_train_at_working_scale_sees_what_inference_sees(tiny_pairs_root):
    """Resampled training: the matcher gets inference's working-frame features, the loss trains the
    descriptor, and the ground truth still holds in the frames' own pixels."""
    from coffee.matching import ground_truth_matches

    scale = _twice_finer(tiny_pairs_root)
    model = CoffeeModule(**SMALL, working_scale=scale, train_at_working_scale=True).train()
    batch = _batch(tiny_pairs_root, "train", [0, 1])
    pair = model.forward_pair(batch, augment=False)
    assert pair.keypoints0.image_size[0].tolist() == [scale["size"]] * 2 == [256, 256]
    with torch.no_grad():
        inference = model.model.extract(batch["image0"], batch["K0"], batch["sun0"])
        other = model.model.extract(batch["image1"], batch["K1"], batch["sun1"])
    n = int(inference.mask[0].sum())
    assert n > 0 and int(pair.keypoints0.mask[0].sum()) == n
    torch.testing.assert_close(pair.keypoints0.keypoints[0, :n], inference.keypoints[0, :n])
    gt = ground_truth_matches(
        inference.image_keypoints, other.image_keypoints,
        batch["depth0"], batch["depth1"], batch["K0"], batch["K1"], batch["T_0to1"],
        mask0=inference.mask, mask1=other.mask, threshold=model.hparams.gt_threshold,
    )  # fmt: skip
    assert int((gt.matches0[0] >= 0).sum()) > 0
    torch.testing.assert_close(gt.matches0[0, :n], pair.ground_truth.matches0[0, :n])
    # Not the unresampled frames' keypoints: those number differently and lie in 128 px.
    plain = CoffeeModule(**SMALL, working_scale=scale).forward_pair(batch, augment=False)
    assert plain.keypoints0.image_size[0].tolist() == [128, 128]
    loss = model.training_step(batch, 0)
    loss.backward()
    first = next(p for p in model.descriptor.parameters() if p.requires_grad)
    assert torch.isfinite(loss) and float(first.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="train_at_working_scale needs a fixed working_scale"):
        CoffeeModule(**SMALL, train_at_working_scale=True).training_step(batch, 0)  # "auto": not measured
    with pytest.raises(ValueError, match="needs a working_scale"):
        CoffeeModule(**SMALL, working_scale=None, train_at_working_scale=True)


def test_validation_scores_the_shipped_rule(tiny_pairs_root):
    """val/precision counts the matches of the model's rule (what inference hands the pose solver)."""
    from coffee.model import MatchRule

    model = CoffeeModule(**SMALL, match_rule={"max_matches": 5})
    model.eval()
    batch = _batch(tiny_pairs_root, "val", [0, 1])
    with torch.no_grad():
        model.validation_step(batch, 0)
        with model.full_depth_matcher():
            pair = model.forward_pair(batch)
    selected = model.model.select_matches(pair.matches, pair.keypoints0, pair.keypoints1)
    assert model.model.match_rule == MatchRule(max_matches=5)
    assert float(model.val_pred.compute()) == sum(len(p) for p, _ in selected) <= 10


def test_frozen_descriptor_stays_as_it_was(tiny_pairs_root):
    """train_descriptor=False: an optimiser step moves the matcher only, and batch norm statistics stay,
    as built (Lightning calls no ``train()`` when a fit starts) and after ``train()``."""
    model = CoffeeModule(**SMALL, train_descriptor=False)
    assert not model.descriptor.training and model.matcher.training
    model.train()
    assert not model.descriptor.training and model.matcher.training
    model = CoffeeModule(**SMALL, train_descriptor=False)  # as a fit starts: no train()
    before = {k: v.clone() for k, v in model.descriptor.state_dict().items()}
    matcher_before = model.matcher.log_assignment[-1].final_proj.weight.clone()
    optimizer = model.configure_optimizers()["optimizer"]
    assert not any(p is q for group in optimizer.param_groups for p in group["params"]
                   for q in model.descriptor.parameters())  # fmt: skip
    loss = model.training_step(_batch(tiny_pairs_root, "train", [0, 1]), 0)
    loss.backward()
    optimizer.step()
    assert all(torch.equal(v, model.descriptor.state_dict()[k]) for k, v in before.items())
    assert not torch.equal(matcher_before, model.matcher.log_assignment[-1].final_proj.weight)
    # The default trains it, batch norm statistics included.
    trained = CoffeeModule(**SMALL)
    trained.train()
    assert trained.descriptor.training
    stats = {k: v.clone() for k, v in trained.descriptor.state_dict().items() if "running" in k}
    assert stats
    trained.training_step(_batch(tiny_pairs_root, "train", [0, 1]), 0)
    assert any(not torch.equal(v, trained.descriptor.state_dict()[k]) for k, v in stats.items())


def test_training_keypoint_budget_applies_to_training_steps_only(tiny_pairs_root):
    """train_max_keypoints: a training batch keeps the detector's best keypoints, validation all of them."""
    # Without the keypoint floor: these small frames fall short of it, and its second pass ranks by a score
    # whose order is not its selection's (the floor's own test covers a budget under the floor).
    small = {**SMALL, "detector": {**SMALL["detector"], "min_keypoints": 0}}
    model = CoffeeModule(**small, train_max_keypoints=8)
    full = CoffeeModule(**small)
    full.load_state_dict(model.state_dict())
    batch = _batch(tiny_pairs_root, "train", [0, 1])
    with torch.no_grad():
        train = model.forward_pair(batch, split="train")
        val = model.forward_pair(batch, split="val")
        reference = full.forward_pair(batch)
    assert model.detector.max_keypoints == SMALL["detector"]["max_keypoints"]  # restored after the batch
    n_train, n_full = train.keypoints0.mask.sum(1), reference.keypoints0.mask.sum(1)
    assert (n_train == torch.clamp(n_full, max=8)).all() and (n_full > 8).all()
    # The budget keeps the best keypoints (the detector ranks them): the first 8 of the full set.
    for b in range(2):
        k = int(n_train[b])
        assert torch.equal(train.keypoints0.keypoints[b, :k], reference.keypoints0.keypoints[b, :k])
    assert torch.equal(val.keypoints0.keypoints, reference.keypoints0.keypoints)  # validation: all
    assert train.ground_truth.assignment.shape[1] <= 9  # the ground truth of the kept keypoints
    with pytest.raises(ValueError, match="train_max_keypoints"):
        CoffeeModule(**SMALL, train_max_keypoints=0)
