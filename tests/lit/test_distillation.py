"""Distillation: a frozen teacher matcher's soft assignment as the target of the student's matcher."""

from __future__ import annotations

import pytest
import torch

from coffee.lit import CoffeeModule
from coffee.matching import GroundTruth, LowRankLinear, distillation_loss, lightglue_nll_loss
from coffee.matching.compress import low_rank_targets
from coffee.matching.glue import CoffeeGlue
from coffee.weights import convert_lightning_checkpoint, save_weights

DESCRIPTOR = {"descriptor_dim": 64, "block_widths": [8, 16, 32, 64], "decoder_widths": [32, 32, 32]}
MATCHER = {"descriptor_dim": 64, "input_dim": 64, "n_layers": 2, "num_heads": 4}
SMALL = {"detector": {"max_keypoints": 128}, "descriptor": DESCRIPTOR, "matcher": MATCHER, "augment": False}


def _batch(root, split: str, indices) -> dict[str, torch.Tensor]:
    from torch.utils.data import default_collate

    from coffee.data import AsteroidPairs

    data = AsteroidPairs(root, split=split)
    return default_collate([data[i] for i in indices])


def _certain_pair() -> tuple[GroundTruth, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ground truth with every real point matched or unmatched (padding ignored) and the teacher's one-hot
    log-assignment of it: probability 1 on the matched pairs and on the unmatched points' dustbins."""
    n, m = 6, 5
    mask0 = torch.ones(2, n, dtype=torch.bool)
    mask0[1, 4:] = False
    mask1 = torch.ones(2, m, dtype=torch.bool)
    m0, m1 = torch.full((2, n), -1), torch.full((2, m), -1)
    a = torch.zeros(2, n, m, dtype=torch.bool)
    for b, i, j in [(0, 0, 3), (0, 5, 1), (0, 2, 0), (1, 2, 2), (1, 3, 4)]:
        m0[b, i], m1[b, j], a[b, i, j] = j, i, True
    m0[~mask0] = -2  # padding: ignored by the NLL, masked for the teacher
    zeros = torch.zeros(2, n, 2), torch.zeros(2, m, 2), torch.zeros(2, n), torch.zeros(2, m)
    gt = GroundTruth(m0, m1, a, *zeros, m0 >= 0, m1 >= 0)
    never = torch.finfo(torch.float32).min / 4  # exp() is 0, and the sums stay finite
    hard = torch.full((2, n + 1, m + 1), never)
    hard[:, :-1, :-1] = torch.where(a, 0.0, never)
    hard[:, :-1, -1] = torch.where((m0 == -1) & mask0, 0.0, never)
    hard[:, -1, :-1] = torch.where(m1 == -1, 0.0, never)
    return gt, hard, mask0, mask1


def test_a_certain_teacher_teaches_lightglues_nll():
    gt, hard, mask0, mask1 = _certain_pair()
    torch.manual_seed(0)
    layers = [torch.log_softmax(torch.randn(2, 7, 6), -1) for _ in range(3)]
    got = distillation_loss(layers, hard, mask0, mask1)
    want = lightglue_nll_loss(layers, gt, mask0=mask0, mask1=mask1, confidence_weight=0.0)
    torch.testing.assert_close(got.per_sample, want.per_sample, rtol=0, atol=1e-6)
    torch.testing.assert_close(got.terms["distill_pos"], want.terms["nll_pos"], rtol=0, atol=1e-6)
    torch.testing.assert_close(got.terms["distill_neg"], want.terms["nll_neg"], rtol=0, atol=1e-6)


def test_distillation_loss_checks_its_inputs():
    _, hard, mask0, mask1 = _certain_pair()
    student = torch.log_softmax(torch.randn(2, 7, 6), -1)
    with pytest.raises(ValueError, match="differ"):
        distillation_loss(student, hard[:, :-1], mask0, mask1)
    with pytest.raises(ValueError, match="balancing"):
        distillation_loss(student, hard, mask0, mask1, balancing=1.5)
    with pytest.raises(ValueError, match="no log-assignment"):
        distillation_loss([], hard)


def test_the_teacher_teaches_a_low_rank_student_only(tiny_pairs_root, tmp_path):
    """The teacher's term trains the student's factors; the teacher gets no gradient, stays out of the
    optimiser and the trainable modules, keeps its weights and is not in the exported weights."""
    teacher_path = save_weights(CoffeeModule(**{**SMALL, "matcher": {**MATCHER, "n_layers": 3}}).model,
                                tmp_path / "teacher.pt")  # fmt: skip
    low_rank = {name: 8 for name in low_rank_targets(CoffeeGlue(**MATCHER))}
    student = {**SMALL, "matcher": {**MATCHER, "low_rank": low_rank}}
    # No pair has enough ground truth: the teacher's term is the whole loss.
    model = CoffeeModule(**student, min_gt_matches=10**6, teacher=str(teacher_path), distill_weight=1.0)
    model.train()
    assert not model.teacher.training and "teacher" not in model.trainable_modules()
    batch = _batch(tiny_pairs_root, "train", [0, 1])
    loss = model.training_step(batch, 0)
    pair = model.forward_pair(batch)
    assert pair.teacher is not None and pair.teacher.shape == pair.matches.log_assignment.shape
    torch.testing.assert_close(loss, distillation_loss(pair.matches, pair.teacher).total)
    optimizer = model.configure_optimizers()["optimizer"]
    optimised = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert not optimised & {id(p) for p in model.teacher.parameters()}
    before = {k: v.clone() for k, v in model.teacher.state_dict().items()}
    loss.backward()
    factors = [m for m in model.matcher.modules() if isinstance(m, LowRankLinear)]
    assert len(factors) == len(low_rank)
    assert all(f.down.weight.grad is not None and f.down.weight.grad.abs().sum() > 0 for f in factors)
    assert all(p.grad is None for p in model.teacher.parameters())
    optimizer.step()
    assert all(torch.equal(v, model.teacher.state_dict()[k]) for k, v in before.items())
    # Validation runs no teacher; a checkpoint keeps it for resuming, the exported weights do not.
    model.eval()
    assert model.forward_pair(batch).teacher is None and not model.teacher.training
    _, state = convert_lightning_checkpoint(
        {"state_dict": model.state_dict(), "hyper_parameters": model.hparams}
    )
    assert not any(k.startswith("teacher") for k in state) and any(k.startswith("matcher.") for k in state)


def test_bad_distillation_configs_are_refused(tmp_path):
    with pytest.raises(ValueError, match="needs a teacher"):
        CoffeeModule(**SMALL, distill_weight=1.0)
    with pytest.raises(ValueError, match="distill_weight must be >= 0"):
        CoffeeModule(**SMALL, teacher="reference", distill_weight=-1.0)
    narrow = {
        **SMALL,
        "descriptor": {**DESCRIPTOR, "descriptor_dim": 32},
        "matcher": {**MATCHER, "descriptor_dim": 32, "input_dim": 32},
    }
    other = save_weights(CoffeeModule(**narrow).model, tmp_path / "narrow.pt")
    with pytest.raises(ValueError, match="32-d"):
        CoffeeModule(**SMALL, teacher=str(other), distill_weight=1.0)
    with pytest.raises(FileNotFoundError):
        CoffeeModule(**SMALL, teacher=str(tmp_path / "missing.pt"), distill_weight=1.0)
