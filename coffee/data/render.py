"""Ray-traced renders of a mesh with mitsuba 3: image with hard self-cast shadows and a camera-z depth map.

The scene is built in the OpenCV camera frame (x right, y down, z forward): the caller moves the mesh into
the camera frame, and the mitsuba sensor sits at the origin looking down +z with ``up = -y``, for which
mitsuba's camera frame coincides with OpenCV's. The sun is a ``directional`` emitter whose ``direction``
is the way light travels, ``-sun``. Two passes per frame:

- the image: ``direct`` integrator (the sun is a delta light, so one shadow ray per sample gives exact hard
  shadows), ``spp`` samples per pixel for antialiasing, box filter so that silhouettes stay one pixel sharp;
- the depth: ``aov`` integrator's world position (= camera position here) at exactly one sample at each
  pixel centre (``stratified`` sampler without jitter), so depth is the camera z of the surface seen
  through the centre of the pixel, with no blending across silhouettes, and 0 where the ray misses.

The BSDF is Lambertian with a low albedo (a regolith stand-in: a Hapke or Lommel-Seeliger law would need
a Python BSDF plugin, far too slow in the scalar variant). The sun irradiance is set so that a surface
facing the sun has radiance ``peak``. Optional sensor noise: shot noise (Poisson at ``full_well``
electrons for radiance 1), Gaussian read noise, and quantisation to ``bit_depth`` bits (8 or 16).

A camera with lens distortion (``RenderSettings.distortion``, OpenCV's ``k1 k2 p1 p2 [k3]``,
``coffee.geometry.distortion``) is rendered as a pinhole frame that covers the distorted field at
``distortion_oversample`` times the resolution, then resampled: each output pixel is the mean of
``oversample x oversample`` samples spread over its own (distorted) footprint, each taken bilinearly where
its ray meets the pinhole frame; the depth is read at the ray through the pixel's centre (nearest).
Noise comes after the resampling, per output pixel.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import tempfile
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coffee.geometry.rotation import pose_matrix

__all__ = [
    "BIT_DEPTHS",
    "RenderSettings",
    "Renderer",
    "add_sensor_noise",
    "intrinsics",
    "quantised_dtype",
    "render_frame",
    "select_variant",
]

VARIANT_ENV = "COFFEE_MITSUBA_VARIANT"
BIT_DEPTHS = (8, 16)
_PREFERENCE = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")

_PROBE = textwrap.dedent(
    """
    import mitsuba as mi, numpy as np, sys
    mi.set_variant(sys.argv[1])
    s = mi.load_dict({"type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8,
                   "rfilter": {"type": "box"}}, "sampler": {"type": "independent", "sample_count": 2}},
        "sun": {"type": "directional", "direction": [0, 0, 1]},
        "ball": {"type": "sphere", "center": [0, 0, 3]}})
    img = np.array(mi.render(s))
    print("ok" if np.isfinite(img).all() else "nan")
    """
)


@functools.cache
def _probe(variant: str) -> bool:
    """Render a tiny scene with ``variant`` in a subprocess: an LLVM backend that aborts cannot kill us.

    Uses an empty Dr.Jit kernel cache so that a cached kernel cannot hide a compiler failure.
    """
    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home)
        try:
            out = subprocess.run(
                [sys.executable, "-c", _PROBE, variant], env=env, capture_output=True, text=True, timeout=120
            )
        except subprocess.TimeoutExpired:
            return False
    return out.returncode == 0 and out.stdout.strip().endswith("ok")


def select_variant(preferred: str | None = None) -> str:
    """Choose and set the mitsuba variant: ``preferred``, else ``$COFFEE_MITSUBA_VARIANT``, else the first
    of cuda_ad_rgb, llvm_ad_rgb, scalar_rgb that renders (each probed once per process, in a subprocess).

    An explicit choice (argument or environment variable) is used without probing and fails loudly if
    mitsuba does not ship it. Returns the variant's name.
    """
    import mitsuba as mi

    variant = _select(preferred or os.environ.get(VARIANT_ENV) or None)
    if mi.variant() != variant:
        mi.set_variant(variant)
    return variant


@functools.cache
def _select(choice: str | None) -> str:
    import mitsuba as mi

    if choice:
        if choice not in mi.variants():
            raise ValueError(f"mitsuba variant {choice!r} is not available; choose one of {mi.variants()}")
        mi.set_variant(choice)
        return choice
    for variant in _PREFERENCE:
        if variant not in mi.variants():
            continue
        if variant.startswith("cuda") and not _has_cuda():
            continue
        if variant.startswith("scalar") or _probe(variant):
            mi.set_variant(variant)
            return variant
    raise RuntimeError(f"no usable mitsuba RGB variant among {mi.variants()}")


def _has_cuda() -> bool:
    """A cheap pre-check (no torch import, no CUDA context) before probing the cuda variant."""
    import ctypes.util

    return Path("/dev/nvidia0").exists() or ctypes.util.find_library("cuda") is not None


def intrinsics(image_size: int | tuple[int, int], fov_deg: float = 53.13) -> np.ndarray:
    """A (3,3) pinhole K with square pixels, vertical field of view ``fov_deg`` and the principal point at
    the image centre ((W-1)/2, (H-1)/2 in coordinates whose origin is the top-left pixel centre)."""
    H, W = (image_size, image_size) if isinstance(image_size, int) else image_size
    f = 0.5 * H / np.tan(np.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class RenderSettings:
    """How frames are rendered.

    Attributes:
        spp: samples per pixel of the image pass (antialiasing only: shadows from a delta sun are exact).
        albedo: Lambertian reflectance of the regolith.
        peak: radiance of a surface facing the sun, in [0, 1] image units.
        noise: add shot + read noise and quantise to ``bit_depth`` bits.
        full_well: electrons at radiance 1 (shot noise sigma = sqrt(x * full_well) / full_well).
        read_noise: Gaussian read noise sigma, image units.
        bit_depth: sensor quantisation with noise on, 8 or 16 bits (the generator stores uint8 / uint16).
        variant: mitsuba variant override (None: automatic, see ``select_variant``).
        distortion: the camera's lens distortion ``k1 k2 p1 p2 [k3]`` (OpenCV's model); empty: a pinhole.
        distortion_oversample: with distortion, the pinhole render's resolution over the output's, and the
            samples per output pixel along each axis.

    Raises:
        ValueError: for a ``bit_depth`` other than 8 or 16, or a distortion of another length than 4 or 5.
    """

    spp: int = 8
    albedo: float = 0.12
    peak: float = 0.9
    noise: bool = True
    full_well: float = 4000.0
    read_noise: float = 0.004
    bit_depth: int = 8
    variant: str | None = None
    distortion: tuple[float, ...] = ()
    distortion_oversample: int = 2

    def __post_init__(self) -> None:
        if self.bit_depth not in BIT_DEPTHS:
            raise ValueError(f"bit_depth must be one of {BIT_DEPTHS}, got {self.bit_depth!r}")
        dist = tuple(float(v) for v in (self.distortion or ()))
        if len(dist) not in (0, 4, 5) or not np.isfinite(dist).all():
            raise ValueError(f"distortion must be empty or k1 k2 p1 p2 [k3] (4 or 5 numbers), got {dist}")
        object.__setattr__(self, "distortion", dist)  # frozen: a list from a config becomes a tuple
        if int(self.distortion_oversample) < 1:
            raise ValueError(f"distortion_oversample must be >= 1, got {self.distortion_oversample}")


def add_sensor_noise(
    image: np.ndarray,
    rng: np.random.Generator,
    full_well: float,
    read_noise: float,
    bit_depth: int = 8,
) -> np.ndarray:
    """Shot noise (Poisson), Gaussian read noise, clipping and quantisation of an (H,W) image.

    Returns float32 in [0,1] on the ``2**bit_depth - 1`` levels, so that ``round(x * levels)`` recovers
    the stored integer exactly.
    """
    levels = float(2**bit_depth - 1)
    electrons = rng.poisson(np.clip(image, 0.0, None) * full_well).astype(np.float64)
    noisy = electrons / full_well + rng.normal(0.0, read_noise, size=image.shape)
    return (np.round(np.clip(noisy, 0.0, 1.0) * levels) / levels).astype(np.float32)


def quantised_dtype(bit_depth: int) -> type[np.unsignedinteger]:
    """The integer type that stores a frame of ``bit_depth`` bits (8: uint8, 16: uint16)."""
    if bit_depth not in BIT_DEPTHS:
        raise ValueError(f"bit_depth must be one of {BIT_DEPTHS}, got {bit_depth!r}")
    return np.uint8 if bit_depth == 8 else np.uint16


class Renderer:
    """Renders frames of one mesh under changing poses; the scenes are built once and re-posed.

    The mesh stays in its body frame and the camera and the sun move around it: each frame only updates
    the sensor's and the emitter's transforms (building a scene, i.e. its BVH, costs far more than
    tracing a small image).

    Args:
        vertices: (V,3) body-frame vertices.
        faces: (F,3) triangle indices.
        settings: ``RenderSettings``.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, settings: RenderSettings | None = None):
        self.settings = settings or RenderSettings()
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.uint32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (V,3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be (F,3), got {self.faces.shape}")
        if len(self.faces) and int(self.faces.max()) >= len(self.vertices):
            raise ValueError(f"faces index vertex {int(self.faces.max())} of {len(self.vertices)}")
        self.variant = select_variant(self.settings.variant)
        self._mesh_obj = None
        self._scenes: dict[tuple[int, int], tuple] = {}
        self._lens_maps: dict[tuple, tuple] = {}

    def _mesh(self):
        import drjit as dr
        import mitsuba as mi

        if self._mesh_obj is not None:
            return self._mesh_obj
        s = self.settings
        props = mi.Properties()
        props["bsdf"] = mi.load_dict(
            {"type": "diffuse", "reflectance": {"type": "rgb", "value": [s.albedo] * 3}}
        )
        verts = self.vertices.astype(np.float32)
        mesh = mi.Mesh("asteroid", len(verts), len(self.faces), props, has_vertex_normals=True)
        params = mi.traverse(mesh)
        if self.variant.startswith("scalar"):
            params["vertex_positions"] = dr.scalar.ArrayXf(verts.ravel())
            params["faces"] = dr.scalar.ArrayXu(self.faces.ravel())
        else:
            params["vertex_positions"] = mi.Float(verts.ravel())
            params["faces"] = mi.UInt32(self.faces.ravel())
        params.update()
        mesh.recompute_vertex_normals()  # smooth shading normals; shadows come from the true geometry
        self._mesh_obj = mesh
        return mesh

    def _scene_pair(self, H: int, W: int):
        import mitsuba as mi

        if (H, W) in self._scenes:
            return self._scenes[(H, W)]
        s = self.settings

        def scene(integrator: dict, sampler: dict):
            sc = mi.load_dict(
                {
                    "type": "scene",
                    "integrator": integrator,
                    "sensor": {
                        "type": "perspective",
                        "fov": 30.0,
                        "fov_axis": "x",
                        "near_clip": 1e-3,
                        "far_clip": 1e4,
                        "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"}},
                        "sampler": sampler,
                    },
                    "sun": {
                        "type": "directional",
                        "direction": [0.0, 0.0, 1.0],
                        "irradiance": float(np.pi * s.peak / s.albedo),
                    },
                    "asteroid": self._mesh(),
                }
            )
            return sc, mi.traverse(sc)

        image = scene({"type": "direct"}, {"type": "independent", "sample_count": int(s.spp)})
        depth = scene(
            {"type": "aov", "aovs": "pp:position,nn:geo_normal"},
            {"type": "stratified", "sample_count": 1, "jitter": False},
        )
        self._scenes[(H, W)] = (image, depth)
        return image, depth

    def render(
        self,
        R: np.ndarray,
        t: np.ndarray,
        K: np.ndarray,
        sun: np.ndarray,
        image_size: tuple[int, int],
        seed: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render the mesh posed by ``X_cam = R @ X_body + t``.

        Args:
            R: (3,3) body-to-camera rotation.
            t: (3,) body origin in the camera frame (z > 0: in front of the camera).
            K: (3,3) intrinsics, square pixels (fx == fy), no skew.
            sun: (3,) unit vector towards the sun in the camera frame.
            image_size: (H, W).
            seed: seeds the sampler and the sensor noise.

        Returns:
            image (H,W) float32 in [0,1], depth (H,W) float32 camera z, 0 where there is no surface.
            With ``settings.distortion``, both as the distorted camera records them.
        """
        H, W = (int(v) for v in image_size)
        s = self.settings
        if s.distortion:
            image, depth = self._render_distorted(R, t, K, sun, (H, W), seed)
        else:
            image, depth = self._render_pinhole(R, t, K, sun, (H, W), seed)
        if s.noise:
            image = add_sensor_noise(
                image, np.random.default_rng(seed), s.full_well, s.read_noise, s.bit_depth
            )
        return image.astype(np.float32), depth

    def _lens_map(self, K: np.ndarray, size: tuple[int, int]) -> tuple:
        """The pinhole render that covers the distorted frame, and where each output sample falls in it.

        Returns ``(K_pin, (H_pin, W_pin), samples (H,W,o*o,2), centres (H,W,2))``: xy pixels of the pinhole
        render, of ``o x o`` samples spread over each output pixel and of each output pixel's centre.
        """
        import torch

        from coffee.geometry.distortion import undistort_points

        key = (tuple(np.round(K, 12).ravel()), size)
        if key in self._lens_maps:
            return self._lens_maps[key]
        H, W = size
        o = int(self.settings.distortion_oversample)
        sub = (np.arange(o) + 0.5) / o - 0.5
        ys, xs = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
        grid = np.stack(
            [
                (xs[..., None, None] + sub[None, None, None, :]).repeat(o, 2),
                (ys[..., None, None] + sub[None, None, :, None]).repeat(o, 3),
            ],
            -1,
        ).reshape(H, W, o * o, 2)
        pts = np.concatenate([grid.reshape(-1, 2), np.stack([xs, ys], -1).reshape(-1, 2)])
        K_t = torch.from_numpy(K)[None]
        dist_t = torch.tensor(self.settings.distortion, dtype=torch.float64)[None]
        ideal = undistort_points(torch.from_numpy(pts)[None], K_t, dist_t)[0].numpy()
        lo = np.floor(ideal.min(0)) - 2.0
        hi = np.ceil(ideal.max(0)) + 2.0
        # The pinhole render: the same focal length o times over, its origin at `lo`.
        scale = float(o)
        W_pin, H_pin = (int(np.ceil(scale * (hi - lo)[i])) + 1 for i in (0, 1))
        K_pin = np.diag([scale, scale, 1.0]) @ K
        K_pin[:2, 2] = scale * (K[:2, 2] - lo)
        where = scale * (ideal - lo)
        n = H * W * o * o
        out = (K_pin, (H_pin, W_pin), where[:n].reshape(H, W, o * o, 2), where[n:].reshape(H, W, 2))
        self._lens_maps[key] = out
        return out

    def _render_distorted(self, R, t, K, sun, size: tuple[int, int], seed: int):
        import cv2

        K = np.asarray(K, dtype=np.float64)
        K_pin, size_pin, samples, centres = self._lens_map(K, size)
        image, depth = self._render_pinhole(R, t, K_pin, sun, size_pin, seed)
        H, W = size
        o2 = samples.shape[2]
        maps = samples.transpose(0, 2, 1, 3).reshape(H * o2, W, 2).astype(np.float32)
        taken = cv2.remap(image.astype(np.float32), maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)
        out = taken.reshape(H, o2, W).mean(1).astype(np.float64)
        c = centres.astype(np.float32)
        # Nearest: a depth never blends across a silhouette.
        z = cv2.remap(depth, c[..., 0], c[..., 1], cv2.INTER_NEAREST)
        return np.clip(out, 0.0, 1.0), z.astype(np.float32)

    def _render_pinhole(self, R, t, K, sun, size: tuple[int, int], seed: int):
        """The noise-free pinhole frame: image (H,W) float64 in [0, 1] and depth (H,W) float32."""
        import mitsuba as mi

        H, W = size
        K = np.asarray(K, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(3)
        if K.shape != (3, 3) or abs(K[0, 1]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]):
            raise ValueError(f"K must be a (3,3) pinhole matrix without skew, got {K.tolist()}")
        if not np.isclose(K[0, 0], K[1, 1], rtol=1e-6):
            raise ValueError(f"the renderer needs square pixels (fx == fy), got fx={K[0, 0]}, fy={K[1, 1]}")
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"R must be a (3,3) rotation matrix, got {R.tolist()}")
        sun = np.asarray(sun, dtype=np.float64).reshape(3)
        sun = sun / np.linalg.norm(sun)
        x_fov = float(np.degrees(2.0 * np.arctan(W / (2.0 * K[0, 0]))))
        # Mitsuba's image centre is our ((W-1)/2, (H-1)/2); an offset of +o moves the image by -o * size.
        off_x = -(K[0, 2] - (W - 1) / 2.0) / W
        off_y = -(K[1, 2] - (H - 1) / 2.0) / H
        # Camera-to-body pose; mitsuba's camera frame is (x left, y up, z forward) = OpenCV diag(-1,-1,1).
        sensor_to_world = pose_matrix(R.T, -R.T @ t) @ np.diag([-1.0, -1.0, 1.0, 1.0])
        light = R.T @ -sun  # the way light travels, in the body frame
        helper = [1.0, 0.0, 0.0] if abs(light[0]) < 0.9 else [0.0, 1.0, 0.0]
        T = mi.ScalarTransform4f if self.variant.startswith("scalar") else mi.Transform4f
        sensor_tf = T(sensor_to_world.tolist())
        sun_tf = T().look_at(origin=[0.0, 0.0, 0.0], target=light.tolist(), up=helper)
        (img_scene, img_params), (aov_scene, aov_params) = self._scene_pair(H, W)
        for params in (img_params, aov_params):
            params["sensor.x_fov"] = x_fov
            params["sensor.principal_point_offset_x"] = float(off_x)
            params["sensor.principal_point_offset_y"] = float(off_y)
            params["sensor.to_world"] = sensor_tf
            params["sun.to_world"] = sun_tf
            params.update()
        image = np.array(mi.render(img_scene, seed=int(seed)), dtype=np.float64)[..., 0]
        aov = np.array(mi.render(aov_scene), dtype=np.float64)
        hit = np.linalg.norm(aov[..., 3:6], axis=-1) > 0.5  # misses have a zero normal
        z = aov[..., :3] @ R[2] + t[2]  # body-frame hit point -> camera z
        depth = np.where(hit, z, 0.0).astype(np.float32)
        return np.clip(image, 0.0, 1.0), depth


def render_frame(
    vertices: np.ndarray,
    faces: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    sun: np.ndarray,
    image_size: tuple[int, int],
    settings: RenderSettings | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """One-call form of ``Renderer(vertices, faces, settings).render(R, t, K, sun, image_size, seed)``."""
    return Renderer(vertices, faces, settings).render(R, t, K, sun, image_size, seed)
