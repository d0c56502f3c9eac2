"""Where the model's and refiner's numbers come from: ``python -m coffee.eval.calibrate SUBCOMMAND``.

``working-scale ROOT [--split val]``
    The working scale (``coffee.geometry.working_frame``) measured on a split's frames with the estimator
    the pipeline applies to every frame: the median body extent and robust maximum, and their spread.
    ``coffee.model.REFERENCE_WORKING_SCALE`` holds its result on the reference validation split.

``match-rule ROOT [--split val] [--checkpoint PATH] [--also ROOT:SPLIT ...] [--thresholds PX ...]``
    A sweep of :class:`~coffee.model.MatchRule` (probability floor x at most x at least), and with
    ``--thresholds`` of the pose solver's inlier threshold (``Coffee.pose_threshold_px``, working-frame
    pixels), through the real pose solver, the pipeline's own: each pair is described and matched once,
    every rule selects from the same matcher output (``Coffee.match``'s ``output``), and ``Coffee.solve``
    solves. Rules that give a pose on at least 95 % of the pairs come first (the pose target's bar,
    failures under 5 %: a rule that refuses hard pairs scores well on error alone, and helps no one);
    among them the lowest mean rotation error wins, a pair without a pose counted as the identity (the
    rule of ``python -m coffee.evaluate``), then the most poses. ``--also ROOT:SPLIT`` (repeatable) pools
    other validation sets with the first, e.g. frames of other cameras or bodies rendered with seeds the
    test sets do not use, so that the rule is chosen for more than one camera; the table gives each set's
    mean error beside the pooled one. The shipped model's config carries the chosen rule.

``compare ROOT:SPLIT [ROOT:SPLIT ...] --checkpoint A --checkpoint B [...]``
    Weights files through ``Coffee.relative_pose`` on the same validation pairs, pair by pair: per set and
    pooled, each model's mean and median rotation error, and for each model after the first the pairs it
    gets closer than the first and the two-sided Wilcoxon signed-rank p-value of the paired differences,
    so that a gap between means made by one pair far off reads as what it is. ``--pose-refine off on``
    (one per checkpoint, or one for all) sets each pipeline's ``pose_refine``: the same weights twice with
    ``off`` and ``on`` measure the pose solver's polish alone; ``--pose-trials 1 3`` sets each pipeline's
    ``pose_trials`` the same way (the solver's runs, the best kept), ``--pose-min-inliers 5 10`` its
    ``pose_min_inliers`` (the fewest inliers a pose may rest on), ``--retry-matches 0 80`` its
    ``retry_matches`` (the second look at a pair with fewer matches), ``--refiner OLD.pt auto`` its match
    refiner (a file, ``auto``: the shipped one when it fits the weights, or ``none``), ``--runtime torch
    bf16`` its runtime (``Coffee.from_pretrained``'s; the table names the one each ran).

``refiner-confidence ROOT:SPLIT [ROOT:SPLIT ...] [--scales PX ...] [--refiner FILE] [--write]``
    A sweep of the match refiner's ``confidence_scale`` (``coffee.matching.MatchRefiner.confidence``, by
    which ``Coffee.match`` weighs the matcher's probabilities): the pooled precision of the 100 best
    matches and best F1 of ``python -m coffee.evaluate`` (the paper's ground truth G, 1 px in the frames'
    pixels) over the given validation sets, per set and pooled, for each scale and without a confidence.
    The highest pooled best F1 wins; ``--write`` stores it in the refiner file (with the table in its
    provenance, and in the ``.json`` beside it). The set of matches the pose solver gets does not change.

``pose-check ROOT:SPLIT [ROOT:SPLIT ...] [--resamples N] [--agreement-chi2 X] [--compare SCALE FLOOR_DEG]
[--json OUT] [--plot PNG]``
    The rule by which ``Coffee`` calls a found pose not determined (``coffee.geometry.PoseCheck``) and the
    model of its covariance (``Coffee.covariance_scale``, ``covariance_floor_deg``). Every pair goes
    through ``Coffee.relative_pose`` with a check that lets every pose through but measures its agreement
    over ``--resamples`` resamples of the matches; then the grid of (inlier ratio, agreement) thresholds
    gives the trade-off between poses more than 10 degrees off but returned as found and pairs without a
    pose, pooled and per set (``--plot`` draws it). The rule kept is the one with the fewest pairs without a
    pose among those whose rate of wrong but found poses is estimated at most 0.5 % (``(k + 1/2) / (n + 1)``
    for k of n pairs, :func:`wrong_rate`: no wrong pose in a small set is not a rate of zero; else the fewest
    wrong). On the poses it keeps, each
    (scale, floor) of the covariance's grid is scored by the coverage of the 95 % bound of ``w^T C^-1 w``
    (chi-square, 3 degrees of freedom) and by the Gaussian negative log-likelihood of the errors ``w``
    (each pose's squared error capped at chi-square's 99.9 % point: a wrong pose the rule lets through would
    otherwise decide the model alone).
    Among the models that are calibrated (at least 90 % coverage on every set, 90-98 % pooled) the one
    with the lowest likelihood loss is kept: of the covariances that hold, the one that says most about
    each pose (a constant floor holds too, but weighs a pose on 300 inliers as one on 30). If none is
    calibrated, the one whose worst set is nearest the band, then whose pooled coverage is nearest 95 %.

Run on validation sets only: the test splits stay for the final numbers.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.stats import wilcoxon

from coffee.data.dataset import parse_split
from coffee.eval.data import load_pairs
from coffee.geometry import rotation_error
from coffee.geometry.working_frame import calibrate_working_scale
from coffee.matching import metrics
from coffee.matching.refine import move_confidence
from coffee.model import MatchRule
from coffee.pipeline import RETRY_MATCHES, RUNTIMES, Coffee
from coffee.weights import fitting_refiner, refiner_metadata, save_refiner

__all__ = [
    "RuleScore",
    "ScaleScore",
    "main",
    "paired_rotation_errors",
    "paired_test",
    "sweep_confidence_scales",
    "sweep_match_rules",
]

MIN_SCORES = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3)
MAX_MATCHES = (32, 64, 100, 200, 400, 1000)
MIN_MATCHES = (0, 16, 32, 64, 128, 256)
CONFIDENCE_SCALES = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)
MIN_OK = 0.95  # fraction of pairs a rule must give a pose on: failures under 5 %, the pose target


@dataclass
class RuleScore:
    """One rule's result on the sweep's pairs (rotation errors in degrees)."""

    rule: dict
    ok: int
    pairs: int
    mean_deg: float  # no pose counted as the identity
    median_deg: float  # same rule
    median_ok_deg: float  # over the pairs with a pose
    mean_matches: float
    by_set: dict[str, float] = field(default_factory=dict)  # mean error per validation set (same rule)
    threshold_px: float = 1.0  # the pose solver's inlier threshold, working-frame pixels

    @property
    def objective(self) -> tuple[bool, float, int]:
        """Sort key, smaller is better: poses on >= 95 % of the pairs, mean error, number of poses."""
        return (self.ok < MIN_OK * self.pairs, self.mean_deg, -self.ok)


def sweep_match_rules(
    coffee,
    samples: Sequence[dict],
    min_scores: Sequence[float] = MIN_SCORES,
    max_matches: Sequence[int] = MAX_MATCHES,
    min_matches: Sequence[int] = MIN_MATCHES,
    sets: Sequence[str] | None = None,
    thresholds: Sequence[float] | None = None,
) -> list[RuleScore]:
    """Every rule of the grid (``min_matches <= max_matches``) on the same pairs, best first.

    Args:
        coffee: a ``coffee.pipeline.Coffee``; its model's rule and its pose threshold are swapped per rule
            and restored.
        samples: pair dicts (``coffee.data.AsteroidPairs`` items).
        min_scores, max_matches, min_matches: the grid.
        sets: per sample, the name of the validation set it comes from (``RuleScore.by_set``); None: one.
        thresholds: pose solver inlier thresholds in working-frame pixels, a grid axis; None: the
            pipeline's own ``pose_threshold_px`` only.
    """
    sets = list(sets) if sets is not None else ["all"] * len(samples)
    if len(sets) != len(samples):
        raise ValueError(f"{len(sets)} set names for {len(samples)} samples")

    cached = []
    for s in samples:
        f0 = coffee.extract(s["image0"], s["K0"], s["sun0"])
        f1 = coffee.extract(s["image1"], s["K1"], s["sun1"])
        with torch.inference_mode():
            out = coffee.model.match(f0, f1)
        R_gt = np.asarray(s["T_0to1"], np.float64)[:3, :3]
        cached.append((f0, f1, out, np.asarray(s["K0"], np.float64), np.asarray(s["K1"], np.float64), R_gt))
    shipped, shipped_px = coffee.model.match_rule, coffee.pose_threshold_px
    thresholds = [shipped_px] if thresholds is None else [float(t) for t in thresholds]
    if not thresholds or min(thresholds) <= 0:
        raise ValueError(f"pose thresholds must be positive pixels, got {thresholds}")
    names = np.asarray(sets)
    results = []
    try:
        grid = itertools.product(min_scores, max_matches, min_matches, thresholds)
        for floor, most, least, px in grid:
            if least > most:
                continue
            coffee.model.match_rule = MatchRule(floor, most, least)
            coffee.pose_threshold_px = px
            errors, ok_errors, counts = [], [], []
            for f0, f1, out, K0, K1, R_gt in cached:
                matches = coffee.match(f0, f1, second_look=False, output=out)
                pose = coffee.solve(matches, K0, K1)
                errors.append(math.degrees(float(rotation_error(pose.R, R_gt))))  # R = I without a pose
                if pose.ok:
                    ok_errors.append(errors[-1])
                counts.append(len(matches))
            e = np.asarray(errors)
            results.append(
                RuleScore(
                    rule=coffee.model.match_rule.config,
                    ok=len(ok_errors),
                    pairs=len(cached),
                    mean_deg=float(e.mean()),
                    median_deg=float(np.median(e)),
                    median_ok_deg=float(np.median(ok_errors)) if ok_errors else math.nan,
                    mean_matches=float(np.mean(counts)),
                    by_set={name: float(e[names == name].mean()) for name in dict.fromkeys(sets)},
                    threshold_px=px,
                )
            )
    finally:
        coffee.model.match_rule, coffee.pose_threshold_px = shipped, shipped_px
    return sorted(results, key=lambda r: r.objective)


@dataclass
class ScaleScore:
    """One confidence scale's ranking of the matches (None: the matcher's probabilities alone)."""

    scale: float | None
    precision_at_100: float  # pooled, G
    best_f1: float  # pooled, G
    by_set: dict[str, tuple[float, float]] = field(default_factory=dict)  # (P@100, best F1) per set


def sweep_confidence_scales(
    coffee, samples: Sequence[dict], scales: Sequence[float], names: Sequence[str], gt_threshold: float = 1.0
) -> list[ScaleScore]:
    """Rank each pair's matches by ``Coffee.match``'s score under each refiner confidence scale.

    Each pair is described, matched and refined once (``Coffee.match``, one look); every scale re-weighs
    the same probabilities. Returns the scores, the one without a confidence first, then
    the scales in the given order.
    """
    if coffee.refiner is None:
        raise ValueError("these weights have no match refiner to take a confidence from")
    if not scales or min(scales) <= 0:
        raise ValueError(f"confidence scales must be positive pixels, got {list(scales)}")
    rows = []  # (correct, probabilities, moves, positives) per pair
    for s in samples:
        f0 = coffee.extract(s["image0"], s["K0"], s["sun0"])
        f1 = coffee.extract(s["image1"], s["K1"], s["sun1"])
        m = coffee.match(f0, f1, second_look=False)
        G = metrics.ground_truth_matrix(s, m.keypoints0, m.keypoints1, gt_threshold)
        rows.append(
            (metrics.match_correctness(G, m.pairs), m.probabilities, torch.from_numpy(m.moves), int(G.sum()))
        )
    of = np.asarray(names)
    groups = {name: np.flatnonzero(of == name) for name in dict.fromkeys(names)}
    out = []
    for scale in (None, *scales):
        ranked = [p * move_confidence(m, scale).numpy() for _, p, m, _ in rows]

        def score(index, ranked=ranked) -> tuple[float, float]:
            correct = [rows[i][0] for i in index]
            r = [ranked[i] for i in index]
            curve = metrics.pr_curve(correct, r, [rows[i][3] for i in index])
            return metrics.pooled_precision_at_k(correct, r, 100), curve.best_f1

        p100, f1 = score(range(len(rows)))
        out.append(ScaleScore(scale, p100, f1, {name: score(i) for name, i in groups.items()}))
    return out


def _refiner_confidence(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    samples, names = _pooled_sets(args.sets, args.pairs, p)
    coffee = Coffee.from_pretrained(args.checkpoint, refiner=args.refiner or "auto")
    if coffee.refiner is None:
        p.error("no match refiner fits these weights: name one with --refiner")
    results = sweep_confidence_scales(coffee, samples, args.scales, names)
    best = max(results, key=lambda r: (round(r.best_f1, 4), r.precision_at_100))
    legend = list(dict.fromkeys(names))
    print(f"{len(samples)} pairs; precision of the 100 best matches / best F1 (G, 1 px), pooled and by set:")
    for i, name in enumerate(legend):
        print(f"  [{i}] {name}: {names.count(name)} pairs")
    sets = "  ".join(f"{f'[{i}]':>11}" for i in range(len(legend)))
    print(f"{'scale':>6} {'P@100':>6} {'F1':>6}  {sets}")
    for r in results:
        cells = "  ".join(f"{100 * r.by_set[n][0]:>5.1f}/{100 * r.by_set[n][1]:<5.1f}" for n in legend)
        label = "none" if r.scale is None else f"{r.scale:g}"
        mark = "  <- best" if r is best else ""
        print(f"{label:>6} {100 * r.precision_at_100:>6.1f} {100 * r.best_f1:>6.1f}  {cells}{mark}")
    if not args.write:
        return
    path = Path(args.refiner) if args.refiner else fitting_refiner(coffee.model)
    refiner = coffee.refiner  # the file's refiner, loaded above
    refiner.confidence_scale = best.scale
    metadata = refiner_metadata(path)
    metadata["confidence_scale"] = {
        "value": best.scale,
        "chosen_with": " ".join(["python -m coffee.eval.calibrate", *args.argv]),
        "pairs": len(samples),
        "sweep": [
            {"scale": r.scale, "precision_at_100": r.precision_at_100, "best_f1": r.best_f1} for r in results
        ],
    }
    save_refiner(refiner, path, metadata)
    path.with_suffix(".json").write_text(json.dumps(metadata, indent=1, sort_keys=True) + "\n")
    print(f"wrote confidence_scale={best.scale} into {path}")


def paired_rotation_errors(coffees: Sequence, samples: Sequence[dict]) -> np.ndarray:
    """(M, N) rotation errors in degrees of M ``Coffee`` pipelines on the same N pairs, each through
    ``relative_pose`` (the user's path); a pair without a pose counts as the identity, as in
    ``python -m coffee.evaluate``."""
    out = np.empty((len(coffees), len(samples)))
    for j, s in enumerate(samples):
        R_gt = np.asarray(s["T_0to1"], np.float64)[:3, :3]
        for i, coffee in enumerate(coffees):
            pose = coffee.relative_pose(s["image0"], s["image1"], s["K0"], s["sun0"], s["sun1"], K1=s["K1"])
            out[i, j] = math.degrees(float(rotation_error(pose.R, R_gt)))  # R = I without a pose
    return out


def paired_test(first: np.ndarray, other: np.ndarray) -> tuple[int, int, float]:
    """Pairs where ``other`` is closer than ``first``, pairs where it is farther, and the two-sided
    Wilcoxon signed-rank p-value of ``other - first`` (1.0 when they never differ)."""
    d = np.asarray(other, np.float64) - np.asarray(first, np.float64)
    better, worse = int((d < 0).sum()), int((d > 0).sum())
    if better + worse == 0:
        return 0, 0, 1.0
    return better, worse, float(wilcoxon(d[d != 0]).pvalue)


def _parse_set(spec: str, p: argparse.ArgumentParser) -> tuple[Path, str]:
    try:
        return parse_split(spec)
    except ValueError as e:
        p.error(str(e))


def _compare(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    if len(args.checkpoint) < 2:
        p.error("compare needs at least two --checkpoint")
    samples, names = _pooled_sets(args.sets, args.pairs, p)

    def each(values: list, flag: str) -> list:
        out = values * len(args.checkpoint) if len(values) == 1 else values
        if len(out) != len(args.checkpoint):
            p.error(f"{flag} takes one value or one per --checkpoint ({len(args.checkpoint)})")
        return out

    refine, trials = each(args.pose_refine, "--pose-refine"), each(args.pose_trials, "--pose-trials")
    least = each(args.pose_min_inliers, "--pose-min-inliers")
    retry = each(args.retry_matches, "--retry-matches")
    refiners = each(args.refiner, "--refiner")
    runtimes = each(args.runtime, "--runtime")
    coffees = [
        Coffee.from_pretrained(
            c,
            refiner=None if f == "none" else f,
            runtime=rt,
            pose_refine=r == "on",
            pose_trials=n,
            pose_min_inliers=m,
            retry_matches=q,
        )
        for c, f, rt, r, n, m, q in zip(args.checkpoint, refiners, runtimes, refine, trials, least, retry)
    ]
    e = paired_rotation_errors(coffees, samples)
    labels = [f"[{chr(65 + i)}]" for i in range(len(coffees))]
    print(f"{len(coffees)} models on {len(samples)} pairs, through Coffee.relative_pose; degrees")
    for label, c, coffee, rt, f, r, n, m, q in zip(
        labels, args.checkpoint, coffees, runtimes, refiners, refine, trials, least, retry, strict=True
    ):
        notes = [
            f" (runtime {coffee.runtime})" if rt != "auto" else "",
            f" (refiner {f})" if f != "auto" else "",
            " (pose_refine off)" if r == "off" else "",
            f" (pose_trials {n})" if n != 3 else "",
            f" (pose_min_inliers {m})" if m != 5 else "",
            f" (retry_matches {q})" if q != RETRY_MATCHES else "",
        ]
        print(f"  {label} {c}" + "".join(notes))
    of = np.asarray(names)
    groups = {name: of == name for name in dict.fromkeys(names)}
    groups["pooled"] = np.ones(len(names), bool)
    head = "  ".join(f"{lab + ' mean':>9} {'median':>7}" for lab in labels)
    tests = "  ".join(f"{lab + ' closer/farther':>17} {'p':>6}" for lab in labels[1:])
    print(f"{'set':<48} {'pairs':>5}  {head}  {tests}")
    for name, m in groups.items():
        cells = "  ".join(f"{e[i, m].mean():>9.2f} {np.median(e[i, m]):>7.2f}" for i in range(len(coffees)))
        paired = []
        for i in range(1, len(coffees)):
            better, worse, pvalue = paired_test(e[0, m], e[i, m])
            paired.append(f"{f'{better}/{worse}':>17} {pvalue:>6.3f}")
        print(f"{name[-48:]:<48} {int(m.sum()):>5}  {cells}  " + "  ".join(paired))
    if args.json is not None:
        args.json.write_text(
            json.dumps(
                {
                    "checkpoints": args.checkpoint,
                    "pose_refine": refine,
                    "pose_trials": trials,
                    "pose_min_inliers": least,
                    "retry_matches": retry,
                    "refiner": refiners,
                    "runtime": [c.runtime for c in coffees],
                    "sets": names,
                    "errors_deg": e.tolist(),
                },
                indent=1,
            )
        )


def _pooled_sets(
    specs: Sequence[str], num_pairs: int | None, p: argparse.ArgumentParser
) -> tuple[list[dict], list[str]]:
    """The pairs of the ROOT:SPLIT sets one after the other, and each pair's set."""
    samples: list[dict] = []
    names: list[str] = []
    for spec in specs:
        more = load_pairs(*_parse_set(spec, p), num_pairs)
        samples += more
        names += [spec] * len(more)
    return samples, names


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m coffee.eval.calibrate", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    ws = sub.add_parser("working-scale", help="measure the working scale on a split's frames")
    mr = sub.add_parser("match-rule", help="sweep the match rule through the pose solver")
    cp = sub.add_parser("compare", help="weights files pair by pair through Coffee.relative_pose")
    rc = sub.add_parser("refiner-confidence", help="sweep the match refiner's confidence scale")
    pc = sub.add_parser("pose-check", help="the not-determined rule and the covariance model")
    pc.add_argument("sets", nargs="+", metavar="ROOT:SPLIT", help="validation sets, pooled")
    pc.add_argument("--checkpoint", default=None, help="weights (.pt or .ckpt); default: the shipped model")
    pc.add_argument("--resamples", type=int, default=16, help="resamples of the matches a pose (default 16)")
    pc.add_argument(
        "--agreement-chi2",
        type=float,
        default=0.0,
        help="a resample also agrees within this d^T C^-1 d of the pose's covariance (PoseCheck; default 0)",
    )
    pc.add_argument("--json", type=Path, default=None, help="write every pair's measurements here")
    pc.add_argument("--plot", type=Path, default=None, help="draw the trade-off here (PNG)")
    pc.add_argument(
        "--compare",
        type=float,
        nargs=2,
        action="append",
        default=[],
        metavar=("SCALE", "FLOOR_DEG"),
        help="also print this covariance model's likelihood loss and coverage (repeatable)",
    )
    for q in (ws, mr):
        q.add_argument("root", type=Path, help="root of generated splits (python -m coffee.data.generate)")
        q.add_argument("--split", default="val")
    for q in (ws, mr, cp, rc, pc):
        q.add_argument("--pairs", type=int, default=None, help="first N pairs of each set (default: all)")
    rc.add_argument("sets", nargs="+", metavar="ROOT:SPLIT", help="validation sets, pooled")
    rc.add_argument("--checkpoint", default=None, help="weights (.pt or .ckpt); default: the shipped model")
    rc.add_argument("--refiner", default=None, help="refiner file (default: the shipped one, if it fits)")
    rc.add_argument("--scales", type=float, nargs="+", default=list(CONFIDENCE_SCALES), metavar="PX")
    rc.add_argument("--write", action="store_true", help="store the best scale in the refiner file")
    cp.add_argument("sets", nargs="+", metavar="ROOT:SPLIT", help="validation sets, pooled")
    cp.add_argument(
        "--checkpoint", action="append", default=[], help="weights (.pt or .ckpt); the first is the baseline"
    )
    # Each pipeline's settings: one value for all the checkpoints, or one per --checkpoint.
    settings = {
        "--pose-refine": {"choices": ("on", "off"), "default": ["on"]},
        "--pose-trials": {"type": int, "default": [3], "metavar": "N"},
        "--pose-min-inliers": {"type": int, "default": [5], "metavar": "N"},
        "--retry-matches": {"type": int, "default": [RETRY_MATCHES], "metavar": "N"},
        # A match-refiner file, "auto" (the shipped one when it fits the weights) or "none".
        "--refiner": {"default": ["auto"], "metavar": "FILE"},
        # Coffee.from_pretrained's runtime: the same weights under two runtimes compare their rounding.
        "--runtime": {"choices": RUNTIMES, "default": ["auto"]},
    }
    for flag, kw in settings.items():
        name, default = flag[2:].replace("-", "_"), kw["default"][0]
        help = f"each pipeline's {name}, one per --checkpoint or one for all (default: {default}, Coffee's)"
        cp.add_argument(flag, nargs="+", help=help, **kw)
    cp.add_argument("--json", type=Path, default=None, help="write every pair's error here")
    mr.add_argument("--checkpoint", default=None, help="weights (.pt or .ckpt); default: the shipped model")
    mr.add_argument(
        "--also",
        action="append",
        default=[],
        metavar="ROOT:SPLIT",
        help="another validation set pooled with the first (repeatable; e.g. another camera's frames)",
    )
    mr.add_argument("--min-scores", type=float, nargs="+", default=list(MIN_SCORES), metavar="P")
    mr.add_argument("--max-matches", type=int, nargs="+", default=list(MAX_MATCHES), metavar="N")
    mr.add_argument("--min-matches", type=int, nargs="+", default=list(MIN_MATCHES), metavar="N")
    mr.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        default=None,
        metavar="PX",
        help="pose inlier thresholds to sweep, working-frame pixels (default: the pipeline's, 1 px)",
    )
    mr.add_argument("--top", type=int, default=15, help="rules to print")
    mr.add_argument("--json", type=Path, default=None, help="write every rule's result here")
    args = p.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    if args.what == "compare":
        _compare(args, p)
        return
    if args.what == "refiner-confidence":
        _refiner_confidence(args, p)
        return
    if args.what == "pose-check":
        _pose_check(args, p)
        return
    samples = load_pairs(args.root, args.split, args.pairs)
    if args.what == "working-scale":
        frames = [s[k] for s in samples for k in ("image0", "image1")]
        print(json.dumps(calibrate_working_scale(frames), indent=2))
        return
    names = [f"{args.root}/{args.split}"] * len(samples)
    for spec in args.also:
        more = load_pairs(*_parse_set(spec, p), args.pairs)
        samples += more
        names += [spec.replace(":", "/")] * len(more)
    coffee = Coffee.from_pretrained(args.checkpoint)
    model_rule, model_px = coffee.model.match_rule.config, coffee.pose_threshold_px
    results = sweep_match_rules(
        coffee, samples, args.min_scores, args.max_matches, args.min_matches, names, args.thresholds
    )
    legend = list(dict.fromkeys(names))
    print(f"{len(results)} rules on {len(samples)} pairs; errors in degrees; mean by set:")
    for i, name in enumerate(legend):
        print(f"  [{i}] {name}: {names.count(name)} pairs")
    head = ("min_score", "max", "min", "px", "ok", "mean", "median", "med ok", "matches")
    sets = " ".join(f"{f'[{i}]':>6}" for i in range(len(legend)))
    print("{:>9} {:>5} {:>5} {:>5} {:>7} {:>7} {:>7} {:>7} {:>8}".format(*head) + f"  {sets}")

    def own(r: RuleScore) -> bool:
        return r.rule == model_rule and r.threshold_px == model_px

    shown = list(results[: args.top])
    shown += [r for r in results[args.top :] if own(r)]
    for r in shown:
        mark = "  <- the model's rule" if own(r) else ""
        print(
            f"{r.rule['min_score']:>9.2f} {r.rule['max_matches']:>5d} {r.rule['min_matches']:>5d} "
            f"{r.threshold_px:>5.2f} "
            f"{r.ok:>3d}/{r.pairs:<3d} {r.mean_deg:>7.2f} {r.median_deg:>7.2f} {r.median_ok_deg:>7.2f} "
            f"{r.mean_matches:>8.1f}  " + " ".join(f"{r.by_set[n]:>6.2f}" for n in legend) + mark
        )
    if args.json is not None:
        args.json.write_text(json.dumps([r.__dict__ for r in results], indent=2))


# The pose-check sweep's grids (python -m coffee.eval.calibrate pose-check).
RATIOS = (0.0, 0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9)
AGREEMENTS = (0.0, 0.25, 0.4, 0.5, 0.6, 0.75)
COVARIANCE_SCALES = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
COVARIANCE_FLOORS_DEG = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5)
COVERAGE_BAND = (0.90, 0.98)  # the target's share of returned poses inside their 95 % bound
WRONG_BAR = 0.005  # the target's share of wrong poses returned as found
NLL_CAP = 16.27  # chi-square(3)'s 99.9 % point: where gaussian_nll stops counting a pose's squared error


@dataclass
class CheckedPose:
    """One pair through ``relative_pose`` with a permissive check: what the rule and covariance read."""

    set: str
    ok: bool
    error_deg: float
    ratio: float
    agreement: float
    w: list[float]
    covariance: list[list[float]]


def pose_check_rows(
    coffee: Coffee, samples: Sequence[dict], names: Sequence[str], resamples: int, agreement_chi2: float = 0.0
) -> list:
    """Every pair through ``coffee.relative_pose`` with a check that keeps every pose and measures its
    agreement (with ``agreement_chi2``, under the pipeline's covariance model); each row keeps the solver's
    own covariance (the model taken off again: scale 1, no floor). The pipeline's rule is put back."""
    from coffee.eval.data import sample_frames
    from coffee.geometry import PoseCheck, rotation_vector

    shipped, coffee.pose_check = (
        coffee.pose_check,
        PoseCheck(resamples=resamples, agreement_chi2=agreement_chi2),
    )
    try:
        scale, floor = coffee.covariance_scale, math.radians(coffee.covariance_floor_deg)
        rows = []
        for s, name in zip(samples, names):
            f = sample_frames(s)
            est = coffee.relative_pose(f.image0, f.image1, f.K0, f.sun0, f.sun1, K1=f.K1)
            R_true = np.asarray(s["T_0to1"], np.float64).reshape(4, 4)[:3, :3]
            w = rotation_vector(R_true @ est.R.T)  # R_true = expm([w]x) @ R
            ratio = float(est.inliers.mean()) if len(est.inliers) else 0.0
            cov = ((est.rotation_covariance - floor**2 * np.eye(3)) / scale**2).tolist()
            error = math.degrees(float(np.linalg.norm(w)))
            rows.append(CheckedPose(name, bool(est.ok), error, ratio, float(est.agreement), w.tolist(), cov))
    finally:  # the pipeline as it came
        coffee.pose_check = shipped
    return rows


def check_outcome(
    rows: Sequence[CheckedPose], ratio: float, agreement: float
) -> tuple[np.ndarray, float, float]:
    """Which poses a rule keeps (mask), and its shares of wrong-but-found and of no-pose pairs."""
    kept = np.array([r.ok and r.ratio >= ratio and not (r.agreement < agreement) for r in rows], bool)
    wrong = np.array([r.error_deg > 10.0 for r in rows])
    n = max(len(rows), 1)
    return kept, float((kept & wrong).sum() / n), float((~kept).sum() / n)


def _modelled(r: CheckedPose, scale: float, floor_deg: float) -> np.ndarray:
    """The pose's rotation covariance under the model: ``scale^2 C + floor^2 I`` (radians^2)."""
    return scale**2 * np.asarray(r.covariance) + math.radians(floor_deg) ** 2 * np.eye(3)


def coverage(rows: Sequence[CheckedPose], scale: float, floor_deg: float) -> float:
    """The share of poses whose ``w^T C^-1 w`` is inside the chi-square(3) 95 % bound (C scaled, floored)."""
    from coffee.eval.bench.uncertainty import CHI2_95

    inside = []
    for r in rows:
        C, w = _modelled(r, scale, floor_deg), np.asarray(r.w)
        nees = float(w @ np.linalg.solve(C, w)) if np.isfinite(C).all() else math.inf
        inside.append(nees < CHI2_95["rotation"])
    return float(np.mean(inside)) if inside else float("nan")


def wrong_rate(wrong: int, pairs: int) -> float:
    """The rate of wrong poses returned as found that ``wrong`` of ``pairs`` pairs estimate: the posterior
    mean under Jeffreys' prior, ``(wrong + 1/2) / (pairs + 1)``. None of 128 is 0.4 %, none of 256 0.2 %,
    one of 256 0.6 %."""
    return (wrong + 0.5) / (pairs + 1)


def gaussian_nll(rows: Sequence[CheckedPose], scale: float, floor_deg: float) -> float:
    """The mean negative log-likelihood of the poses' errors ``w`` under ``N(0, C)`` (C scaled, floored),
    up to a constant: ``(min(w^T C^-1 w, NLL_CAP) + log det C) / 2``. Lower is a covariance that is both wide
    enough and no wider than it needs to be, pose by pose. The cap (:data:`NLL_CAP`) makes a pose far
    outside any sensible bound (a wrong pose) cost the same under every model, so that it does not choose the
    model. inf when a covariance is singular or not finite."""
    terms = []
    for r in rows:
        C, w = _modelled(r, scale, floor_deg), np.asarray(r.w)
        sign, logdet = np.linalg.slogdet(C) if np.isfinite(C).all() else (0.0, 0.0)
        if sign <= 0:
            return math.inf
        terms.append(0.5 * (min(float(w @ np.linalg.solve(C, w)), NLL_CAP) + logdet))
    return float(np.mean(terms)) if terms else float("nan")


def choose_covariance(rows: Sequence[CheckedPose], sets: Sequence[str]) -> tuple[float, float, bool]:
    """The covariance model kept for returned poses ``rows`` of validation sets ``sets``: ``(scale,
    floor_deg, calibrated)``. Among the grid's models with at least the band's low end of coverage on every
    set and the pooled coverage inside :data:`COVERAGE_BAND`, the lowest :func:`gaussian_nll`; if none is,
    the one whose worst set is nearest the band, then whose pooled coverage is nearest 95 %."""
    low, high = COVERAGE_BAND
    grid = list(itertools.product(COVARIANCE_SCALES, COVARIANCE_FLOORS_DEG))

    def per_set(model: tuple[float, float]) -> list[float]:
        values = [coverage([r for r in rows if r.set == n], *model) for n in sets]
        return [c for c in values if np.isfinite(c)]

    def calibrated(model: tuple[float, float]) -> bool:
        pooled = coverage(rows, *model)
        return all(c >= low for c in per_set(model)) and low <= pooled <= high

    held = [m for m in grid if calibrated(m)]
    if held:
        return (*min(held, key=lambda m: gaussian_nll(rows, *m)), True)

    def band(model: tuple[float, float]) -> tuple[float, float]:
        outside = max([max(low - c, c - high, 0.0) for c in per_set(model)] or [1.0])
        return outside, abs(coverage(rows, *model) - 0.95)

    return (*min(grid, key=band), False)


def _pose_check(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    samples, names = _pooled_sets(args.sets, args.pairs, p)
    coffee = Coffee.from_pretrained(args.checkpoint)
    rows = pose_check_rows(coffee, samples, names, args.resamples, args.agreement_chi2)
    legend = list(dict.fromkeys(names))
    found = sum(r.ok for r in rows)
    print(f"{len(rows)} pairs, {found} found by the solver; wrong = more than 10 deg off but returned")
    grid = []
    for ratio, agreement in itertools.product(RATIOS, AGREEMENTS):
        kept, wrong, none = check_outcome(rows, ratio, agreement)
        by_set = {n: check_outcome([r for r in rows if r.set == n], ratio, agreement)[1:] for n in legend}
        grid.append((ratio, agreement, wrong, none, by_set))
    pareto = []
    for g in sorted(grid, key=lambda g: (g[2], g[3])):
        if not pareto or g[3] < pareto[-1][3]:
            pareto.append(g)
    print(
        f"{'ratio':>6} {'agree':>6} {'wrong':>7} {'no pose':>8}  "
        + "  ".join(f"[{i}]" for i in range(len(legend)))
    )
    for i, name in enumerate(legend):
        print(f"  [{i}] {name}: {names.count(name)} pairs (wrong / no pose, %)")
    for ratio, agreement, wrong, none, by_set in pareto:
        cells = "  ".join(f"{100 * w:.0f}/{100 * n:.0f}" for w, n in by_set.values())
        print(f"{ratio:>6.2f} {agreement:>6.2f} {100 * wrong:>6.1f}% {100 * none:>7.1f}%  {cells}")
    meets = [g for g in grid if wrong_rate(round(g[2] * len(rows)), len(rows)) <= WRONG_BAR]
    ratio, agreement, wrong, none, _ = min(
        meets or grid, key=lambda g: (g[3], g[2]) if meets else (g[2], g[3])
    )
    print(
        f"kept: PoseCheck(min_inlier_ratio={ratio}, resamples={args.resamples}, min_agreement={agreement}, "
        f"agreement_chi2={args.agreement_chi2}): "
        f"{100 * wrong:.1f}% wrong but found, {100 * none:.1f}% no pose"
    )
    kept, _, _ = check_outcome(rows, ratio, agreement)
    returned = [r for r, k in zip(rows, kept) if k]

    scale, floor, calibrated = choose_covariance(returned, legend)
    print(
        "covariance: 95 % bound coverage of the returned poses, by set: "
        + ", ".join(
            f"[{i}] {100 * coverage([r for r in returned if r.set == n], scale, floor):.0f}%"
            for i, n in enumerate(legend)
        )
        + f"; pooled {100 * coverage(returned, scale, floor):.0f}% (solver's alone: "
        f"{100 * coverage(returned, 1.0, 0.0):.0f}%)"
    )
    print("likelihood loss (mean Gaussian NLL of the errors, lower says more) and coverage by set, pooled:")
    models = {(scale, floor): "kept"}
    models.setdefault((coffee.covariance_scale, coffee.covariance_floor_deg), "the pipeline's")
    for model in map(tuple, args.compare):
        models.setdefault(model, "asked")
    for (sc, fl), what in models.items():
        by_set = " ".join(
            f"{100 * coverage([r for r in returned if r.set == n], sc, fl):.0f}" for n in legend
        )
        print(
            f"  scale {sc:g}, floor {fl:g} deg ({what}): {gaussian_nll(returned, sc, fl):.3f}; "
            f"{by_set} %; {100 * coverage(returned, sc, fl):.1f} %"
        )
    held = "calibrated on every set" if calibrated else "no model in the grid is calibrated on every set"
    print(f"kept: covariance_scale={scale}, covariance_floor_deg={floor} ({held})")
    if args.json is not None:
        args.json.write_text(json.dumps([r.__dict__ for r in rows]))
    if args.plot is not None:
        from coffee.eval.plots import plot_pose_check_tradeoff

        plot_pose_check_tradeoff(grid, legend, (ratio, agreement), args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
