"""``GenerateOptions``: every option of the data generator, defined once.

The dataclass is also the structured config of the generator's options in Hydra's ConfigStore (registered
as ``generate_options`` by :func:`coffee.config.register_configs`): ``conf/generate.yaml``,
``conf/data/*.yaml`` and ``conf/evaluate.yaml`` take their defaults and their type checks from it and set
only what differs, so a misspelt option is refused when the config is composed. It imports no more than
the renderer's settings, so composing a config stays cheap.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from coffee.data.render import RenderSettings

__all__ = ["REFERENCE_DATA_OPTIONS", "GenerateOptions"]

_RENDER = RenderSettings()

# The render recipe of the reference data the shipped model trained on (its provenance's "data"): the
# benches that render frames of their own use it, so that they time and score the surfaces it knows.
REFERENCE_DATA_OPTIONS = {"subdivisions": 6, "spp": 4}


@dataclass
class GenerateOptions:
    """Everything besides (split, num_pairs, image_size, seed) that shapes a split.

    Attributes:
        pairs_per_shape: pairs rendered from each procedural shape (amortises building the mesh).
        subdivisions: icosphere level of procedural shapes (4: 5k faces for tests, 6: 82k for 256-512 px).
        model_path: shape model of the benchmark split (default: the bundled Apophis radar model).
        model_min_faces: Loop-subdivide the benchmark model up to this many faces before enhancing it.
        fov_deg: vertical field of view of the pinhole camera.
        fill: range of the fraction of the image height the body's bounding sphere spans.
        rotation_deg: range of the random rotation angle between the two frames of a training pair.
        phase_deg: range of the sun phase angle (sun-body-camera angle); 90 is the paper's hardest case.
        step_deg: benchmark: smallest attitude change between successive frames (> 10 deg); bias: the
            spin between successive frames.
        shape_ranges: ``{parameter: [low, high]}`` in place of the paper's ranges for the procedural shapes
            (and the benchmark model's surface enhancement), e.g. ``{"roughness": [0.5, 10],
            "small_rock_count": [0, 1000]}`` for smoother and barer bodies than the paper drew
            (``coffee.data.shapes.shape_distributions`` lists the parameters; on the command line
            ``'+options.shape_ranges.roughness=[0.5,10]'``); empty: the paper's.
        spin_period_s: benchmark: initial spin period of the tumble.
        perturbation: benchmark: off-intermediate-axis rate fraction at t = 0 (smaller: later flips).
        chunk: benchmark and bias: consecutive pairs per worker task (shared frames are rendered once).
        spp, albedo, peak, noise, full_well, read_noise, bit_depth, variant: see ``RenderSettings``; with
            noise on, images are stored as ``bit_depth`` unsigned integers (uint8 or uint16).
        distortion, distortion_oversample: the camera's lens distortion ``[k1, k2, p1, p2(, k3)]`` (OpenCV's
            model; the manifest's ``K`` is the distorted camera's) and the renderer's oversampling for it
            (``RenderSettings``); empty: a pinhole camera (``'options.distortion=[-0.2,0.05,0.001,0.001]'``).
        shard, num_shards: generate only tasks ``j`` with ``j % num_shards == shard`` (fan-out).
        threads: render threads per worker (default: cores / workers).
        progress: show a progress bar.
    """

    pairs_per_shape: int = 4
    subdivisions: int = 6
    model_path: str | None = None
    model_min_faces: int = 60_000
    # f = image size, as the authors rendered (1024 px at f = 1024 px): the wide field of view keeps the
    # five-point problem well conditioned (narrow, a small rotation and a sideways shift look alike).
    fov_deg: float = 53.13
    fill: tuple[float, float] = (0.55, 0.85)
    rotation_deg: tuple[float, float] = (5.0, 30.0)
    phase_deg: tuple[float, float] = (10.0, 100.0)
    step_deg: float = 12.0
    shape_ranges: dict[str, list[float]] = dataclasses.field(default_factory=dict)
    spin_period_s: float = 30.0
    perturbation: float = 0.05
    chunk: int = 8
    # The renderer's settings, with RenderSettings' own defaults (one home for them).
    spp: int = _RENDER.spp
    albedo: float = _RENDER.albedo
    peak: float = _RENDER.peak
    noise: bool = _RENDER.noise
    full_well: float = _RENDER.full_well
    read_noise: float = _RENDER.read_noise
    bit_depth: int = _RENDER.bit_depth
    variant: str | None = _RENDER.variant
    distortion: list[float] = dataclasses.field(default_factory=list)
    distortion_oversample: int = _RENDER.distortion_oversample
    shard: int = 0
    num_shards: int = 1
    threads: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        self.render_settings()  # RenderSettings checks its fields: a bad option fails here, not mid-render
        # (shape_ranges is checked when the split is planned, before any render: checking it here would
        # import the mesh code into every config composition.)

    def render_settings(self) -> RenderSettings:
        return RenderSettings(**{f.name: getattr(self, f.name) for f in dataclasses.fields(RenderSettings)})

    def plan_dict(self) -> dict:
        """The options that change the data (not how or where it is computed)."""
        skip = {"shard", "num_shards", "threads", "progress", "variant"}
        if not self.shape_ranges:  # the paper's ranges: manifests as they were before the option
            skip.add("shape_ranges")
        if not self.distortion:  # a pinhole camera: manifests as they were before the option
            skip |= {"distortion", "distortion_oversample"}
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in skip}
