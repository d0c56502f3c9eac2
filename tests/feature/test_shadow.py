"""Shadow keypoint detector on analytic scenes that the test ray-casts itself.

Scene: a pinhole camera at the origin looks at an infinite plane through (0, 0, Z0); boxes or upright
cylinders stand on the plane. The plane's normal is the half-vector between the directions to the camera
and to the sun, so both see it. Every lit surface is drawn at ``LIT``, every surface that faces away from
the sun or lies in a cast shadow at ``DARK`` (flat shading: exact, no Lambert gradients), supersampled for
antialiasing.

Ground truth is pure geometry: a box's casting edges are its top edges whose neighbouring wall faces away
from the sun (the terminator); a cylinder's are the half of its top rim above the wall that faces away
from the sun (a curved edge, drawn as a fine polyline) and the two generatrices where the wall turns from
the sun (its silhouette lines as seen from the sun). The shadow of a casting point ``T`` on the plane,
``T + lambda * D``, is the shadow's far end (for the cylinder, the rim's shadow; a generatrix's shadow is
the shadow's side, which starts at the cylinder's foot), and ``|proj(T + lambda D) - proj(T)|`` is the
analytic shadow length seen from the keypoint at ``proj(T)``.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from coffee.feature import ShadowKeypointDetector, ShadowKeypoints, detect_shadow_keypoints

LIT, DARK = 0.8, 0.08


@pytest.fixture(autouse=True)
def _one_thread():
    """These images are tiny: on a loaded 2-core machine torch's thread pool only adds barrier waits."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


F_PX, Z0 = 600.0, 40.0


@dataclass(frozen=True)
class Box:
    u: float  # base centre in the plane's frame (scene units)
    v: float
    half_u: float
    half_v: float
    height: float
    angle: float  # rotation about the plane normal, radians


@dataclass(frozen=True)
class Cylinder:
    u: float  # base centre in the plane's frame (scene units)
    v: float
    radius: float
    height: float  # the axis is the plane's normal


@dataclass
class Scene:
    image: torch.Tensor  # (1,1,H,W) float64
    K: torch.Tensor  # (1,3,3)
    sun: torch.Tensor  # (1,3)
    casting: list[tuple[np.ndarray, np.ndarray]]  # 3-D casting edges (A, B), curved ones as polylines
    # Each casting segment's stretch (t0, t1) of its whole edge, in [0, 1], and the part of the edge at
    # either end where shadow sizes are not checked (the ray may leave through the shadow's side there;
    # along a rim, whose shadow's far end turns edge-on to the camera towards the rim's ends, more so).
    # None for a cylinder's generatrix: its shadow is the shadow's side, along which the light runs, so
    # it has no step across the light to recall and no shadow size.
    span: list[tuple[float, float, float] | None]
    far: list[tuple[np.ndarray, np.ndarray]]  # shadows on the plane of the top edges (the far ends)


def _sun_for_phase(phase_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector towards the sun at ``phase_deg`` from the direction towards the camera (0, 0, -1)."""
    ph, az = math.radians(phase_deg), math.radians(azimuth_deg)
    return np.array([math.sin(ph) * math.cos(az), math.sin(ph) * math.sin(az), -math.cos(ph)])


def _box_frame(box: Box, origin: np.ndarray, e1: np.ndarray, e2: np.ndarray, n: np.ndarray):
    c, s = math.cos(box.angle), math.sin(box.angle)
    a1 = c * e1 + s * e2
    a2 = np.cross(n, a1)
    R = np.stack([a1, a2, n], 1)  # columns: local axes in camera coordinates
    base = origin + box.u * e1 + box.v * e2
    lo = np.array([-box.half_u, -box.half_v, 0.0])
    hi = np.array([box.half_u, box.half_v, box.height])
    return R, base, lo, hi


def _hit_box(o: np.ndarray, d: np.ndarray, R, base, lo, hi):
    """Slab test for rays o + t d (o (M,3) or (3,), d (M,3)): entry t (inf on a miss) and face normal."""
    ol = (o - base) @ R
    dl = d @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - ol) / dl
        t2 = (hi - ol) / dl
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    tnear = np.minimum(t1, t2)
    tfar = np.maximum(t1, t2)
    t_in = tnear.max(1)
    t_out = tfar.min(1)
    axis = tnear.argmax(1)
    hit = (t_in <= t_out) & (t_out > 1e-9)
    t = np.where(hit, np.maximum(t_in, 0.0), np.inf)
    normal_local = np.zeros_like(dl)
    normal_local[np.arange(len(dl)), axis] = -np.sign(dl[np.arange(len(dl)), axis])
    return t, normal_local @ R.T


def _cylinder_frame(cyl: Cylinder, origin: np.ndarray, e1: np.ndarray, e2: np.ndarray, n: np.ndarray):
    R = np.stack([e1, e2, n], 1)  # columns: local axes in camera coordinates, z along the axis
    return R, origin + cyl.u * e1 + cyl.v * e2, cyl.radius, cyl.height


def _hit_cylinder(o: np.ndarray, d: np.ndarray, R, base, radius, height):
    """Rays o + t d against a capped upright cylinder: entry t (inf on a miss) and outward normal.

    Ray origins lie outside the solid (the camera, or surface points nudged along their normal).
    """
    dl = d @ R
    ol = np.broadcast_to((o - base) @ R, dl.shape)
    # Wall: |xy(t)| = radius, entry root, between foot and top.
    a = dl[:, 0] ** 2 + dl[:, 1] ** 2
    b = 2 * (ol[:, 0] * dl[:, 0] + ol[:, 1] * dl[:, 1])
    c = ol[:, 0] ** 2 + ol[:, 1] ** 2 - radius**2
    disc = b * b - 4 * a * c
    ok = (a > 1e-15) & (disc >= 0)
    t_wall = np.where(ok, (-b - np.sqrt(np.where(ok, disc, 0))) / (2 * np.where(ok, a, 1)), np.inf)
    z = ol[:, 2] + t_wall * dl[:, 2]
    wall = ok & (t_wall > 1e-9) & (z >= 0) & (z <= height)
    t = np.where(wall, t_wall, np.inf)
    normal_local = np.zeros_like(dl)
    normal_local[:, :2] = np.where(wall[:, None], (ol[:, :2] + t_wall[:, None] * dl[:, :2]) / radius, 0)
    # Top and bottom caps.
    for z_cap, n_z in ((height, 1.0), (0.0, -1.0)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cap = (z_cap - ol[:, 2]) / dl[:, 2]
        xy = ol[:, :2] + np.where(np.isfinite(t_cap), t_cap, 0)[:, None] * dl[:, :2]
        cap = np.isfinite(t_cap) & (t_cap > 1e-9) & ((xy**2).sum(1) <= radius**2) & (t_cap < t)
        t = np.where(cap, t_cap, t)
        normal_local[cap] = (0.0, 0.0, n_z)
    return t, normal_local @ R.T


def _cylinder_casting_edges(R, base, radius, height, sun: np.ndarray, segments: int = 48):
    """Casting edges of a cylinder: its top rim's half above the wall that faces away from the sun, as a
    polyline, then the two generatrices where the wall turns from the sun (foot to top)."""
    s = R.T @ sun
    phi_sun = math.atan2(s[1], s[0])  # the sun's azimuth about the axis
    phis = phi_sun + np.linspace(math.pi / 2, 3 * math.pi / 2, segments + 1)
    rim = [base + R @ np.array([radius * math.cos(f), radius * math.sin(f), height]) for f in phis]
    edges = list(itertools.pairwise(rim))
    for f in (phi_sun - math.pi / 2, phi_sun + math.pi / 2):
        foot = base + R @ np.array([radius * math.cos(f), radius * math.sin(f), 0.0])
        edges.append((foot, foot + height * R[:, 2]))
    return edges, segments


@functools.lru_cache(maxsize=8)
def render_scene(
    phase_deg: float,
    azimuth_deg: float,
    occluders: tuple[Box | Cylinder, ...],
    size: int = 128,
    supersample: int = 3,
) -> Scene:
    sun = _sun_for_phase(phase_deg, azimuth_deg)
    D = -sun
    to_cam = np.array([0.0, 0.0, -1.0])
    n = (to_cam + sun) / np.linalg.norm(to_cam + sun)
    # Plane frame: e1 = the light's direction along the plane, e2 across it (occluders set apart along
    # e2 never shadow each other).
    e1 = D - (D @ n) * n
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    origin = np.array([0.0, 0.0, Z0])
    c = (size - 1) / 2
    K = np.array([[F_PX, 0, c], [0, F_PX, c], [0, 0, 1.0]])

    s = supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    ys, xs = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    shape = (size, size, s, s)
    xs = np.broadcast_to(xs[..., None, None] + offs[None, None, None, :], shape).reshape(-1)
    ys = np.broadcast_to(ys[..., None, None] + offs[None, None, :, None], shape).reshape(-1)
    rays = np.stack([(xs - c) / F_PX, (ys - c) / F_PX, np.ones_like(xs)], 1)

    solids = []  # (hit function, frame) per occluder
    for occ in occluders:
        if isinstance(occ, Box):
            solids.append((_hit_box, _box_frame(occ, origin, e1, e2, n)))
        else:
            solids.append((_hit_cylinder, _cylinder_frame(occ, origin, e1, e2, n)))
    t_plane = (n @ origin) / (rays @ n)
    assert bool((t_plane > 0).all()), "the plane must fill the view"
    t_best = t_plane.copy()
    normal = np.tile(n, (len(rays), 1))
    for hit, fr in solids:
        t, nb = hit(np.zeros(3), rays, *fr)
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        normal = np.where(closer[:, None], nb, normal)
    X = rays * t_best[:, None]
    lit = normal @ sun > 1e-9
    shadow_o = X + 1e-7 * normal
    for hit, fr in solids:
        t, _ = hit(shadow_o, np.tile(sun, (len(X), 1)), *fr)
        lit &= ~np.isfinite(t)
    value = np.where(lit, LIT, DARK).reshape(size, size, s * s).mean(-1)

    def on_plane(P: np.ndarray) -> np.ndarray:
        return P + ((n @ (origin - P)) / (n @ D)) * D

    casting, span, far = [], [], []
    for hit, fr in solids:
        if hit is _hit_cylinder:
            edges, rim = _cylinder_casting_edges(*fr, sun)
            casting += edges
            span += [(i / rim, (i + 1) / rim, 0.25) for i in range(rim)] + [None] * (len(edges) - rim)
            far += [(on_plane(A), on_plane(B)) for A, B in edges[:rim]]
            continue
        R, base, lo, hi = fr
        h = hi[2]
        corners = [np.array([lo[0], lo[1]]), np.array([hi[0], lo[1]]), np.array([hi[0], hi[1]])]
        corners.append(np.array([lo[0], hi[1]]))
        for i in range(4):
            a, b = corners[i], corners[(i + 1) % 4]
            mid = (a + b) / 2
            outward = np.array([np.sign(mid[0]) if abs(mid[0]) > 1e-12 else 0, 0.0, 0.0])
            if abs(mid[1]) > 1e-12:
                outward = np.array([0.0, np.sign(mid[1]), 0.0])
            if (R @ outward) @ sun <= 0:  # the wall below this top edge is in its own shadow
                A = base + R @ np.array([a[0], a[1], h])
                B = base + R @ np.array([b[0], b[1], h])
                casting.append((A, B))
                span.append((0.0, 1.0, 0.1))
                far.append((on_plane(A), on_plane(B)))
    return Scene(
        image=torch.from_numpy(value)[None, None],
        K=torch.from_numpy(K)[None],
        sun=torch.from_numpy(sun)[None],
        casting=casting,
        span=span,
        far=far,
    )


def _project(K: np.ndarray, P: np.ndarray) -> np.ndarray:
    q = P @ K.T
    return q[..., :2] / q[..., 2:]


def _segment_distance(points: np.ndarray, segments: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Distance of (N,2) points to the nearest of the 2-D segments."""
    best = np.full(len(points), np.inf)
    for a, b in segments:
        ab = b - a
        t = np.clip(((points - a) @ ab) / (ab @ ab), 0, 1)
        best = np.minimum(best, np.linalg.norm(points - (a + t[:, None] * ab), axis=1))
    return best


def _crossing_sine(K: np.ndarray, sun: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """|sin| of the angle at which the image light direction crosses the 2-D segment a-b (at its middle)."""
    v_h = K @ -sun
    d = v_h[:2] - v_h[2] * (a + b) / 2
    e = (b - a) / np.linalg.norm(b - a)
    return float(abs(d[0] * e[1] - d[1] * e[0]) / np.linalg.norm(d))


def _boxes_for(phase_deg: float) -> tuple[Box, ...]:
    # Heights chosen so that the shadows are 15-35 px long whatever the phase.
    h = 1.6 / math.tan(math.radians(phase_deg) / 2)
    return (
        Box(-0.6, -1.2, 0.55, 0.45, h, 0.5),
        Box(0.2, 1.1, 0.4, 0.6, 0.8 * h, -0.3),
    )


def _cylinders_for(phase_deg: float) -> tuple[Cylinder, ...]:
    # As for the boxes: shadows 15-35 px long whatever the phase, the cylinders apart across the light.
    h = 1.6 / math.tan(math.radians(phase_deg) / 2)
    return (Cylinder(-0.4, -1.3, 0.7, h), Cylinder(0.3, 1.3, 0.55, 0.8 * h))


def _check_scene(scene: Scene, result: ShadowKeypoints, coverage: float = 1.5) -> None:
    K = scene.K[0].numpy()
    kp = result.keypoints[0][result.mask[0]].detach().double().numpy()
    size = result.shadow_size[0][result.mask[0]].detach().double().numpy()
    assert len(kp) >= 10, f"only {len(kp)} keypoints"
    cast2d = [(_project(K, A), _project(K, B)) for A, B in scene.casting]
    far2d = [(_project(K, A), _project(K, B)) for A, B in scene.far]

    dist_cast = _segment_distance(kp, cast2d)
    assert dist_cast.max() <= 1.5, f"keypoints off the casting edges by up to {dist_cast.max():.2f} px"
    dist_far = _segment_distance(kp, far2d)
    assert dist_far.min() > 3.0, f"a keypoint sits {dist_far.min():.2f} px from a shadow's far end"

    # Recall: the interior of every casting edge is found, unless the light grazes it in the image (then
    # its shadow is a sliver along the edge, not a lit-to-dark step).
    crossed = [_crossing_sine(K, scene.sun[0].numpy(), a2, b2) >= 0.5 for a2, b2 in cast2d]
    for (a2, b2), ok, sp in zip(cast2d, crossed, scene.span):
        if not ok or sp is None:
            continue
        length = np.linalg.norm(b2 - a2)
        ts = np.linspace(0.15, 0.85, max(3, int(length)))
        samples = a2 + ts[:, None] * (b2 - a2)
        near = np.linalg.norm(samples[:, None] - kp[None], axis=-1).min(1)
        assert (near <= coverage).mean() >= 0.8, f"casting edge {a2}-{b2} poorly covered"

    # Shadow sizes against the analytic length from the nearest casting point.
    D = -scene.sun[0].numpy()
    origin = np.array([0.0, 0.0, Z0])
    to_cam = np.array([0.0, 0.0, -1.0])
    n = (to_cam - D) / np.linalg.norm(to_cam - D)
    checked = 0
    for p, s in zip(kp, size):
        best = (np.inf, -1.0, 0.0, None)
        for (A, B), sp, ok in zip(scene.casting, scene.span, crossed):
            if not ok and sp is not None:
                continue  # along a grazed edge, 1 px across it is several px along the ray
            t0, t1, margin = sp or (-1.0, -1.0, 0.0)  # a generatrix: skip the keypoints nearest to it
            ts = np.linspace(0, 1, 401)
            P = A + ts[:, None] * (B - A)
            dd = np.linalg.norm(_project(K, P) - p, axis=1)
            i = int(dd.argmin())
            if dd[i] < best[0]:
                best = (dd[i], t0 + ts[i] * (t1 - t0), margin, P[i])
        _, t, margin, P = best
        if not margin <= t <= 1 - margin:
            continue  # near a corner (an end of the edge) the ray may leave through the shadow's side
        S = P + ((n @ (origin - P)) / (n @ D)) * D
        truth = np.linalg.norm(_project(K, S) - _project(K, P))
        assert abs(s - truth) <= 0.1 * truth, f"shadow size {s:.2f} px vs analytic {truth:.2f} px at {p}"
        checked += 1
    assert checked >= 5


@pytest.mark.parametrize(
    ("phase", "azimuth"),
    [(30, 20), (60, 200), (90, 110), (90, -35), (130, 60)],
    ids=["phase30-Dz>0", "phase60-Dz>0", "phase90-Dz=0", "phase90-Dz=0-b", "phase130-Dz<0"],
)
def test_analytic_box_scenes(phase: float, azimuth: float) -> None:
    scene = render_scene(phase, azimuth, _boxes_for(phase))
    sign = -scene.sun[0, 2].item()
    assert (sign > 1e-9) if phase < 90 else (sign < -1e-9) if phase > 90 else abs(sign) < 1e-12
    result = detect_shadow_keypoints(scene.image, scene.K, scene.sun, max_keypoints=4096, nms_radius=0)
    _check_scene(scene, result)


@pytest.mark.parametrize(
    ("phase", "azimuth"),
    [(30, 20), (60, 200), (90, 110), (130, 60)],
    ids=["phase30-Dz>0", "phase60-Dz>0", "phase90-Dz=0", "phase130-Dz<0"],
)
def test_analytic_cylinder_scenes(phase: float, azimuth: float) -> None:
    """A curved casting edge: keypoints follow the top rim's casting half (and the silhouette lines)."""
    scene = render_scene(phase, azimuth, _cylinders_for(phase))
    result = detect_shadow_keypoints(scene.image, scene.K, scene.sun, max_keypoints=4096, nms_radius=0)
    _check_scene(scene, result)


@pytest.mark.parametrize(("phase", "radius"), [(30, 1), (90, 2), (130, 1)])
def test_nms_spaces_keypoints_along_the_casting_edges(phase: float, radius: int) -> None:
    scene = render_scene(phase, 20.0, _boxes_for(phase))
    dense = detect_shadow_keypoints(scene.image, scene.K, scene.sun, max_keypoints=4096, nms_radius=0)
    result = detect_shadow_keypoints(scene.image, scene.K, scene.sun, max_keypoints=4096, nms_radius=radius)
    # Same geometry, with the edges covered every few pixels instead of every pixel.
    _check_scene(scene, result, coverage=1.5 + radius)
    n, n_dense = int(result.mask.sum()), int(dense.mask.sum())
    assert n < 0.7 * n_dense, f"NMS kept {n} of {n_dense} keypoints"
    # Kept sites lie more than `radius` px apart (Chebyshev); sub-pixel refinement then moves each by at
    # most half a pixel per axis.
    kp = result.keypoints[0][result.mask[0]]
    cheb = (kp[:, None] - kp[None]).abs().amax(-1) + torch.eye(len(kp), dtype=kp.dtype) * 1e9
    assert float(cheb.min()) > radius - 1e-6


def test_rotating_sun_about_optical_axis_rotates_keypoints() -> None:
    """Rotate image and sun by 90 degrees about z (principal point centred): keypoints rotate with them."""
    scene = render_scene(60, 200, _boxes_for(60))
    W = scene.image.shape[-1]
    ref = detect_shadow_keypoints(scene.image, scene.K, scene.sun)
    # torch.rot90: out[y, x] = in[x, W-1-y], i.e. in-pixel (x', y') lands at (y', W-1-x');
    # in camera coordinates (X, Y, Z) -> (Y, -X, Z).
    image = torch.rot90(scene.image, 1, dims=(-2, -1))
    sun = torch.stack([scene.sun[:, 1], -scene.sun[:, 0], scene.sun[:, 2]], -1)
    rot = detect_shadow_keypoints(image, scene.K, sun)
    kp_ref = ref.keypoints[0][ref.mask[0]]
    expected = torch.stack([kp_ref[:, 1], W - 1 - kp_ref[:, 0]], -1)
    got = rot.keypoints[0][rot.mask[0]]
    assert abs(len(got) - len(expected)) <= 2
    dist, nearest = torch.cdist(expected, got).min(1)
    assert float((dist < 1e-3).double().mean()) >= 0.95
    close = dist < 1e-3
    torch.testing.assert_close(
        rot.shadow_size[0][rot.mask[0]][nearest[close]],
        ref.shadow_size[0][ref.mask[0]][close],
        atol=1e-3,
        rtol=0,
    )


def _step_image(dtype: torch.dtype, size: int = 16) -> torch.Tensor:
    """Lit texture with a dark band across x (light travels +x): one casting edge, one far end."""
    g = torch.Generator().manual_seed(1)
    x = torch.arange(size, dtype=dtype)
    band = torch.sigmoid((x - 4.3) * 3) * torch.sigmoid((10.6 - x) * 3)  # antialiased shadow, x in ~[4, 11]
    image = 0.8 - 0.7 * band.expand(size, size) + 0.02 * torch.rand(size, size, generator=g, dtype=dtype)
    return image[None, None]


def _side_camera(dtype: torch.dtype, size: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    c = (size - 1) / 2
    K = torch.tensor([[[50.0, 0, c], [0, 50.0, c], [0, 0, 1]]], dtype=dtype)
    return K, torch.tensor([[-1.0, 0.0, 0.0]], dtype=dtype)  # D = +x, D_z = 0


def test_gradcheck_scores_and_sizes_with_selection_fixed() -> None:
    image = _step_image(torch.float64)
    K, sun = _side_camera(torch.float64)
    settings = {"max_shadow_length": 12.0, "lit_distance": 2.0, "nms_radius": 0}
    det = detect_shadow_keypoints(image, K, sun, **settings)
    assert det.mask.sum() >= 8
    sites = det.keypoints.round().long()[:, :6]
    assert bool(((sites[..., 0] - 4).abs() <= 1).all()), "the casting edge is the band's left side"

    def fn(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = detect_shadow_keypoints(img, K, sun, sites=sites, **settings)
        return out.scores, out.shadow_size

    _, size = fn(image)
    assert bool(((size - 6.3).abs() < 1.0).all()), size
    assert torch.autograd.gradcheck(fn, (image.clone().requires_grad_(),), eps=1e-6, atol=1e-5)


def test_module_parameters_learn_and_freeze() -> None:
    image = _step_image(torch.float32, 24)
    K, sun = _side_camera(torch.float32, 24)
    det = ShadowKeypointDetector(max_keypoints=16, nms_radius=0)
    names = {n for n, _ in det.named_parameters()}
    assert names == {"sigma", "edge_threshold", "temperature", "lit_threshold", "lit_temperature"}
    out = det(image, K, sun)
    assert out.keypoints.shape == (1, 16, 2) and bool(out.mask.all())
    (out.scores.sum() + out.shadow_size.sum()).backward()
    for name in ("sigma", "edge_threshold", "temperature"):
        g = getattr(det, name).grad
        assert g is not None and bool(torch.isfinite(g)) and float(g.abs()) > 0, name
    det.freeze()
    assert not any(p.requires_grad for p in det.parameters())
    assert all(p.requires_grad for p in det.freeze(False).parameters())
    assert not any(p.requires_grad for p in ShadowKeypointDetector(trainable=False).parameters())


def test_no_shadow_gives_zero_keypoints_and_batches_pad(dtype: torch.dtype, device: torch.device) -> None:
    size = 24
    K, sun = _side_camera(dtype, size)
    flat = torch.full((1, 1, size, size), 0.7, dtype=dtype)
    ramp = torch.linspace(0.9, 0.3, size, dtype=dtype).expand(1, 1, size, size)  # slow: no edge
    # Dark to darker inside a shadow: a real drop, but its "lit" side is not lit.
    darker = torch.where(torch.arange(size) < 12, 0.15, 0.02).to(dtype).expand(1, 1, size, size)
    for img in (flat, ramp, darker):
        out = detect_shadow_keypoints(img.to(device), K.to(device), sun.to(device))
        assert out.keypoints.shape == (1, 0, 2) and out.shadow_size.shape == (1, 0)
        assert out.scores.shape == (1, 0) and out.mask.shape == (1, 0)
    step = _step_image(dtype, size)
    batch = torch.cat([flat, step, darker]).to(device)
    out = detect_shadow_keypoints(batch, K.repeat(3, 1, 1).to(device), sun.repeat(3, 1).to(device))
    alone = detect_shadow_keypoints(step.to(device), K.to(device), sun.to(device))
    assert out.mask.shape == (3, alone.mask.shape[1]) and out.keypoints.dtype == dtype
    assert not bool(out.mask[0].any()) and not bool(out.mask[2].any()) and bool(out.mask[1].all())
    assert float(out.keypoints[0].abs().sum()) == 0.0 and float(out.scores[2].abs().sum()) == 0.0
    torch.testing.assert_close(out.keypoints[1], alone.keypoints[0])
    torch.testing.assert_close(out.shadow_size[1], alone.shadow_size[0])
    assert bool((out.scores[1][:-1] >= out.scores[1][1:]).all()), "best first"
    assert out.keypoints.device.type == device.type


def test_max_keypoints_caps_and_keeps_the_best() -> None:
    scene = render_scene(90, 110, _boxes_for(90))
    full = detect_shadow_keypoints(scene.image, scene.K, scene.sun)
    few = detect_shadow_keypoints(scene.image, scene.K, scene.sun, max_keypoints=5)
    assert few.keypoints.shape == (1, 5, 2)
    assert float(few.scores.min()) >= float(full.scores[0, 5:].max()) - 1e-9


def test_float32_matches_float64() -> None:
    scene = render_scene(130, 60, _boxes_for(130))
    a = detect_shadow_keypoints(scene.image, scene.K, scene.sun)
    b = detect_shadow_keypoints(scene.image.float(), scene.K.float(), scene.sun.float())
    assert b.keypoints.dtype == torch.float32
    dist = torch.cdist(a.keypoints[0].float(), b.keypoints[0]).min(1).values
    assert float((dist < 0.1).float().mean()) >= 0.95


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"image": torch.rand(1, 16, 16)}, "shape"),
        ({"image": torch.rand(1, 3, 16, 16)}, "shape"),
        ({"image": torch.full((1, 1, 16, 16), math.nan)}, "NaN"),
        ({"image": torch.full((1, 1, 16, 16), 255.0)}, r"\[0, 1\]"),
        ({"image": torch.zeros(1, 1, 16, 16, dtype=torch.uint8)}, "float"),
        ({"image": torch.rand(1, 1, 2, 16)}, "4x4"),
        ({"sun": torch.zeros(1, 3)}, "non-zero"),
        ({"sun": torch.tensor([[math.inf, 0.0, 0.0]])}, "NaN"),
        ({"sun": torch.ones(1, 4)}, "shape"),
        ({"K": torch.zeros(1, 3, 3)}, "singular"),
        ({"K": torch.eye(3)}, "shape"),
        ({"K": torch.eye(3).repeat(2, 1, 1)}, "batch"),
    ],
)
def test_bad_inputs_raise(change: dict, match: str) -> None:
    args = {
        "image": torch.rand(1, 1, 16, 16),
        "K": torch.eye(3)[None],
        "sun": torch.tensor([[0.0, 0.0, -1.0]]),
    }
    args.update(change)
    with pytest.raises((ValueError, TypeError), match=match):
        detect_shadow_keypoints(args["image"], args["K"], args["sun"])


def test_nms_makes_ground_truth_correspondences_unique(tmp_path) -> None:
    """On rendered asteroid pairs, edge pixels a pixel apart leave many keypoints without a unique 1 px
    counterpart (ground truth "unknown"); the default NMS removes most of that ambiguity and keeps most
    of the matches."""
    from coffee.data import AsteroidPairs, make_tiny_split
    from coffee.matching.ground_truth import IGNORE, ground_truth_matches

    make_tiny_split(tmp_path, "train", num_pairs=2, image_size=256, seed=0, subdivisions=6)
    stats = {}
    for radius in (0, 1):
        unknown = total = matches = 0
        for s in AsteroidPairs(tmp_path, "train"):
            det = [
                detect_shadow_keypoints(s[f"image{v}"][None], s[f"K{v}"][None], s[f"sun{v}"][None],
                                        max_keypoints=4096, nms_radius=radius)
                for v in "01"
            ]  # fmt: skip
            gt = ground_truth_matches(
                det[0].keypoints, det[1].keypoints, s["depth0"][None], s["depth1"][None], s["K0"][None],
                s["K1"][None], s["T_0to1"][None], det[0].mask, det[1].mask,
            )  # fmt: skip
            valid = det[0].mask[0]
            unknown += int((gt.matches0[0][valid] == IGNORE).sum())
            total += int(valid.sum())
            matches += int(gt.num_matches[0])
        stats[radius] = (unknown / total, matches)
    (dense_unknown, dense_matches), (nms_unknown, nms_matches) = stats[0], stats[1]
    assert dense_unknown > 0.35, stats
    assert nms_unknown < 0.6 * dense_unknown, stats
    assert nms_matches > 0.5 * dense_matches, stats


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_greedy_nms_equals_the_sequential_greedy(radius: int) -> None:
    """The parallel-rounds NMS against the textbook loop: strongest first (ties to the lower index), drop
    every candidate within the square window of one already kept; random sites with many ties, 2 images."""
    from coffee.feature.shadow import _greedy_nms

    g = torch.Generator().manual_seed(radius)
    B, H, W, M = 2, 20, 24, 300
    lin = torch.randperm(B * H * W, generator=g)[:M]
    b, x, y = lin // (H * W), lin % W, (lin // W) % H
    r = torch.randint(0, 6, (M,), generator=g).float()  # few levels: many ties
    keep = _greedy_nms(b, x, y, r, B, H, W, radius)
    order = sorted(range(M), key=lambda i: (-float(r[i]), i))
    expected, kept = torch.zeros(M, dtype=torch.bool), []
    for i in order:
        if all(b[i] != b[j] or max(abs(x[i] - x[j]), abs(y[i] - y[j])) > radius for j in kept):
            kept.append(i)
            expected[i] = True
    assert torch.equal(keep, expected)
    assert 0 < int(keep.sum()) < M


def test_directions_are_the_light_direction_at_each_site():
    from coffee.geometry.light import light_direction_at

    g = torch.Generator().manual_seed(3)
    image = (torch.rand(2, 1, 40, 40, generator=g) > 0.5).float() * 0.8 + 0.1
    K = torch.tensor([[40.0, 0, 19.5], [0, 40.0, 19.5], [0, 0, 1]]).expand(2, 3, 3)
    sun = torch.tensor([[0.3, -0.2, 0.9], [-0.5, 0.1, -0.4]])
    out = detect_shadow_keypoints(image, K, sun, max_keypoints=64)
    assert out.directions.shape == out.keypoints.shape and out.mask.any()
    v_h = (K @ (-torch.nn.functional.normalize(sun, dim=-1)).unsqueeze(-1)).squeeze(-1)
    # The direction is the one of the integer site the detector walked from (within half a pixel).
    expected = light_direction_at(v_h, out.keypoints.round())
    m = out.mask
    assert (out.directions[m] * expected[m]).sum(-1).min() > 0.99
    torch.testing.assert_close(out.directions[m].norm(dim=-1), torch.ones(int(m.sum())))
    assert torch.equal(out.directions[~m], torch.zeros_like(out.directions[~m]))


@pytest.mark.parametrize("sigma", [0.6, 1.0, 2.3])
def test_blur_and_differences_match_kornia_filters(dtype: torch.dtype, sigma: float) -> None:
    """The hand-written blur and differences (kept for speed, see their docstrings) are kornia's
    ``gaussian_blur2d`` (replicate border, the detector's kernel size) and ``spatial_gradient(mode="diff")``
    times two."""
    from kornia.filters import gaussian_blur2d, spatial_gradient

    from coffee.feature.shadow import _differences, _gaussian_blur, _kernel_radius

    scene = render_scene(60, 20, _cylinders_for(60))
    g = torch.Generator().manual_seed(0)
    image = torch.cat([scene.image, torch.rand(1, 1, 128, 128, generator=g, dtype=torch.float64)]).to(dtype)
    s = torch.tensor(sigma, dtype=dtype)
    _, radius = _kernel_radius(s)
    expected = gaussian_blur2d(image, 2 * radius + 1, s.expand(2, 2), border_type="replicate")
    smooth = _gaussian_blur(image, s)
    tol = {"atol": 1e-6 if dtype == torch.float32 else 1e-14, "rtol": 0}
    torch.testing.assert_close(smooth, expected, **tol)
    grad = spatial_gradient(smooth, mode="diff", normalized=True)  # (B,1,2,H,W): d/dx, d/dy
    dx, dy = _differences(smooth)
    torch.testing.assert_close(0.5 * dx.view(2, 1, 128, 128), grad[:, :, 0], **tol)
    torch.testing.assert_close(0.5 * dy.view(2, 1, 128, 128), grad[:, :, 1], **tol)


def test_edge_sites_are_every_candidate_and_hold_the_keypoints() -> None:
    """The descriptor's edge support: the same detection without 2D NMS, a superset of the keypoints."""
    scene = render_scene(60, 200, _boxes_for(60))
    det = ShadowKeypointDetector(max_keypoints=4096, nms_radius=1)
    kps = det(scene.image, scene.K, scene.sun)
    edges = det.edge_sites(scene.image, scene.K, scene.sun, max_sites=4096)
    dense = detect_shadow_keypoints(scene.image, scene.K, scene.sun, max_keypoints=4096, nms_radius=0)
    assert torch.equal(edges.keypoints, dense.keypoints) and torch.equal(edges.shadow_size, dense.shadow_size)
    assert int(edges.mask.sum()) > 1.4 * int(kps.mask.sum())

    def sites(d: ShadowKeypoints) -> set[tuple[int, int]]:
        return {tuple(p) for p in d.keypoints[0][d.mask[0]].round().long().tolist()}

    assert sites(kps) <= sites(edges)
    assert (
        not edges.keypoints.requires_grad
        and int(det.edge_sites(scene.image, scene.K, scene.sun, 7).mask.sum()) == 7
    )


def test_keypoint_floor_detects_sparse_frames_again_at_the_fallback_threshold() -> None:
    """min_keypoints: a frame with fewer keypoints is detected again, alone, at the lower threshold; the
    others keep their one pass, padded to the batch's count."""
    rich = render_scene(90, 110, _boxes_for(90))
    sparse = render_scene(60, 200, _boxes_for(60)[:1])
    args = dict(max_keypoints=4096, nms_radius=1)
    one = {
        n: detect_shadow_keypoints(s.image, s.K, s.sun, **args)
        for n, s in (("rich", rich), ("sparse", sparse))
    }
    low = detect_shadow_keypoints(sparse.image, sparse.K, sparse.sun, edge_threshold=0.02, **args)
    n_rich, n_sparse = int(one["rich"].mask.sum()), int(one["sparse"].mask.sum())
    assert n_sparse < n_rich and int(low.mask.sum()) > n_sparse  # the lower threshold finds more
    floor = (n_sparse + n_rich) // 2
    image = torch.cat([sparse.image, rich.image])
    K, sun = torch.cat([sparse.K, rich.K]), torch.cat([sparse.sun, rich.sun])
    got = detect_shadow_keypoints(image, K, sun, min_keypoints=floor, fallback_edge_threshold=0.02, **args)
    for b, want in ((0, low), (1, one["rich"])):
        n = int(want.mask.sum())
        assert int(got.mask[b].sum()) == n and not got.mask[b, n:].any()
        for name in ("keypoints", "shadow_size", "scores", "directions"):
            torch.testing.assert_close(getattr(got, name)[b, :n], getattr(want, name)[0, :n])
    # Each frame records the threshold it was found at; its edge sites follow it.
    torch.testing.assert_close(got.edge_threshold, image.new_tensor([0.02, 0.05]))
    det = ShadowKeypointDetector(min_keypoints=floor, fallback_edge_threshold=0.02, **args)
    sites = det.edge_sites(image, K, sun, 4096, got.edge_threshold)
    for b, (scene, threshold) in enumerate(((sparse, 0.02), (rich, 0.05))):
        want = detect_shadow_keypoints(
            scene.image, scene.K, scene.sun, edge_threshold=threshold, max_keypoints=4096, nms_radius=0
        )
        n = int(want.mask.sum())
        assert int(sites.mask[b].sum()) == n
        torch.testing.assert_close(sites.keypoints[b, :n], want.keypoints[0])
    with pytest.raises(ValueError, match="one per frame"):
        det.edge_sites(image, K, sun, 64, torch.tensor([0.02, 0.05, 0.05]))
    # Above the floor nothing changes; the module runs the same rule.
    same = detect_shadow_keypoints(
        rich.image, rich.K, rich.sun, min_keypoints=n_rich, fallback_edge_threshold=0.02, **args
    )
    torch.testing.assert_close(same.keypoints, one["rich"].keypoints)
    # A budget under the floor is not a shortfall: the frame's uncapped count decides.
    capped = dict(args, max_keypoints=5)
    budget = detect_shadow_keypoints(
        rich.image, rich.K, rich.sun, min_keypoints=n_rich, fallback_edge_threshold=0.02, **capped
    )
    torch.testing.assert_close(
        budget.keypoints, detect_shadow_keypoints(rich.image, rich.K, rich.sun, **capped).keypoints
    )
    short = detect_shadow_keypoints(
        sparse.image, sparse.K, sparse.sun, min_keypoints=floor, fallback_edge_threshold=0.02, **capped
    )
    torch.testing.assert_close(
        short.keypoints,
        detect_shadow_keypoints(sparse.image, sparse.K, sparse.sun, edge_threshold=0.02, **capped).keypoints,
    )
    torch.testing.assert_close(det(sparse.image, sparse.K, sparse.sun).keypoints, low.keypoints)
    # Another threshold asked for (the pipeline's second look) is one pass at it, floor or not.
    rich_low = detect_shadow_keypoints(rich.image, rich.K, rich.sun, edge_threshold=0.02, **args)
    assert int(rich_low.mask.sum()) > n_rich
    torch.testing.assert_close(
        det(rich.image, rich.K, rich.sun, edge_threshold=0.02).keypoints, rich_low.keypoints
    )
    sites = detect_shadow_keypoints(
        rich.image, rich.K, rich.sun, edge_threshold=0.02, max_keypoints=64, nms_radius=0
    )
    torch.testing.assert_close(
        det.edge_sites(rich.image, rich.K, rich.sun, 64, edge_threshold=0.02).keypoints, sites.keypoints
    )


def test_keypoint_floor_bad_settings_raise() -> None:
    scene = render_scene(90, 110, _boxes_for(90))
    with pytest.raises(ValueError, match="fallback_edge_threshold"):
        detect_shadow_keypoints(scene.image, scene.K, scene.sun, min_keypoints=10)
    with pytest.raises(ValueError, match="non-negative"):
        detect_shadow_keypoints(
            scene.image, scene.K, scene.sun, min_keypoints=-1, fallback_edge_threshold=0.02
        )
    with pytest.raises(ValueError, match="sites"):
        sites = torch.zeros(1, 3, 2, dtype=torch.long)
        detect_shadow_keypoints(
            scene.image, scene.K, scene.sun, sites=sites, min_keypoints=5, fallback_edge_threshold=0.02
        )
    with pytest.raises(ValueError, match="fallback_edge_threshold"):
        ShadowKeypointDetector(min_keypoints=5)
