"""coffee.onnx: the matcher's and refiner's graphs under ONNX Runtime give PyTorch's outputs, and a folder
runs only with the weights it was exported from."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from coffee import Coffee
from coffee.matching import CoffeeGlue, MatchRefiner
from coffee.onnx import (
    MANIFEST,
    OnnxMatcherKernels,
    OnnxMatchRefiner,
    export_onnx,
    matcher_digest,
    onnx_folder,
    read_manifest,
    refiner_digest,
    use_onnx,
)

pytest.importorskip("onnxruntime")

# float32 on both sides; the graphs fold the layers' output projections, so the rounding differs.
ATOL = 1e-4


def _glue() -> CoffeeGlue:
    torch.manual_seed(0)
    return CoffeeGlue(descriptor_dim=32, n_layers=3, num_heads=2, input_dim=16).eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    glue, refiner = _glue(), MatchRefiner(radius=4, widths=(8, 8), hidden=16).eval()
    out = export_onnx(glue, tmp_path_factory.mktemp("onnx") / "tiny", refiner)
    return glue, refiner, out


def _inputs(n: int, m: int, b: int = 1, d: int = 16, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    k0, k1 = torch.rand(b, n, 2, generator=g) * 256, torch.rand(b, m, 2, generator=g) * 256
    x0 = torch.nn.functional.normalize(torch.randn(b, n, d, generator=g), dim=-1)
    x1 = torch.nn.functional.normalize(torch.randn(b, m, d, generator=g), dim=-1)
    return k0, k1, x0, x1, torch.tensor([256.0, 256.0]), torch.tensor([256.0, 256.0])


def _onnx_twin(glue: CoffeeGlue, folder) -> CoffeeGlue:
    twin = _glue()
    twin.load_state_dict(glue.state_dict())
    twin.depth_confidence, twin.width_confidence = glue.depth_confidence, glue.width_confidence
    twin.runtime = OnnxMatcherKernels(folder, threads=1)
    return twin


def test_the_export_writes_every_graph_and_a_manifest(exported):
    glue, _, folder = exported
    manifest = read_manifest(folder)
    names = {"encoder", "refiner"} | {f"{k}{i}" for k in ("layer", "assignment") for i in range(3)}
    assert set(manifest["files"]) == names
    assert all((folder / entry["file"]).is_file() for entry in manifest["files"].values())
    assert manifest["matcher"]["n_layers"] == glue.n_layers and manifest["opset"] == 18
    # The last layer has no confidence head: its graph gives the descriptors only.
    assert manifest["files"]["layer2"]["outputs"] == ["desc0_out", "desc1_out"]
    assert len(manifest["files"]["layer0"]["outputs"]) == 6


@pytest.mark.parametrize("n, m", [(40, 37), (1, 5), (3, 1), (200, 150)])
def test_the_onnx_matcher_at_full_depth_is_the_torch_one(exported, n, m):
    glue, _, folder = exported
    glue.depth_confidence, glue.width_confidence = -1.0, -1.0
    twin = _onnx_twin(glue, folder)
    with torch.inference_mode():
        want, got = glue(*_inputs(n, m)), twin(*_inputs(n, m))
    assert got.log_assignment.shape == (1, n + 1, m + 1)
    torch.testing.assert_close(got.log_assignment, want.log_assignment, atol=ATOL, rtol=0)
    assert torch.equal(got.matches0, want.matches0) and got.stop_layer == want.stop_layer == 3


@pytest.mark.parametrize("stop", [False, True], ids=["pruning", "early-stop"])
def test_early_stopping_and_pruning_follow_the_same_control_flow(exported, stop):
    glue, _, folder = exported
    # Thresholds this random matcher crosses: points pruned by matchability alone (no early stopping), or
    # every token confident after the first layer.
    glue.depth_confidence, glue.width_confidence = (0.5 if stop else -1.0), 0.6
    thresholds = glue.confidence_thresholds.clone()
    if stop:
        glue.confidence_thresholds.fill_(0.0)
    twin = _onnx_twin(glue, folder)
    twin.confidence_thresholds.copy_(glue.confidence_thresholds)
    with torch.inference_mode():
        want, got = glue(*_inputs(60, 50)), twin(*_inputs(60, 50))
    glue.confidence_thresholds.copy_(thresholds)
    assert got.stop_layer == want.stop_layer == (1 if stop else 3)
    pruned = int((want.log_assignment[0, :-1, -1] == 0).sum())
    assert stop or pruned > 5  # a pruned point's dustbin entry is log 1
    torch.testing.assert_close(got.log_assignment, want.log_assignment, atol=ATOL, rtol=0)
    assert torch.equal(got.matches0, want.matches0)


def test_a_padded_batch_runs_pair_by_pair(exported):
    glue, _, folder = exported
    glue.depth_confidence, glue.width_confidence = -1.0, -1.0
    twin = _onnx_twin(glue, folder)
    k0, k1, x0, x1, s0, s1 = _inputs(30, 25, b=2)
    mask0 = torch.ones(2, 30, dtype=torch.bool)
    mask0[1, 20:] = False
    mask1 = torch.ones(2, 25, dtype=torch.bool)
    mask1[0, 18:] = False
    with torch.inference_mode():
        want = glue(k0, k1, x0, x1, s0, s1, mask0, mask1)
        got = twin(k0, k1, x0, x1, s0, s1, mask0, mask1)
    real = torch.zeros(2, 31, 26, dtype=torch.bool)
    real[:, :-1, :-1] = mask0[:, :, None] & mask1[:, None, :]
    torch.testing.assert_close(got.log_assignment[real], want.log_assignment[real], atol=ATOL, rtol=0)
    assert torch.equal(got.matches0, want.matches0)


def test_training_and_gradients_never_use_the_runtime(exported):
    glue, _, folder = exported
    twin = _onnx_twin(glue, folder)
    k0, k1, x0, x1, s0, s1 = _inputs(20, 20)
    x0.requires_grad_(True)
    out = twin(k0, k1, x0, x1, s0, s1)  # eval mode, gradients on: PyTorch
    out.log_assignment[0, :-1, :-1].logsumexp(-1).sum().backward()
    assert x0.grad is not None and x0.grad.abs().sum() > 0
    twin.train()
    assert twin(k0, k1, x0, x1, s0, s1).layer_log_assignments  # deep supervision, in PyTorch


def test_the_onnx_refiner_is_the_torch_one(exported):
    _, refiner, folder = exported
    twin = OnnxMatchRefiner(refiner, folder, threads=1)
    g = torch.Generator().manual_seed(2)
    p0, p1 = torch.rand(33, 9, 9, generator=g), torch.rand(33, 9, 9, generator=g)
    with torch.inference_mode():
        torch.testing.assert_close(twin(p0, p1), refiner(p0, p1), atol=ATOL, rtol=0)
        assert twin(p0[:0], p1[:0]).shape == (0, 2)
        with pytest.raises(ValueError, match="patches1"):
            twin(p0, p1[:, :8])
    assert twin.config == refiner.config


def test_a_folder_of_other_weights_is_refused(exported, tmp_path):
    _, refiner, folder = exported
    other = _glue()
    with torch.no_grad():
        other.transformers[1].self_attn.Wqkv.weight.add_(1e-3)
    coffee = Coffee.__new__(Coffee)  # only model.matcher and refiner are read
    torch.nn.Module.__init__(coffee)
    coffee.model = torch.nn.Module()
    coffee.model.matcher, coffee.refiner = other, refiner
    with pytest.raises(ValueError, match="matcher digest"):
        use_onnx(coffee, folder)
    with pytest.raises(ValueError, match="does not fit"):
        onnx_folder(coffee, folder)


def test_a_broken_folder_says_so(exported, tmp_path):
    _, _, folder = exported
    with pytest.raises(FileNotFoundError, match=r"python -m coffee\.export onnx"):
        read_manifest(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    (broken / "layer1.onnx").unlink()
    with pytest.raises(FileNotFoundError, match=r"layer1\.onnx is missing"):
        OnnxMatcherKernels(broken)
    (broken / MANIFEST).write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_manifest(broken)
    (broken / MANIFEST).write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a coffee ONNX manifest"):
        read_manifest(broken)


def test_an_int8_export_quantizes_the_layers_and_stays_close(exported, tmp_path):
    import onnx

    glue, refiner, float_folder = exported
    folder = export_onnx(glue, tmp_path / "int8", refiner, quantize="int8")
    assert read_manifest(folder)["quantize"] == "int8" and read_manifest(float_folder)["quantize"] is None
    ops = {n.op_type for n in onnx.load(str(folder / "layer0.onnx")).graph.node}
    assert "MatMulInteger" in ops and "DynamicQuantizeLinear" in ops  # the products run in int8
    assert "MatMulInteger" not in {n.op_type for n in onnx.load(str(folder / "refiner.onnx")).graph.node}
    twin = _onnx_twin(glue, folder)
    assert twin.runtime.quantize == "int8"
    with torch.inference_mode():
        want, got = glue(*_inputs(40, 35)), twin(*_inputs(40, 35))
    assert not torch.allclose(got.log_assignment, want.log_assignment, atol=ATOL)  # it did quantize
    torch.testing.assert_close(got.log_assignment.exp(), want.log_assignment.exp(), atol=0.1, rtol=0)
    # A folder is found for the quantization asked for only.
    coffee = Coffee.__new__(Coffee)
    torch.nn.Module.__init__(coffee)
    coffee.model = torch.nn.Module()
    coffee.model.matcher, coffee.refiner = glue, refiner
    assert onnx_folder(coffee, folder, quantize="int8") == folder
    with pytest.raises(ValueError, match="quantization is int8, not None"):
        onnx_folder(coffee, folder)
    with pytest.raises(ValueError, match="quantization is None, not int8"):
        onnx_folder(coffee, float_folder, quantize="int8")
    use_onnx(coffee, folder)  # the folder's own quantization
    assert coffee.model.matcher.runtime.quantize == "int8"
    with pytest.raises(ValueError, match="quantize must be"):
        export_onnx(glue, tmp_path / "int4", refiner, quantize="int4")


def test_from_pretrained_checks_its_runtime_arguments():
    with pytest.raises(ValueError, match="runtime must be"):
        Coffee.from_pretrained(runtime="tensorrt")
    with pytest.raises(ValueError, match="onnx_dir is for"):
        Coffee.from_pretrained(runtime="torch", onnx_dir="somewhere")


@pytest.mark.slow
def test_the_shipped_model_under_onnx_gives_the_same_pose(rendered_frames, onnx_cache):
    """``Coffee.from_pretrained()`` (runtime "auto") runs the shipped weights under ONNX Runtime, exported
    into the cache once; its relative_pose is PyTorch's on a rendered pair; on a GPU it runs PyTorch."""
    frames = rendered_frames
    torch_side = Coffee.from_pretrained(runtime="torch")
    assert torch_side.runtime == "torch"
    want = torch_side.relative_pose(*frames)
    onnx = Coffee.from_pretrained()
    folder = onnx_cache / "onnx" / f"{matcher_digest(onnx.model.matcher)}-{refiner_digest(onnx.refiner)}"
    assert onnx.runtime == "onnx" and read_manifest(folder)["matcher"]["n_layers"] == 9
    got = onnx.relative_pose(*frames)
    assert got.ok == want.ok and got.reason == want.reason
    np.testing.assert_array_equal(got.matches, want.matches)
    np.testing.assert_allclose(got.points1, want.points1, atol=1e-3)
    if want.ok:
        assert np.degrees(np.arccos(np.clip((np.trace(got.R.T @ want.R) - 1) / 2, -1, 1))) < 0.05
    # The second load finds the cached folder; other weights than the shipped ones run PyTorch unless asked.
    assert Coffee.from_pretrained("fast", runtime="torch").runtime == "torch"
    # Moved to another device, the pipeline runs PyTorch there: the runtime takes CPU tensors only.
    assert onnx.model.matcher.kernels(torch.device("cuda")).__class__.__name__ == "TorchKernels"


def test_a_matcher_running_onnx_copies_into_a_graph_without_its_sessions(exported):
    from coffee.onnx.graphs import frozen_copy

    glue, _, folder = exported
    twin = _onnx_twin(glue, folder)
    copy = frozen_copy(twin)
    assert copy.runtime is None and isinstance(twin.runtime, OnnxMatcherKernels)
    assert not any(p.requires_grad for p in copy.parameters())


def test_the_onnx_pieces_copy_with_sessions_of_their_own(exported):
    import copy
    import pickle

    glue, refiner, folder = exported
    twin = OnnxMatchRefiner(refiner, folder, threads=1)
    kernels = OnnxMatcherKernels(folder, threads=1)
    for clone in (copy.deepcopy(twin), pickle.loads(pickle.dumps(twin))):
        assert clone.graph.session is not twin.graph.session
        p0 = torch.rand(3, 9, 9)
        with torch.inference_mode():
            torch.testing.assert_close(clone(p0, p0), twin(p0, p0))
    again = copy.deepcopy(kernels)
    assert len(again.layers) == glue.n_layers and again.layers[0].session is not kernels.layers[0].session


def test_a_matcher_whose_layers_factor_different_maps_exports_each_as_its_own(tmp_path):
    # One layer factored in its self-attention, another in its cross-attention: three kinds of layer graph
    # (with the last), each traced once and bound to its own weights.
    torch.manual_seed(1)
    ranks = {"transformers.0.self_attn.Wqkv": 4, "transformers.1.cross_attn.to_qk": 6}
    glue = CoffeeGlue(descriptor_dim=32, n_layers=3, num_heads=2, input_dim=16, low_rank=ranks).eval()
    glue.depth_confidence, glue.width_confidence = -1.0, -1.0
    folder = export_onnx(glue, tmp_path / "low-rank")
    assert read_manifest(folder)["matcher"]["low_rank"] == ranks
    twin = CoffeeGlue(descriptor_dim=32, n_layers=3, num_heads=2, input_dim=16, low_rank=ranks).eval()
    twin.load_state_dict(glue.state_dict())
    twin.depth_confidence, twin.width_confidence = -1.0, -1.0
    twin.runtime = OnnxMatcherKernels(folder, threads=1)
    with torch.inference_mode():
        want, got = glue(*_inputs(30, 20)), twin(*_inputs(30, 20))
    torch.testing.assert_close(got.log_assignment, want.log_assignment, atol=ATOL, rtol=0)


@pytest.mark.slow
@pytest.mark.parametrize(("weights", "int8"), [("fast", False), ("reference", True)])
def test_the_export_command_checks_its_folder(tmp_path, capsys, weights: str, int8: bool):
    """``python -m coffee.export onnx OUT [--int8]`` exports the networks themselves (not a runtime the
    pipeline loaded with) and compares them with float32 PyTorch. (The fast model's narrow matcher is 0.27
    apart in int8, outside the check's 0.1: its int8 export fails the check, as it should.)"""
    from coffee.export import main

    out = tmp_path / weights
    main(["onnx", str(out), "--weights", weights, *(["--int8"] if int8 else [])])
    printed = capsys.readouterr().out
    assert read_manifest(out)["quantize"] == ("int8" if int8 else None)
    assert "assignment probabilities" in printed and "(within" in printed, printed
