"""``python -m coffee.bench uncertainty``: is the pose covariance as wide as the errors it comes with?

Every pose carries a covariance (``coffee.geometry.pose_covariance``). A calibrated covariance makes the
normalised squared error ``e^T C^-1 e`` a chi-square: three degrees of freedom for the rotation error vector
(median 2.37, 95 % under 7.81), two for the translation direction (median 1.39, 95 % under 5.99).

- By default, on synthetic asteroid matches with a known pose
  (:func:`coffee.eval.bench.pose.synthetic_matches`, Gaussian pixel noise, no outliers): the solver's
  covariance alone, for two geometries, the default approach (10 body radii, f = 3000 px) and a close one
  (3 radii, f = 1000 px).
- ``--sets ROOT:SPLIT ...``: on rendered pairs, COFFEE through ``Coffee.relative_pose`` and SIFT + MAGSAC
  through the same solver, as found and through COFFEE's not-determined rule and covariance model
  (``SIFT+check``), per set: the median and the 95 % coverage of the rotation's ``w^T C^-1 w``, the
  poses more than 10 degrees off but returned as found, and what a bound on the covariance's worst-axis
  1-sigma would trade (no pose against wrong but found). ``--plot`` draws the reliability plot (the quantiles
  of ``w^T C^-1 w`` against the chi-square's).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from coffee.eval.bench.pose import synthetic_matches
from coffee.eval.data import load_pairs
from coffee.eval.pose_runs import MethodRun, add_pose_refine_argument, run_baseline, run_coffee
from coffee.geometry import estimate_relative_pose, rotation_vector
from coffee.geometry.uncertainty import rotation_std_rad
from coffee.pipeline import Coffee

__all__ = [
    "CHI2_95",
    "CHI2_MEDIAN",
    "WRONG_DEG",
    "Calibration",
    "covariance_calibration",
    "main",
    "run_calibration",
    "tradeoff",
]

# Of a chi-square with 3 (rotation) and 2 (direction) degrees of freedom.
CHI2_MEDIAN = {"rotation": 2.366, "direction": 1.386}
CHI2_95 = {"rotation": 7.815, "direction": 5.991}

GEOMETRIES = {"approach": {}, "close": {"distance": 3.0, "focal": 1000.0}}
WRONG_DEG = 10.0  # a pose this far off, returned as found, is what breaks a navigation filter
BOUNDS_DEG = (0.25, 0.5, 1.0, 2.0, 5.0)  # worst-axis 1-sigma bounds the trade-off is read at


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


def run_calibration(run: MethodRun, bounds_deg: Sequence[float] = BOUNDS_DEG) -> dict[str, float]:
    """A run's covariance against its errors: how many poses, the median and the 95 % coverage of
    ``w^T C^-1 w``, that of the direction's (``dir 95 %``, chi-square with 2 degrees of freedom), the share
    of pairs returned more than :data:`WRONG_DEG` off, and :func:`tradeoff`."""
    nees, nees_direction = run.nees(), run.nees_direction()
    ok = np.asarray(run.ok, bool)
    wrong = ok & (np.asarray(run.rotation_error_deg) > WRONG_DEG)
    return {
        "pairs": len(ok),
        "poses": int(ok.sum()),
        "median": float(np.median(nees)) if len(nees) else float("nan"),
        "in 95 %": float(np.mean(nees < CHI2_95["rotation"])) if len(nees) else float("nan"),
        "dir 95 %": (
            float(np.mean(nees_direction < CHI2_95["direction"])) if len(nees_direction) else float("nan")
        ),
        "wrong": float(wrong.mean()) if len(ok) else float("nan"),
        **{f"<{b:g} deg": tradeoff(run, b) for b in bounds_deg},
    }


def tradeoff(run: MethodRun, bound_deg: float) -> tuple[float, float]:
    """``(no pose, wrong but found)``, shares of the pairs, were a pose whose worst-axis 1-sigma exceeds
    ``bound_deg`` turned into "no pose"."""
    ok = np.asarray(run.ok, bool)
    std = np.degrees([rotation_std_rad(c) for c in run.rotation_covariance])
    kept = ok & (std <= bound_deg)
    wrong = kept & (np.asarray(run.rotation_error_deg) > WRONG_DEG)
    return float(1.0 - kept.mean()), float(wrong.mean())


def _plot(runs: dict[str, MethodRun], path: str) -> None:
    """Quantiles of each run's ``w^T C^-1 w`` against the chi-square's (3 dof): a calibrated covariance is
    the diagonal; above it, optimistic."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    top = 0.0
    for label, run in runs.items():
        nees = np.sort(run.nees())
        if len(nees):
            q = chi2.ppf((np.arange(len(nees)) + 0.5) / len(nees), 3)
            ax.plot(q, nees, ".-", ms=3, lw=0.8, label=label)
            top = max(top, q[-1])
    ax.plot([0, top], [0, top], "k--", lw=0.8, label="calibrated")
    ax.set(xlabel="chi-square (3 dof) quantile", ylabel="w^T C^-1 w", yscale="log", xscale="log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _sets(args: argparse.Namespace) -> None:
    coffee = Coffee.from_pretrained(args.checkpoint)
    runs: dict[str, MethodRun] = {}
    for spec in args.sets:
        root, _, split = spec.rpartition(":")
        samples = load_pairs(root, split, args.pairs)
        runs[f"{spec} COFFEE"] = run_coffee(coffee, samples)
        runs[f"{spec} SIFT"] = run_baseline(samples, "sift", refine=args.pose_refine)
        runs[f"{spec} SIFT+check"] = run_baseline(samples, "sift", refine=args.pose_refine, checked_as=coffee)
    rows = {label: run_calibration(run) for label, run in runs.items()}
    width = max(len(label) for label in rows) + 2
    keys = [k for k in next(iter(rows.values())) if not k.startswith("<")]
    bounds = [k for k in next(iter(rows.values())) if k.startswith("<")]
    print(
        f"w^T C^-1 w of the rotation (calibrated: median {CHI2_MEDIAN['rotation']}, 95 % inside); dir 95 %: "
        "the translation direction's 95 % bound; wrong: "
        f"returned more than {WRONG_DEG:g} deg off; '<b deg': no pose / wrong, were poses with a worst-axis "
        "1-sigma over b turned into no pose"
    )
    print(
        f"{'set, method':<{width}}" + "".join(f"{k:>9}" for k in keys) + "".join(f"{k:>14}" for k in bounds)
    )
    for label, row in rows.items():
        cells = "".join(f"{row[k]:>9.3g}" for k in keys)
        cells += "".join(f"{row[k][0]:>7.1%}/{row[k][1]:<6.1%}" for k in bounds)
        print(f"{label:<{width}}{cells}")
    if args.plot:
        _plot(runs, args.plot)
        print(f"reliability plot: {args.plot}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m coffee.bench uncertainty", description=__doc__.splitlines()[0]
    )
    p.add_argument("--scenes", type=int, default=80, help="synthetic scenes per geometry")
    p.add_argument("--noise-px", type=float, default=0.5, help="synthetic scenes' pixel noise")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--sets", nargs="+", metavar="ROOT:SPLIT", help="rendered sets instead of synthetic scenes"
    )
    p.add_argument("--pairs", type=int, default=None, help="first N pairs of each set (default: all)")
    p.add_argument("--checkpoint", default=None, help="COFFEE's weights (default: the shipped reference)")
    p.add_argument("--plot", default=None, metavar="OUT.png", help="the reliability plot of --sets")
    add_pose_refine_argument(p)
    args = p.parse_args(argv)
    if args.sets:
        _sets(args)
        return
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
