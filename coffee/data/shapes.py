"""Procedural asteroid shape models whose surface detail is real geometry (no normal maps).

The paper reimplements MONET so that craters, boulders and roughness transform the mesh itself: only then
do they cast ray-traced shadows, which is what COFFEE detects. This module does the same with vectorised
numpy on a trimesh mesh:

1. a subdivided icosphere (``subdivisions=6`` is 81,920 faces, enough for 512x512 renders of a body that
   fills the frame), or a real shape model (OBJ/PLY, e.g. the Apophis radar model) normalised to unit
   bounding radius and Loop-subdivided up to ``min_faces``;
2. global shape: anisotropic scaling and a low-frequency radial deformation (procedural shapes only);
3. surface enhancement (both kinds): craters, fractal roughness and boulders.

Every parameter of the paper's table (``ShapeParams``) is drawn from its distribution by
``sample_shape_params``; ``crater_count`` is not in the table and is our addition. Lengths are in units
of the body's bounding radius (the largest distance of a vertex from the centroid is 1 after
normalisation). Everything is seeded: the same seed gives the same vertices, bit for bit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

__all__ = [
    "FEW_LARGE_FEATURES",
    "ShapeParams",
    "build_shape",
    "enhance_mesh",
    "fractal_noise",
    "load_shape_model",
    "normalise_mesh",
    "procedural_asteroid",
    "sample_shape_params",
    "shape_distributions",
    "to_principal_axes",
]

# The paper's table "Parameter distributions for the generation of shape models", as (low, high) of U.
PAPER_DISTRIBUTIONS: dict[str, tuple[float, float]] = {
    "roughness": (2.0, 10.0),
    "scale_factor": (1.0, 3.0),  # U^3: three independent draws, one per principal axis
    "deform": (1.0, 10.0),
    "crater_depth": (0.1, 0.5),
    "large_rock_count": (1, 10),
    "medium_rock_count": (10, 100),
    "small_rock_count": (100, 1000),
    "large_rock_size": (0.01, 0.03),
    "medium_rock_size": (0.003, 0.01),
    "small_rock_size": (0.001, 0.003),
}
CRATER_COUNT = (10, 60)  # not in the paper's table: our choice
CRATER_RADIUS = (0.03, 0.3)  # body radii, log-uniform: our choice too


@dataclass(frozen=True)
class ShapeParams:
    """The generative parameters of one asteroid, and how each one shapes the mesh.

    Attributes:
        roughness: U(2, 10). Amplitude of the small-scale fractal relief: the surface is displaced along
            its normals by ``0.0015 * roughness`` (body radii, RMS) of 3-D fractal noise (5 octaves,
            lacunarity 2, gain 0.5, base frequency 6 cycles per radius), i.e. 0.3 % to 1.5 % of the radius.
        scale_factor: U^3(1, 3), read as three independent draws of U(1, 3), one per axis: the sphere is
            stretched to an ellipsoid with these semi-axes before the bounding radius is renormalised to
            1 (so only the axis ratios matter: up to 3:1 elongation).
        deform: U(1, 10). Low-frequency global deformation: radial displacement ``r -> r * (1 + a n(x))``
            with ``a = 0.03 * deform`` and ``n`` unit-RMS fractal noise of 3 octaves from 0.5 cycles
            per radius (lumpy, potato-like bodies at large values).
        crater_depth: U(0.1, 0.5). Depth of each crater relative to its radius (so depth/diameter
            0.05-0.25, the range of fresh to degraded craters). Each crater is a parabolic bowl
            ``h = d ((s/R)^2 - 1)`` for ``s < R`` plus a raised rim ``0.15 d exp(-((s - R) / 0.35 R)^2)``,
            with ``s`` the distance to its centre, applied along the vertex normals.
        crater_count: U(10, 60) craters (our addition), radii log-uniform in ``crater_radius``.
        large_rock_count, medium_rock_count, small_rock_count: U(1, 10), U(10, 100), U(100, 1000)
            boulders in three classes.
        large_rock_size, medium_rock_size, small_rock_size: U(0.01, 0.03), U(0.003, 0.01),
            U(0.001, 0.003): boulder radii in body radii. Each boulder is a separate small convex mesh
            (a jittered, flattened icosphere of 80 faces, 20 for small ones), randomly rotated and half
            embedded at a random surface point: merged into the body it casts real shadows at any mesh
            resolution, where a displaced bump would be smaller than a triangle.
        crater_radius: (low, high) body radii of the log-uniform crater radius draw; (0.03, 0.3) for the
            paper's distributions (our choice), larger for a body with a few large craters.
    """

    roughness: float
    scale_factor: tuple[float, float, float]
    deform: float
    crater_depth: float
    crater_count: int
    large_rock_count: int
    medium_rock_count: int
    small_rock_count: int
    large_rock_size: float
    medium_rock_size: float
    small_rock_size: float
    crater_radius: tuple[float, float] = CRATER_RADIUS

    def __post_init__(self) -> None:
        lo, hi = (float(r) for r in self.crater_radius)
        if not 0.0 < lo <= hi:
            raise ValueError(f"crater_radius needs 0 < low <= high, got {self.crater_radius}")
        # A manifest holds lists: tuples again, so that params read back compare and hash equal.
        object.__setattr__(self, "scale_factor", tuple(float(x) for x in self.scale_factor))
        object.__setattr__(self, "crater_radius", (lo, hi))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["scale_factor"] = list(self.scale_factor)
        d["crater_radius"] = list(self.crater_radius)
        return d


# The bias experiment's body (the paper's "fictitious asteroid with little surface roughness and large
# features"): a gently lumpy, mildly elongated body with the least roughness of the paper's range (2, of
# U(2, 10)), a dozen large craters (0.1-0.25 body radii, deep) and a dozen large boulders (0.05, above the
# paper's 0.01-0.03) and nothing smaller (the paper's bodies carry 110-1100 medium and small rocks): at
# 256 px a frame shows a handful of features whose long shadows dominate it. Smoother still (roughness
# 0.5-1) leaves SIFT too little texture to find any motion at all (measured: its estimates sit at "no
# rotation" on nearly every pair), which measures nothing.
FEW_LARGE_FEATURES = ShapeParams(
    roughness=2.0,
    scale_factor=(1.3, 1.0, 1.15),
    deform=2.0,
    crater_depth=0.5,
    crater_count=12,
    large_rock_count=12,
    medium_rock_count=0,
    small_rock_count=0,
    large_rock_size=0.05,
    medium_rock_size=0.005,
    small_rock_size=0.002,
    crater_radius=(0.1, 0.25),
)


# The parameters whose range can be set (GenerateOptions.shape_ranges); counts are drawn as integers.
_COUNTS = ("crater_count", "large_rock_count", "medium_rock_count", "small_rock_count")


def shape_distributions(
    overrides: Mapping[str, Sequence[float]] | None = None,
) -> dict[str, tuple[float, float]]:
    """The (low, high) ranges :func:`sample_shape_params` draws from: the paper's table, ``crater_count``
    and ``crater_radius`` (ours), with ``overrides`` in place of any of them.

    Raises:
        ValueError: an unknown parameter, or a range that is not two numbers ``0 <= low <= high`` (a
            ``crater_radius`` low above 0, counts whole).
    """
    ranges = {**PAPER_DISTRIBUTIONS, "crater_count": CRATER_COUNT, "crater_radius": CRATER_RADIUS}
    for key, value in (overrides or {}).items():
        if key not in ranges:
            raise ValueError(f"unknown shape parameter {key!r} in shape_ranges; known: {', '.join(ranges)}")
        try:
            lo, hi = (float(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(f"shape_ranges.{key} must be [low, high], got {value!r}") from None
        whole = key not in _COUNTS or (lo.is_integer() and hi.is_integer())
        if not (0.0 <= lo <= hi and whole and (key != "crater_radius" or lo > 0.0)):
            raise ValueError(
                f"shape_ranges.{key} needs 0 <= low <= high{' (whole numbers)' if key in _COUNTS else ''}"
                f"{' and low > 0' if key == 'crater_radius' else ''}, got {value!r}"
            )
        ranges[key] = (lo, hi)
    return ranges


def sample_shape_params(
    rng: np.random.Generator, ranges: Mapping[str, Sequence[float]] | None = None
) -> ShapeParams:
    """Draw one ``ShapeParams``: uniform within :func:`shape_distributions` (the paper's unless ``ranges``
    overrides some; counts are uniform integers, inclusive), the same draws whatever the ranges."""
    D = shape_distributions(ranges)

    def u(key: str) -> float:
        return float(rng.uniform(*D[key]))

    def n(key: str) -> int:
        lo, hi = D[key]
        return int(rng.integers(int(lo), int(hi) + 1))

    return ShapeParams(
        roughness=u("roughness"),
        scale_factor=tuple(float(x) for x in rng.uniform(*D["scale_factor"], size=3)),
        deform=u("deform"),
        crater_depth=u("crater_depth"),
        crater_count=n("crater_count"),
        large_rock_count=n("large_rock_count"),
        medium_rock_count=n("medium_rock_count"),
        small_rock_count=n("small_rock_count"),
        large_rock_size=u("large_rock_size"),
        medium_rock_size=u("medium_rock_size"),
        small_rock_size=u("small_rock_size"),
        crater_radius=D["crater_radius"],
    )


def fractal_noise(
    points: np.ndarray,
    rng: np.random.Generator,
    base_frequency: float,
    octaves: int,
    lacunarity: float = 2.0,
    gain: float = 0.5,
    waves: int = 24,
) -> np.ndarray:
    """Isotropic 3-D fractal noise with unit RMS, evaluated at (N,3) points; returns (N,).

    Each octave is a sum of ``waves`` plane waves with random directions and phases (a random-wave
    Gaussian field: smooth, isotropic, no lattice artefacts, and one matrix product per octave).
    """
    out = np.zeros(len(points), dtype=np.float64)
    total = 0.0
    for o in range(octaves):
        freq = base_frequency * lacunarity**o
        amp = gain**o
        dirs = rng.normal(size=(3, waves))
        dirs /= np.linalg.norm(dirs, axis=0, keepdims=True)
        phase = rng.uniform(0.0, 2.0 * np.pi, size=waves)
        # sqrt(2/waves) makes each octave unit-RMS.
        out += amp * np.sqrt(2.0 / waves) * np.cos(2.0 * np.pi * freq * (points @ dirs) + phase).sum(axis=1)
        total += amp**2
    return out / np.sqrt(total)


def normalise_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Centre a mesh on its centroid (centre of mass if watertight) and scale its bounding radius to 1."""
    mesh = mesh.copy()
    centre = mesh.center_mass if mesh.is_watertight else mesh.centroid
    mesh.apply_translation(-centre)
    mesh.apply_scale(1.0 / np.linalg.norm(mesh.vertices, axis=1).max())
    return mesh


def load_shape_model(path: str | Path, min_faces: int = 40_000) -> trimesh.Trimesh:
    """Load an OBJ/PLY shape model, normalise it (unit bounding radius) and Loop-subdivide it.

    Args:
        path: the mesh file (any unit: it is normalised; CRLF line endings are fine).
        min_faces: subdivide (each Loop step multiplies faces by 4) until at least this many faces.

    Returns:
        A watertight-if-the-input-was trimesh with at least ``min_faces`` faces.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"shape model not found: {path}")
    mesh = trimesh.load(path, force="mesh", process=True)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path} holds no triangle mesh")
    mesh = normalise_mesh(mesh)
    while len(mesh.faces) < min_faces:
        mesh = mesh.subdivide_loop(iterations=1)
    return normalise_mesh(mesh)


def to_principal_axes(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Express a watertight mesh in its principal axes of inertia (uniform density), I1 < I2 < I3.

    The origin moves to the centre of mass and the axes are ordered by increasing moment (right-handed),
    which is the body frame Euler's equations in ``coffee.data.motion`` assume.
    """
    if not mesh.is_watertight:
        raise ValueError("principal axes need a watertight mesh (a closed volume)")
    mesh = mesh.copy()
    mesh.apply_translation(-mesh.center_mass)
    _, vectors = np.linalg.eigh(mesh.moment_inertia)  # ascending moments, columns = axes
    if np.linalg.det(vectors) < 0:
        vectors[:, 2] *= -1.0
    T = np.eye(4)
    T[:3, :3] = vectors.T
    mesh.apply_transform(T)
    return mesh


def _displace(mesh: trimesh.Trimesh, height: np.ndarray) -> trimesh.Trimesh:
    """Move each vertex along its (area-weighted) normal by ``height`` (N,)."""
    verts = mesh.vertices + mesh.vertex_normals * height[:, None]
    return trimesh.Trimesh(verts, mesh.faces, process=False)


def _crater_heights(
    verts: np.ndarray,
    rng: np.random.Generator,
    count: int,
    depth: float,
    surface: np.ndarray,
    radius: tuple[float, float],
) -> np.ndarray:
    """Sum of bowl-and-rim crater profiles at (N,3) vertices; centres drawn from ``surface`` points."""
    height = np.zeros(len(verts))
    if count == 0:
        return height
    centres = surface[rng.integers(0, len(surface), size=count)]
    radii = np.exp(rng.uniform(np.log(radius[0]), np.log(radius[1]), size=count))
    for c, R in zip(centres, radii):  # a loop over <= 60 craters; each step is vectorised over vertices
        s = np.linalg.norm(verts - c, axis=1) / R
        near = s < 3.0
        sn = s[near]
        d = depth * R
        bowl = np.where(sn < 1.0, d * (sn**2 - 1.0), 0.0)
        rim = 0.15 * d * np.exp(-(((sn - 1.0) / 0.35) ** 2))
        # Younger craters overprint older ones: take the bowl where it is deeper than what is there.
        h = height[near]
        height[near] = np.where(sn < 1.0, np.minimum(h, bowl + rim), h + rim)
    return height


def _rock_template(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(ico.vertices), np.asarray(ico.faces)


def _boulders(
    mesh: trimesh.Trimesh, rng: np.random.Generator, count: int, size: float, subdivisions: int
) -> tuple[np.ndarray, np.ndarray]:
    """(V,3) vertices and (F,3) faces of ``count`` boulders of radius ~``size`` sitting on ``mesh``."""
    tv, tf = _rock_template(subdivisions)
    if count == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    # Surface points drawn by area, with the face normal there.
    area = mesh.area_faces / mesh.area_faces.sum()
    face = rng.choice(len(area), size=count, p=area)
    bary = rng.dirichlet(np.ones(3), size=count)
    tri = mesh.triangles[face]
    pos = np.einsum("kj,kjd->kd", bary, tri)
    normal = mesh.face_normals[face]
    # Irregular convex-ish blocks: per-vertex radial jitter, flattened axes, random orientation.
    jitter = 1.0 + 0.25 * rng.uniform(-1.0, 1.0, size=(count, len(tv), 1))
    axes = rng.uniform(0.6, 1.0, size=(count, 1, 3)) * np.array([1.0, 1.0, 0.7])
    radius = size * rng.uniform(0.8, 1.2, size=(count, 1, 1))
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    rot = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=1,
    ).reshape(count, 3, 3)  # fmt: skip
    local = tv[None] * jitter * axes * radius
    # Half embedded: the centre sits 0.4 radius above the surface, along the normal.
    verts = np.einsum("kij,kvj->kvi", rot, local) + (pos + 0.4 * radius[:, 0] * normal)[:, None]
    faces = tf[None] + (np.arange(count) * len(tv))[:, None, None]
    return verts.reshape(-1, 3), faces.reshape(-1, 3)


def enhance_mesh(
    mesh: trimesh.Trimesh, params: ShapeParams, rng: np.random.Generator, rocks: bool = True
) -> trimesh.Trimesh:
    """Add craters, fractal roughness and boulders (``params``) to a unit-radius mesh.

    Args:
        mesh: a normalised mesh (bounding radius 1), fine enough to carry craters (>= ~5k faces).
        params: sizes and counts; ``scale_factor`` and ``deform`` are not used here.
        rng: the source of randomness (seeded by the caller).
        rocks: add boulders (as separate convex meshes merged into the result).

    Returns:
        A new mesh: the displaced body followed by the boulders' vertices and faces.
    """
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    craters = _crater_heights(
        verts, rng, params.crater_count, params.crater_depth, verts, params.crater_radius
    )
    body = _displace(mesh, craters)
    rough = 0.0015 * params.roughness * fractal_noise(body.vertices, rng, 6.0, 5)
    body = _displace(body, rough)
    if not rocks:
        return body
    parts_v, parts_f, offset = [np.asarray(body.vertices)], [np.asarray(body.faces)], len(body.vertices)
    for count, size, sub in (
        (params.large_rock_count, params.large_rock_size, 1),
        (params.medium_rock_count, params.medium_rock_size, 1),
        (params.small_rock_count, params.small_rock_size, 0),
    ):
        v, f = _boulders(body, rng, count, size, sub)
        parts_v.append(v)
        parts_f.append(f + offset)
        offset += len(v)
    return trimesh.Trimesh(np.concatenate(parts_v), np.concatenate(parts_f), process=False)


def procedural_asteroid(params: ShapeParams, seed: int, subdivisions: int = 6) -> trimesh.Trimesh:
    """Build a procedural asteroid: ellipsoid, low-frequency deformation, then ``enhance_mesh``.

    Args:
        params: the generative parameters (see ``ShapeParams`` for the mapping onto geometry).
        seed: seeds every random choice of the geometry (noise, crater and boulder placement).
        subdivisions: icosphere subdivision level: 4 -> 5,120 faces (tests), 5 -> 20,480, 6 -> 81,920
            (256-512 px renders), 7 -> 327,680.

    Returns:
        A unit-bounding-radius mesh centred on its body's centroid.
    """
    if not 1 <= subdivisions <= 8:
        raise ValueError(f"subdivisions must be in [1, 8], got {subdivisions}")
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    unit = np.asarray(sphere.vertices)
    stretched = unit * np.asarray(params.scale_factor)
    stretched /= np.linalg.norm(stretched, axis=1).max()
    a = 0.03 * params.deform
    # Noise evaluated on the unit sphere so the lumps do not stretch with the axes; floor avoids folds.
    radial = np.maximum(1.0 + a * fractal_noise(unit, rng, 0.5, 3), 0.25)
    body = trimesh.Trimesh(stretched * radial[:, None], sphere.faces, process=False)
    body = normalise_mesh(body)
    return normalise_mesh(enhance_mesh(body, params, rng))


def build_shape(spec: dict) -> trimesh.Trimesh:
    """Build a mesh from a JSON-able spec, as stored in a split's manifest (older ones lack crater_radius).

    ``{"kind": "procedural", "seed": int, "params": ShapeParams dict, "subdivisions": int}`` or
    ``{"kind": "model", "path": str, "seed": int, "params": ..., "min_faces": int, "principal_axes": bool}``
    (a real model, optionally turned into its principal axes, enhanced with the params' craters, roughness
    and boulders; its scale factor and deform are not used, the real shape is kept).
    """
    p = ShapeParams(**spec["params"])
    if spec["kind"] == "procedural":
        return procedural_asteroid(p, int(spec["seed"]), int(spec.get("subdivisions", 6)))
    if spec["kind"] == "model":
        base = load_shape_model(spec["path"], int(spec.get("min_faces", 40_000)))
        if spec.get("principal_axes", False):
            base = to_principal_axes(base)
        mesh = enhance_mesh(base, p, np.random.default_rng(int(spec["seed"])))
        # Rescale only: the origin stays at the base model's centre of mass (the centre of rotation).
        mesh.apply_scale(1.0 / np.linalg.norm(mesh.vertices, axis=1).max())
        return mesh
    raise ValueError(f"unknown shape kind {spec['kind']!r} (expected 'procedural' or 'model')")
