"""``python -m coffee.bench distortion``: COFFEE's pose through a distorted lens, against the same frames
rendered through a pinhole.

Score splits of the generator rendered with ``options.distortion=[k1,k2,p1,p2]`` beside one rendered with
the same seed and no distortion (the same bodies, poses and suns; ``coffee.data.render``), pair by pair:

- ``pinhole``: the pinhole split's frames, ``relative_pose(image0, image1, K, sun0, sun1)``;
- ``ignored``: the distorted frames taken as pinhole ones (what a user without ``--dist`` gets);
- ``frames``: ``relative_pose(..., dist0=dist)``: the frames undistorted before the detector (shipped);
- ``points``: the detector and matcher on the distorted frames (the sun's vanishing point of the pinhole
  model), the matched keypoints undistorted before the same pose solver (``Coffee.solve``'s settings).

Each row: the split's distortion, the way, pairs with a pose, the median rotation error over the pairs that
the pinhole frames and every way of that distortion solved and its ratio to the pinhole's, the mean (a pair
without a pose counts 180 degrees) and the median translation direction error, in degrees.

    python -m coffee.bench distortion --pinhole ROOT_PIN --distorted ROOT_A ROOT_B [--split val] [--json OUT]
    python -m coffee.bench distortion --table OUT      # the table of an earlier run
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
from pathlib import Path

import numpy as np
import torch

from coffee.data import AsteroidPairs
from coffee.geometry.distortion import undistort_points
from coffee.geometry.pose import translation_angle_error
from coffee.geometry.rotation import rotation_error
from coffee.pipeline import Coffee

__all__ = ["WAYS", "format_table", "main", "score_split"]

WAYS = ("pinhole", "ignored", "frames", "points")


def _errors(R: np.ndarray, t: np.ndarray, ok: bool, T: np.ndarray) -> tuple[float, float]:
    if not ok:
        return 180.0, 180.0
    return (
        float(np.degrees(rotation_error(np.asarray(R), T[:3, :3]))),
        float(np.degrees(translation_angle_error(np.asarray(t), T[:3, 3]))),
    )


def _points_way(model: Coffee, s: dict, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    K = s["K0"].double().numpy()
    f0 = model.extract(s["image0"][0].numpy(), K, s["sun0"].numpy())
    f1 = model.extract(s["image1"][0].numpy(), K, s["sun1"].numpy())
    m = model.match(f0, f1)
    Kt, dt = torch.from_numpy(K)[None], torch.from_numpy(dist)[None]
    ideal = lambda pts: undistort_points(torch.from_numpy(pts)[None], Kt, dt)[0].numpy() if len(pts) else pts
    # The same matches with undistorted positions, through the same solver as relative_pose.
    moved = dataclasses.replace(m, points1=ideal(m.points1))
    moved.__dict__["keypoints0"] = ideal(m.keypoints0)  # a cached property: the instance's value wins
    est = model.solve(moved, K)
    return est.R, est.t, bool(est.ok)


def score_split(model: Coffee, root: Path, split: str, ways: tuple[str, ...]) -> dict[str, list]:
    """Per way, per pair ``(rotation error, translation error)`` in degrees on one split."""
    manifest = json.loads((Path(root) / split / "manifest.json").read_text())
    dist = np.asarray(manifest["options"].get("distortion") or [], dtype=np.float64)
    pairs = AsteroidPairs(root, split)
    out: dict[str, list] = {w: [] for w in ways}
    for i in range(len(pairs)):
        s = pairs[i]
        args = (s["image0"][0].numpy(), s["image1"][0].numpy(), s["K0"].numpy(), s["sun0"].numpy())
        T = s["T_0to1"].double().numpy()
        for w in ways:
            if w == "points":
                R, t, ok = _points_way(model, s, dist)
            else:
                kw = {"dist0": dist} if w == "frames" and dist.size else {}
                est = model.relative_pose(*args, s["sun1"].numpy(), **kw)
                R, t, ok = est.R, est.t, est.ok
            out[w].append(_errors(R, t, ok, T))
    return out


def format_table(results: dict[str, list]) -> str:
    """The markdown table of :func:`main`'s results (``{"pinhole": [...], "<dist>/<way>": [...]}``).

    Medians are over the pairs that the pinhole frames and every way on the same distortion solved, so that
    each row of a distortion scores the same pairs; the mean counts a pair without a pose as 180 degrees.
    """
    pin = np.asarray(results["pinhole"], dtype=np.float64).reshape(-1, 2)
    names = list(dict.fromkeys(k.rsplit("/", 1)[0] for k in results if k != "pinhole"))
    lines = [
        "| distortion (k1 k2 p1 p2) | way | poses | pairs compared | median rot. err. [deg] | vs pinhole "
        "| mean rot. err. [deg] | median t err. [deg] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        ways = {k.rsplit("/", 1)[1]: np.asarray(v, dtype=np.float64).reshape(-1, 2)
                for k, v in results.items() if k.rsplit("/", 1)[0] == name}  # fmt: skip
        common = pin[:, 0] < 180
        for e in ways.values():
            common &= e[:, 0] < 180
        n = int(common.sum())
        base = float(np.median(pin[common, 0])) if n else float("nan")
        for way, e in [("pinhole", pin), *ways.items()]:
            med = float(np.median(e[common, 0])) if n else float("nan")
            ratio = "" if way == "pinhole" else f"{med / base:.2f}x"
            lines.append(
                f"| {name} | {way} | {int((e[:, 0] < 180).sum())}/{len(e)} | {n} | {med:.3f} | {ratio} | "
                f"{e[:, 0].mean():.2f} | {np.median(e[common, 1]) if n else float('nan'):.2f} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m coffee.bench distortion", description=__doc__)
    p.add_argument("--pinhole", help="root of the split rendered without distortion")
    p.add_argument("--distorted", nargs="+", default=[], help="roots of the same split with distortion")
    p.add_argument("--split", default="val")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--json", help="write the per-pair errors here")
    p.add_argument("--table", metavar="JSON", help="print the table of an earlier run's --json and stop")
    a = p.parse_args(argv)
    if a.table:
        print(format_table(json.loads(Path(a.table).read_text())))
        return
    if not a.pinhole or not a.distorted:
        p.error("--pinhole and --distorted are required (or --table)")
    torch.set_num_threads(1)
    model = Coffee.from_pretrained(a.checkpoint)
    results = {"pinhole": score_split(model, Path(a.pinhole), a.split, ("pinhole",))["pinhole"]}
    for root in a.distorted:
        manifest = json.loads((Path(root) / a.split / "manifest.json").read_text())
        name = " ".join(f"{v:g}" for v in manifest["options"].get("distortion") or [])
        for way, errs in score_split(model, Path(root), a.split, ("ignored", "frames", "points")).items():
            results[f"{name}/{way}"] = errs
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1) + "\n")
    print(f"machine: {platform.processor() or platform.machine()}, torch threads 1")
    print(format_table(results))


if __name__ == "__main__":
    main()
