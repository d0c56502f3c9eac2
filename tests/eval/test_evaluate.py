"""The evaluation loop on analytic scenes, and end to end on a tiny generated split."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from coffee.eval.baselines import build_method
from coffee.eval.evaluate import run_evaluation, write_outputs
from coffee.matching import metrics as M
from tests.eval.scene import scene_pair


@pytest.fixture(scope="module")
def pairs():
    return [scene_pair(128, seed) for seed in range(2)]


def test_ground_truth_matrix_on_the_scene(pairs):
    s = pairs[0]
    xy, valid = M.reproject_keypoints(
        np.array([[40.0, 50.0], [90.0, 70.0]]), s["depth0"], s["K0"], s["K1"], s["T_0to1"]
    )
    assert valid.all()
    k1 = np.vstack([xy, xy + 5.0])
    G = M.ground_truth_matrix(s, np.array([[40.0, 50.0], [90.0, 70.0]]), k1)
    assert G.shape == (2, 4)
    np.testing.assert_array_equal(G, [[True, False, False, False], [False, True, False, False]])


def test_run_evaluation_numbers_and_outputs(pairs, tmp_path):
    methods = [
        build_method("sift", max_keypoints=300),
        build_method("orb", max_keypoints=300),
        build_method("dedode"),  # no package ships its weights: unavailable everywhere
    ]
    ks, pose_ks, counts = (10, 50), (20, 100), (5, 20, 100)
    results, records = run_evaluation(
        methods, pairs, ks=ks, pose_ks=pose_ks, pixel_counts=counts, progress=False
    )
    sift, orb, dedode = (results["methods"][n] for n in ("SIFT", "ORB", "DeDoDe+MNN"))
    assert set(dedode) == {"name", "unavailable"}
    assert dedode["unavailable"].startswith("unavailable: no weights")
    # the summary agrees with the metrics computed from the raw records
    rec = records["SIFT"]
    tp = sum(int(c.sum()) for c in rec.correct)
    assert sift["precision"] == pytest.approx(tp / sum(len(c) for c in rec.correct))
    assert sift["recall"] == pytest.approx(tp / sum(rec.num_positives))
    curve = M.pr_curve(rec.correct, rec.scores, rec.num_positives)
    assert sift["pr_auc"] == pytest.approx(curve.auc) and sift["best_f1"] == pytest.approx(curve.best_f1)
    # Precision by reprojection: the K best matches within 1 px of their reprojection, pooled by hand.
    hits = sel = 0
    for c, sc, err in zip(rec.correct, rec.scores, rec.pixel_errors, strict=True):
        top = np.argsort(-sc, kind="stable")[:10]
        hits, sel = hits + int((err[top] < 1.0).sum()), sel + len(top)
        assert (err[c] < 1.0).all()  # G's partners lie within the threshold of their reprojection
    assert sift["precision_at_k_reprojection"]["10"] == pytest.approx(hits / sel)
    # SIFT on a textured, gently curved surface: precise matches and a good pose; ORB is worse
    assert sift["precision_at_k"]["10"] >= 0.9 and sift["median_pixel_error"]["20"] < 0.5
    assert sift["rotation_error"]["100"]["mean"] < 0.02 and sift["rotation_error"]["100"]["failures"] == 0
    assert orb["pr_auc"] < sift["pr_auc"]
    assert len(sift["rotation_error"]["20"]["per_pair"]) == 2 and sift["fps"] > 0
    written = write_outputs(results, records, tmp_path)
    names = {p.name for p in written}
    expected = {"results.json", "results.md", "pr_curves.png", "pixel_error.png", "runtime_accuracy.png"}
    assert expected | {"rotation_bias.png", "matches_sift.png", "matches_orb.png"} <= names
    assert all(p.stat().st_size > 0 for p in written)
    loaded = json.loads((tmp_path / "results.json").read_text())
    assert loaded["methods"]["SIFT"]["precision_at_k"]["50"] == pytest.approx(sift["precision_at_k"]["50"])
    md = (tmp_path / "results.md").read_text()
    titles = (
        "Precision for a given number of features",
        "Precision by reprojection",
        "Best F1-score",
        "K=100",
        "Runtime",
    )
    for title in titles:
        assert title in md
    assert "| DeDoDe+MNN | unavailable: no weights" in md
    # The paper's figures sit beside the measured rows: its K=100 rotation error and its precision at
    # K = 100 (not reported at K = 10 or 50: blank), for the evaluated methods only.
    assert "| SIFT (paper) | 0.290 | 0.370 |  |" in md and "| ORB (paper) | n/a | n/a |" in md
    assert "COFFEE (paper)" not in md and "AKAZE (paper)" not in md


def test_pose_failures_count_as_identity(pairs):
    # K=3 matches cannot give a five-point pose: every pair fails and scores the true rotation angle
    results, _ = run_evaluation(
        [build_method("sift", max_keypoints=200)],
        pairs,
        ks=(5,),
        pose_ks=(3,),
        pixel_counts=(5,),
        progress=False,
    )
    r = results["methods"]["SIFT"]["rotation_error"]["3"]
    assert r["failures"] == 2
    truth = [M.rotation_error(np.eye(3), p["T_0to1"][:3, :3]) for p in pairs]
    np.testing.assert_allclose(r["per_pair"], truth, atol=1e-6)
    assert not math.isnan(r["mean"])


def test_paper_disk_row_sits_beside_disk_mnn(pairs):
    from coffee.eval.report import markdown_tables

    results, _ = run_evaluation(
        [build_method("sift", max_keypoints=200)], pairs, ks=(100,), pose_ks=(100,), pixel_counts=(5,),
        progress=False,
    )  # fmt: skip
    row = results["methods"]["SIFT"]
    # The paper matched DISK by nearest neighbours with a Lowe ratio: its row goes with DISK+MNN ...
    results["methods"] = {"DISK+LightGlue": row, "DISK+MNN": row}
    md = markdown_tables(results)
    assert "| DISK (paper) | 67.5% |" in md and "| DISK (paper) | 0.200 | 0.290 |  |" in md
    assert "DISK (paper) is read against DISK+MNN" in md
    # ... and not with DISK+LightGlue alone.
    results["methods"] = {"DISK+LightGlue": row}
    assert "DISK (paper)" not in markdown_tables(results)


def _evaluate_config(overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from coffee.config import config_dir

    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        return compose(config_name="evaluate", overrides=overrides)


def test_config_methods_and_extractor_weights(tmp_path):
    from coffee.eval.baselines import KorniaSIFT, OpenCVMethod
    from coffee.eval.coffee_method import CoffeeMethod
    from coffee.eval.learned import LearnedMethod
    from coffee.evaluate import build_methods

    learned = ["disk", "disk-nn", "aliked", "aliked-nn", "xfeat", "xfeat-nn"]
    assert list(_evaluate_config([]).methods) == ["coffee", "sift", "orb", "akaze", "kornia-sift", *learned]
    # weights.<extractor> is the extractor's file for both of its matchers.
    missing = tmp_path / "mine.pth"
    cfg = _evaluate_config(["methods=[disk,disk-nn]", f"weights.disk={missing}"])
    for m in build_methods(cfg):
        assert isinstance(m, LearnedMethod) and m.kind == "disk"
        assert m.unavailable == f"unavailable: no weights ({missing} not found)", m
    # One target per method, in the order given; the top-level keys reach every baseline.
    cfg = _evaluate_config(["methods=[orb,kornia-sift,sift]", "max_keypoints=300", "ratio=0.7"])
    orb, ksift, sift = build_methods(cfg)
    assert type(orb) is OpenCVMethod and orb.kind == "orb" and type(ksift) is KorniaSIFT
    assert sift.name == "SIFT" and sift.max_keypoints == orb.max_keypoints == 300 and sift.ratio == 0.7
    # A second COFFEE row with another match rule: a second copy of methods/coffee.yaml.
    cfg = _evaluate_config([
        "methods=[coffee]", "+methods@methods.all=coffee", 'methods.all.name="COFFEE [all]"',
        "methods.all.match_rule={max_matches: 7}",
    ])  # fmt: skip
    coffee, other = build_methods(cfg)
    assert isinstance(other, CoffeeMethod) and other.name == "COFFEE [all]"
    assert other.coffee.model.match_rule.max_matches == 7 != coffee.coffee.model.match_rule.max_matches


def test_a_broken_coffee_fails_loudly(tmp_path):
    """Only optional baselines may be "unavailable": COFFEE with weights that are not there raises."""
    from hydra.errors import InstantiationException

    from coffee.evaluate import build_methods

    # Hydra names the method's node and carries the FileNotFoundError.
    with pytest.raises(InstantiationException, match=r"(?s)FileNotFoundError.*nope\.ckpt.*methods\.coffee"):
        build_methods(_evaluate_config(["methods=[coffee,sift]", f"checkpoint={tmp_path / 'nope.ckpt'}"]))


def test_evaluate_config_typos_are_refused():
    from hydra.errors import ConfigCompositionException, MissingConfigException

    with pytest.raises(ConfigCompositionException, match="ratioo"):
        _evaluate_config(["methods.sift.ratioo=0.7"])
    with pytest.raises(ConfigCompositionException, match="checkpont"):
        _evaluate_config(["checkpont=x.ckpt"])
    with pytest.raises(MissingConfigException, match="siftt"):
        _evaluate_config(["methods=[coffee,siftt]"])


@pytest.mark.slow
def test_evaluate_end_to_end_on_a_generated_split(tmp_path):
    from coffee.evaluate import evaluate_from_config

    out = tmp_path / "out"
    overrides = [
        f"data.root={tmp_path / 'data'}",
        "data.generate_if_missing=true",
        "data.generate.num_pairs=2",
        "data.generate.val_pairs=2",
        "data.generate.image_size=128",
        "data.generate.options.subdivisions=4",
        "data.generate.options.spp=2",
        "data.generate.options.pairs_per_shape=2",
        "methods=[coffee,sift,orb,akaze,dedode]",
        "methods.coffee.allow_random=true",
        "+methods.coffee.model_config.matcher.n_layers=2",
        "max_keypoints=256",
        "tune.val_pairs=2",
        "tune.ratios=[0.8,1.0]",
        "ks=[10,50]",
        "pose_ks=[20,100]",
        "pixel_counts=[5,20,100]",
        "progress=false",
        f"out_dir={out}",
    ]
    results = evaluate_from_config(_evaluate_config(overrides))
    names = ["results.json", "results.md", "pr_curves.png", "pixel_error.png", "runtime_accuracy.png"]
    for name in [*names, "rotation_bias.png", "matches_sift.png", "matches_orb.png", "matches_akaze.png"]:
        assert (out / name).is_file(), name
    methods = results["methods"]
    assert methods["DeDoDe+MNN"]["unavailable"].startswith("unavailable: no weights")
    assert methods["SIFT"]["num_pairs"] == 2 and methods["SIFT"]["lowe_ratio"] in (0.8, 1.0)
    assert set(results["meta"]["tuning"]) == {"SIFT", "ORB", "AKAZE"}
    # which pairs, so that runs of the same split can be combined (docs/results/make_results.py)
    manifest = (tmp_path / "data" / "test" / "manifest.json").read_bytes()
    assert results["meta"]["manifest_sha256"] == hashlib.sha256(manifest).hexdigest()
    assert results["meta"]["data_root"] == str((tmp_path / "data").resolve())
    assert not methods["COFFEE"]["unavailable"] and (out / "matches_coffee.png").is_file()
    assert "RANDOM" in (out / "results.md").read_text()
    # A root with a test split only (renders from elsewhere): the baselines run at the configured ratio,
    # and the report says why, instead of the job stopping for want of a validation split.
    import shutil

    shutil.rmtree(tmp_path / "data" / "val")
    dropped = ("data.generate_if_missing", "methods", "+methods", "out_dir")
    only_test = [o for o in overrides if not o.startswith(dropped)]
    only_test += ["methods=[sift]", "ratio=0.75", f"out_dir={tmp_path / 'out2'}"]
    results = evaluate_from_config(_evaluate_config(only_test))
    assert results["methods"]["SIFT"]["lowe_ratio"] == 0.75 and results["meta"]["tuning"] == {}
    assert "no 'val' split" in results["meta"]["tuning_note"]
    assert "ratio=0.75" in (tmp_path / "out2" / "results.md").read_text()
