"""Procedural shapes: the paper's parameter distributions, seeded geometry, real-model loading."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from coffee.data.generate import default_model_path
from coffee.data.shapes import (
    FEW_LARGE_FEATURES,
    PAPER_DISTRIBUTIONS,
    ShapeParams,
    build_shape,
    enhance_mesh,
    load_shape_model,
    procedural_asteroid,
    sample_shape_params,
    shape_distributions,
    to_principal_axes,
)


def test_parameters_follow_the_paper_table():
    rng = np.random.default_rng(0)
    draws = [sample_shape_params(rng) for _ in range(400)]
    for key, (lo, hi) in PAPER_DISTRIBUTIONS.items():
        values = np.array([getattr(p, key) for p in draws], dtype=float).ravel()
        assert values.min() >= lo and values.max() <= hi, key
        # Uniform over the whole range: the draws reach both ends and centre on the midpoint.
        span = hi - lo
        assert values.min() < lo + 0.1 * span and values.max() > hi - 0.1 * span, key
        assert abs(values.mean() - (lo + hi) / 2) < 0.08 * span, key
    assert all(len(p.scale_factor) == 3 for p in draws)
    assert all(isinstance(p.small_rock_count, int) for p in draws)


def test_shape_ranges_replace_the_papers_and_keep_the_draws():
    """Other ranges (GenerateOptions.shape_ranges): smoother, barer bodies than the paper's; the other
    parameters drawn exactly as without them; bad ranges refused by name."""
    wide = {"roughness": [0.5, 1.0], "small_rock_count": [0, 0], "crater_radius": [0.1, 0.2]}
    a = [sample_shape_params(np.random.default_rng(s)) for s in range(50)]
    b = [sample_shape_params(np.random.default_rng(s), wide) for s in range(50)]
    assert all(0.5 <= p.roughness <= 1.0 and p.small_rock_count == 0 for p in b)
    assert all(p.crater_radius == (0.1, 0.2) for p in b) and a[0].crater_radius == (0.03, 0.3)
    assert [p.deform for p in a] == [p.deform for p in b]  # the same draws, other bounds
    assert [p.medium_rock_count for p in a] == [p.medium_rock_count for p in b]
    assert shape_distributions()["roughness"] == PAPER_DISTRIBUTIONS["roughness"]
    bad = [({"roughnes": [1, 2]}, "unknown shape parameter 'roughnes'"), ({"deform": [3, 1]}, "low <= high"),
           ({"crater_count": [1.5, 4]}, "whole numbers"), ({"crater_radius": [0, 0.2]}, "low > 0"),
           ({"deform": 2.0}, r"\[low, high\]")]  # fmt: skip
    for ranges, match in bad:
        with pytest.raises(ValueError, match=match):
            sample_shape_params(np.random.default_rng(0), ranges)


def test_shape_ranges_reach_the_split_and_its_manifest():
    from coffee.data.generate import plan_split
    from coffee.data.options import GenerateOptions

    o = GenerateOptions(shape_ranges={"roughness": [0.5, 0.5], "large_rock_count": [0, 0]})
    m = plan_split("train", 8, 64, 3, o)
    assert all(s["params"]["roughness"] == 0.5 and s["params"]["large_rock_count"] == 0 for s in m["shapes"])
    assert m["options"]["shape_ranges"] == {"roughness": [0.5, 0.5], "large_rock_count": [0, 0]}
    plain = plan_split("train", 8, 64, 3, GenerateOptions())
    assert [s["seed"] for s in plain["shapes"]] == [s["seed"] for s in m["shapes"]]
    with pytest.raises(ValueError, match="unknown shape parameter"):
        plan_split("train", 8, 64, 3, GenerateOptions(shape_ranges={"rocks": [0, 1]}))


def test_procedural_asteroid_is_seeded_and_normalised():
    p = sample_shape_params(np.random.default_rng(1))
    a = procedural_asteroid(p, seed=7, subdivisions=3)
    b = procedural_asteroid(p, seed=7, subdivisions=3)
    c = procedural_asteroid(p, seed=8, subdivisions=3)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert not np.array_equal(a.vertices, c.vertices)
    assert np.isclose(np.linalg.norm(a.vertices, axis=1).max(), 1.0)
    # Body (20 * 4^3 faces) plus boulders: 80 faces per large/medium rock, 20 per small one.
    rocks = 80 * (p.large_rock_count + p.medium_rock_count) + 20 * p.small_rock_count
    assert len(a.faces) == 20 * 4**3 + rocks


def test_deform_and_scale_change_the_body():
    base = dict(sample_shape_params(np.random.default_rng(2)).to_dict())
    base.update(crater_count=0, large_rock_count=0, medium_rock_count=0, small_rock_count=0, roughness=2.0)

    def radii(**kw):
        d = dict(base, **kw)
        d["scale_factor"] = tuple(d["scale_factor"])
        m = procedural_asteroid(ShapeParams(**d), seed=3, subdivisions=4)
        return np.linalg.norm(m.vertices - m.vertices.mean(0), axis=1)

    round_ = radii(deform=1.0, scale_factor=(1.0, 1.0, 1.0))
    lumpy = radii(deform=10.0, scale_factor=(1.0, 1.0, 1.0))
    long_ = radii(deform=1.0, scale_factor=(3.0, 1.0, 1.0))
    assert round_.std() < lumpy.std()
    assert long_.min() < 0.5 * long_.max()  # a 3:1 ellipsoid


def test_craters_dig_to_their_depth():
    sphere = trimesh.creation.icosphere(subdivisions=5)
    d = sample_shape_params(np.random.default_rng(4)).to_dict()
    d.update(crater_count=1, crater_depth=0.4, roughness=0.0, scale_factor=(1.0, 1.0, 1.0))
    out = enhance_mesh(sphere, ShapeParams(**d), np.random.default_rng(5), rocks=False)
    r = np.linalg.norm(out.vertices, axis=1)
    # One crater of radius R in [0.03, 0.3] and depth 0.4 R: the deepest point sits 0.012-0.12 below r=1,
    # the raised rim pokes out by at most 0.15 of that.
    depth = 1.0 - r.min()
    assert 0.4 * 0.03 * 0.8 < depth < 0.4 * 0.3 * 1.05
    assert r.max() - 1.0 < 0.2 * depth


def test_apophis_model_loads_normalised_and_refined():
    m = load_shape_model(default_model_path(), min_faces=10_000)
    assert len(m.faces) >= 10_000 and m.is_watertight
    assert np.isclose(np.linalg.norm(m.vertices, axis=1).max(), 1.0)
    p = to_principal_axes(m)
    inertia = p.moment_inertia
    assert np.allclose(inertia, np.diag(np.diag(inertia)), atol=1e-8 * np.abs(inertia).max())
    assert inertia[0, 0] < inertia[1, 1] < inertia[2, 2]
    ratios = np.diag(inertia) / inertia[0, 0]
    assert np.allclose(ratios, [1.0, 1.297, 1.369], atol=0.01)  # motion.APOPHIS_INERTIA's source


def test_build_shape_rejects_unknown_kind_and_missing_file(tmp_path):
    params = sample_shape_params(np.random.default_rng(0)).to_dict()
    with pytest.raises(ValueError, match="unknown shape kind"):
        build_shape({"kind": "cube", "seed": 0, "params": params})
    with pytest.raises(FileNotFoundError, match=r"nowhere\.obj"):
        build_shape({"kind": "model", "path": str(tmp_path / "nowhere.obj"), "seed": 0, "params": params})
    with pytest.raises(ValueError, match="subdivisions"):
        procedural_asteroid(ShapeParams(**{**params, "scale_factor": (1, 1, 1)}), 0, subdivisions=0)


def test_crater_radius_is_a_parameter_and_old_manifests_still_read():
    sphere = trimesh.creation.icosphere(subdivisions=5)
    d = FEW_LARGE_FEATURES.to_dict()
    assert d["crater_radius"] == [0.1, 0.25] and ShapeParams(**d) == FEW_LARGE_FEATURES  # JSON round trip
    d.update(crater_count=1, roughness=0.0, crater_radius=(0.2, 0.2))
    out = enhance_mesh(sphere, ShapeParams(**d), np.random.default_rng(5), rocks=False)
    depth = 1.0 - np.linalg.norm(out.vertices, axis=1).min()
    assert depth == pytest.approx(0.5 * 0.2, rel=0.1)  # one crater of radius 0.2 at depth 0.5 R
    old = sample_shape_params(np.random.default_rng(6)).to_dict()
    del old["crater_radius"]  # a manifest written before the field existed
    assert ShapeParams(**old).crater_radius == (0.03, 0.3)
    with pytest.raises(ValueError, match="crater_radius"):
        ShapeParams(**{**old, "crater_radius": (0.3, 0.1)})


def test_few_large_features_body_is_smooth_with_few_large_rocks():
    p = FEW_LARGE_FEATURES
    assert p.roughness == PAPER_DISTRIBUTIONS["roughness"][0]  # the paper's least rough body
    assert p.medium_rock_count == p.small_rock_count == 0 and 0 < p.large_rock_count <= 20
    assert p.large_rock_size > PAPER_DISTRIBUTIONS["large_rock_size"][1] and p.crater_radius[0] >= 0.1
    mesh = procedural_asteroid(p, seed=0, subdivisions=3)
    assert len(mesh.faces) == 20 * 4**3 + 80 * p.large_rock_count  # the body and its large rocks only
