"""``python -m coffee.bench uncertainty``: is the pose covariance as wide as the errors it comes with?

On synthetic asteroid matches with a known pose (:func:`coffee.eval.bench.pose.synthetic_matches`, Gaussian
pixel noise, no outliers), every pose of ``estimate_relative_pose`` carries a covariance
(``coffee.geometry.pose_covariance``). A calibrated covariance makes the normalised squared error
``e^T C^-1 e`` a chi-square: three degrees of freedom for the rotation error vector (median 2.37, 95 % under
7.81), two for the translation direction (median 1.39, 95 % under 5.99). The bench prints those statistics
for two geometries: the default approach (10 body radii, f = 3000 px) and a close one (3 radii, f = 1000 px).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from coffee.eval.bench.pose import synthetic_matches
from coffee.geometry import estimate_relative_pose, rotation_vector

__all__ = ["CHI2_95", "CHI2_MEDIAN", "Calibration", "covariance_calibration", "main"]

# Of a chi-square with 3 (rotation) and 2 (direction) degrees of freedom.
CHI2_MEDIAN = {"rotation": 2.366, "direction": 1.386}
CHI2_95 = {"rotation": 7.815, "direction": 5.991}

GEOMETRIES = {"approach": {}, "close": {"distance": 3.0, "focal": 1000.0}}


@dataclass
class Calibration:
    """Normalised squared errors of the poses found (``nees``: rotation, ``nees_direction``) and the noise
    level each covariance read off its residuals, in pixels."""

    nees: np.ndarray
    nees_direction: np.ndarray
    sigma_px: np.ndarray
    scenes: int

    def row(self) -> dict[str, float]:
        return {
            "poses": len(self.nees),
            "rotation median": float(np.median(self.nees)),
            "rotation in 95 %": float(np.mean(self.nees < CHI2_95["rotation"])),
            "direction median": float(np.median(self.nees_direction)),
            "direction in 95 %": float(np.mean(self.nees_direction < CHI2_95["direction"])),
            "sigma px": float(np.median(self.sigma_px)),
        }


def covariance_calibration(
    scenes: int = 80,
    noise_px: float = 0.5,
    matches: tuple[int, int] = (20, 200),
    seed: int = 0,
    **geometry: float,
) -> Calibration:
    """The covariance of ``estimate_relative_pose(refine=True)`` against its true errors on ``scenes``
    noisy scenes of ``matches`` (a range) matches each; ``geometry``: ``synthetic_matches`` arguments."""
    rng = np.random.default_rng(seed)
    nees, nees_t, sigma = [], [], []
    for i in range(scenes):
        n = int(rng.integers(*matches))
        m = synthetic_matches(n, outlier_ratio=0.0, noise_px=noise_px, seed=seed * 100_003 + i, **geometry)
        est = estimate_relative_pose(m["kpts0"], m["kpts1"], m["K"], m["K"], refine=True, threshold_px=2.0)
        if not est.ok:
            continue
        cov = est.covariance
        w = rotation_vector(m["R"] @ est.R.T)  # R_true = expm([w]x) @ R_est
        nees.append(w @ np.linalg.solve(cov.rotation, w))
        unit = m["t"] / np.linalg.norm(m["t"])
        d = unit - est.t * np.sign(unit @ est.t)
        nees_t.append(d @ np.linalg.pinv(cov.translation) @ d)
        sigma.append(cov.sigma * m["K"][0, 0])
    return Calibration(np.asarray(nees), np.asarray(nees_t), np.asarray(sigma), scenes)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m coffee.bench uncertainty", description=__doc__.splitlines()[0]
    )
    p.add_argument("--scenes", type=int, default=80)
    p.add_argument("--noise-px", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print(
        f"{args.scenes} scenes of 20-200 matches, {args.noise_px} px noise, no outliers; calibrated: "
        f"rotation median {CHI2_MEDIAN['rotation']}, direction median {CHI2_MEDIAN['direction']}, 95 % inside"
    )
    rows = {
        name: covariance_calibration(args.scenes, args.noise_px, seed=args.seed, **geometry).row()
        for name, geometry in GEOMETRIES.items()
    }
    keys = list(next(iter(rows.values())))
    print(f"{'geometry':<10}" + "".join(f"{k:>19}" for k in keys))
    for name, row in rows.items():
        print(f"{name:<10}" + "".join(f"{row[k]:>19.3f}" for k in keys))
