"""``python -m coffee.bench pipeline``: COFFEE's stages and whole pipeline beside OpenCV's and learned ones.

On the same frames in the same run: per-frame times of COFFEE's stages (resample, detector, descriptor,
matcher, pose) and of the whole tracking step (describe one new frame, match it with the previous one, solve
the pose), beside the OpenCV pipelines (detect, describe, brute-force ratio-test match, RANSAC) and the
learned ones, DISK+LightGlue, ALIKED+LightGlue and XFeat+LighterGlue (:mod:`coffee.eval.learned`, one network
pass for detect + describe, then the matcher and the same pose solver; ``--no-learned`` skips them, they
take seconds a frame on a CPU), with peak memory, on the CPU and on the GPU when there is one. It prints
ratios to SIFT and to COFFEE on the same device, since absolute times on a shared machine are noisy: the
paper's "an order of magnitude faster than deep learning pipelines" is the ``COFFEE faster by`` column of
the learned rows. The methods take turns, one pass over the frames each per round (``--repeats`` rounds),
so that a change of a shared machine's load weighs on all of them alike. :func:`bench_method` times any
:class:`~coffee.eval.baselines.FeatureMethod`.

COFFEE runs the shipped reference model (``Coffee.from_pretrained()``, its runtime as it ships: ONNX Runtime
for the shipped weights on a CPU; ``--runtime torch onnx int8 bf16`` times each, one row each), or the
weights of ``--checkpoint``;
``--random-weights`` times the default architecture with random weights instead. ``--matcher-rank R`` adds a
row ``COFFEE rR`` in the same rounds: those weights with the matcher compressed to rank ``R``
(``coffee.matching.compress``), fitted on ``--calibration ROOT:SPLIT[:N]`` or, by default, on 4 pairs of
the val split rendered here (seed 1; the timed pairs: seed 0). The detector and
descriptor do not depend on weights; the matcher's adaptive depth and width do (random weights rarely stop
early, so its time is then an upper bound; ``--no-adaptive`` turns both off). Every pose stage solves on
the same number of best matches (``--pose-k``) so that RANSAC sees the same work.
"""

from __future__ import annotations

import argparse
import os
import platform
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from coffee.checks import as_tensor
from coffee.eval.baselines import FeatureMethod, OpenCVMethod, build_method, match_descriptors
from coffee.eval.data import render_pairs
from coffee.eval.timing import (
    DETECT_DESCRIBE,
    PARTS,
    StageTimes,
    run_frames,
    run_rounds,
    set_threads,
)
from coffee.geometry import estimate_relative_pose
from coffee.matching.metrics import rank_matches
from coffee.model import CoffeeModel
from coffee.pipeline import RUNTIMES, Coffee
from coffee.timing import stage

__all__ = ["bench_coffee", "bench_method", "bench_opencv", "bench_parser", "main", "report", "run_benchmarks"]


def _top(matches: np.ndarray, scores: np.ndarray, k: int) -> np.ndarray:
    return matches[rank_matches(scores)[:k]]


def bench_coffee(
    frames: list[dict],
    device: torch.device,
    checkpoint: str | None = None,
    max_keypoints: int | None = None,
    pose_k: int = 500,
    adaptive: bool = True,
    repeats: int = 1,
    pose_trials: int = 3,
    retry_matches: int | None = None,
    model_config: Mapping[str, Any] | None = None,
    name: str = "COFFEE",
    runtime: str = "auto",
) -> StageTimes:
    """Time COFFEE's stages on every pair (frame 1 described, matched with frame 0, pose solved).

    Every stage is the one model's: ``CoffeeModel.extract`` (resampling to the working scale, detector,
    descriptor, timed inside it), ``Coffee.match`` (the matcher and the shipped match rule, and the
    second look on a pair with few matches), then the pose stage: the match refiner and its confidence
    (when the weights have one; it runs inside ``match``, its time is moved here) and the solver on
    the best ``pose_k`` with the pipeline's threshold and polish (``pose_refine``), run ``pose_trials``
    times: ``Coffee.solve``, as ``relative_pose``.

    Args:
        checkpoint: COFFEE's weights; None: the shipped reference model.
        max_keypoints: COFFEE's keypoint budget (None: its weights').
        adaptive: the matcher's adaptive depth and width (False: every layer, every keypoint).
        retry_matches: the pipeline's second look (None: as it ships); the note says on how many pairs it
            ran.
        model_config: a ``CoffeeModel`` config to time with random weights instead of any weights file
            (``{}``: the default architecture).
        name: the record's name before the device (``"COFFEE"``: the row the ratios refer to).
        runtime: ``Coffee.from_pretrained``'s: ``"auto"`` (as it ships), ``"torch"``, ``"bf16"``, ``"onnx"``
            or ``"int8"`` (these two exported into the cache first when needed, outside the timing). The
            record's note says which ran.
    """
    if model_config is not None:
        coffee = Coffee(CoffeeModel.from_config(model_config), pose_trials=pose_trials)
        note = "random weights (timing of detector/descriptor does not depend on them; matcher: upper bound)"
    else:
        coffee = Coffee.from_pretrained(
            checkpoint, map_location=device, pose_trials=pose_trials, runtime=runtime
        )
        note = f"weights: {checkpoint or 'the shipped reference'}; runtime {coffee.runtime}"
    if max_keypoints is not None:
        coffee.detector.max_keypoints = max_keypoints
    if not adaptive:
        coffee.matcher.depth_confidence, coffee.matcher.width_confidence = -1.0, -1.0
    if retry_matches is not None:
        coffee.retry_matches = int(retry_matches)
    coffee = coffee.to(device).eval()
    model = coffee.model
    rec = StageTimes(
        f"{name} ({device.type})", note=note + "; resample: to the working scale", device=device.type
    )

    looks: list[bool] = []  # per recorded pair: did it take the second look

    def prep(x, shape):
        return as_tensor(x, torch.float32, device).reshape(shape)

    def one(sample: dict, record: bool) -> None:
        img0 = prep(sample["image0"], (1, 1, *sample["image0"].shape[-2:]))
        img1 = prep(sample["image1"], (1, 1, *sample["image1"].shape[-2:]))
        K0, K1 = prep(sample["K0"], (1, 3, 3)), prep(sample["K1"], (1, 3, 3))
        s0, s1 = prep(sample["sun0"], (1, 3)), prep(sample["sun1"], (1, 3))
        timings: dict[str, float] = {}
        with torch.inference_mode():
            f0 = model.extract(img0, K0, s0)
            f1 = model.extract(img1, K1, s1, timings=timings)
        inner: dict[str, float] = {}
        with stage(timings, "matcher", cuda=device.type == "cuda"):
            matches = coffee.match(f0, f1, timings=inner)
        with stage(timings, "pose"):
            coffee.solve(matches[:pose_k], sample["K0"].numpy(), sample["K1"].numpy())
        # The match refiner runs inside Coffee.match but serves the pose: its time counts there.
        refine = inner.get("refine", 0.0)
        timings["matcher"] -= refine
        timings["pose"] += refine
        if record:
            rec.add_frame(timings, int(matches.features1.mask.sum()), len(matches))  # the look kept
            looks.append("redetect" in inner)

    run_frames(rec, one, frames, device, repeats)
    rec.note += f"; second look (retry_matches {coffee.retry_matches}) on {sum(looks)} of {len(looks)} pairs"
    return rec


def bench_opencv(
    kind: str,
    frames: list[dict],
    max_keypoints: int = 2048,
    ratio: float = 0.8,
    pose_k: int = 500,
    repeats: int = 1,
    pose_trials: int = 3,
) -> StageTimes:
    """Time an OpenCV pipeline: detect, describe, 2-NN ratio-test match, RANSAC five-point (run
    ``pose_trials`` times, as ``estimate_relative_pose``)."""
    method = OpenCVMethod(kind, max_keypoints, ratio)
    det = method.detector
    rec = StageTimes(method.name, note="OpenCV, CPU")

    def u8(x) -> np.ndarray:
        return np.clip(np.rint(np.asarray(x, np.float32).squeeze() * 255), 0, 255).astype(np.uint8)

    def one(sample: dict, record: bool) -> None:
        f0 = method.detect_and_describe(np.asarray(sample["image0"]).squeeze())
        img1 = u8(sample["image1"])
        timings: dict[str, float] = {}
        with stage(timings, "detector"):
            kps = det.detect(img1, None)
            if kind == "akaze" and len(kps) > max_keypoints:
                kps = sorted(kps, key=lambda k: -k.response)[:max_keypoints]
        with stage(timings, "descriptor"):
            kps, desc = det.compute(img1, kps)
        with stage(timings, "matcher"):
            if desc is None:
                desc = np.zeros((0, f0.descriptors.shape[1]), f0.descriptors.dtype)
            matches, scores = match_descriptors(f0.descriptors, desc, ratio, method.binary)
        with stage(timings, "pose"):
            k1 = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
            top = _top(matches, scores, pose_k)
            estimate_relative_pose(
                f0.keypoints[top[:, 0]],
                k1[top[:, 1]],
                sample["K0"].numpy(),
                sample["K1"].numpy(),
                trials=pose_trials,
            )
        if record:
            rec.add_frame(timings, len(kps), len(matches))

    return run_frames(rec, one, frames, torch.device("cpu"), repeats)


def bench_method(
    method: FeatureMethod, frames: list[dict], pose_k: int = 500, repeats: int = 1, pose_trials: int = 3
) -> StageTimes:
    """Time a :class:`~coffee.eval.baselines.FeatureMethod` on every pair (frame 1 described, matched, posed).

    Args:
        method: an available method (e.g. ``build_method("disk")``).
        frames: pair samples (``image0, image1 (1,H,W)``, ``K0, K1 (3,3)``).
        pose_k: best matches given to RANSAC + five-point.
        repeats: passes over the frames.
        pose_trials: runs of the solver, the best kept (``estimate_relative_pose``'s ``trials``).

    Returns:
        Per-frame times: ``detect+describe``, ``matcher``, ``pose``; keypoint and match counts. The record is
        named ``"<method> (<device>)"`` for a torch method (like COFFEE's), plainly for the OpenCV ones.

    Raises:
        ValueError: the method is unavailable.
    """
    if method.unavailable:
        raise ValueError(f"{method.name} is {method.unavailable}")
    device = getattr(method, "device", None)
    name = method.name if device is None else f"{method.name} ({torch.device(device).type})"
    device = torch.device("cpu" if device is None else device)
    rec = StageTimes(name, note=f"{device}; one network pass detects and describes", device=device.type)

    def one(sample: dict, record: bool) -> None:
        f0 = method.detect_and_describe(sample["image0"])
        timings: dict[str, float] = {}
        with stage(timings, DETECT_DESCRIBE, cuda=device.type == "cuda"):
            f1 = method.detect_and_describe(sample["image1"])
        with stage(timings, "matcher", cuda=device.type == "cuda"):
            matches, scores = method.match(f0, f1)
        with stage(timings, "pose"):
            top = _top(matches, scores, pose_k)
            K0, K1 = (np.asarray(sample[k], np.float64) for k in ("K0", "K1"))
            estimate_relative_pose(
                f0.keypoints[top[:, 0]], f1.keypoints[top[:, 1]], K0, K1, trials=pose_trials
            )
        if record:
            rec.add_frame(timings, len(f1), len(matches))

    return run_frames(rec, one, frames, device, repeats)


def _fps(ms: float) -> float:
    return 1e3 / ms if ms > 0 else float("nan")


def _ratio(num: StageTimes | None, den: StageTimes | None) -> float:
    """``num.frame_ms / den.frame_ms``: how many times ``den``'s step fits into ``num``'s."""
    if num is None or den is None or not den.frame_ms > 0:
        return float("nan")
    return num.frame_ms / den.frame_ms


def report(records: list[StageTimes], reference: str = "SIFT", coffee: str = "COFFEE") -> str:
    """The stage table and the pipeline table with ratios to ``reference`` and to COFFEE.

    ``fps vs <reference>``: a row's frame rate over the reference's. ``COFFEE faster by``: the row's time
    per frame over COFFEE's on the same device (the record named ``"<coffee> (<device>)"``; OpenCV runs on
    the CPU), i.e. how many times faster COFFEE is than that pipeline.
    """
    stages = (*PARTS, DETECT_DESCRIBE, "matcher", "pose")
    ref = next((r for r in records if r.name == reference), None)
    coffees = {r.device: r for r in records if r.name == f"{coffee} ({r.device})"}
    width = max([16, *(len(r.name) + 2 for r in records)])
    lines = [
        "per-frame stage times [ms] (median) and fps; detect+describe = resample + detector + descriptor"
    ]
    lines.append(f"{'method':<{width}}" + "".join(f"{s:>19}" for s in stages))
    for r in records:
        cells = "".join(
            f"{r.ms(s):>9.1f} ({_fps(r.ms(s)):>7.1f})"
            if s in r.stages or s == DETECT_DESCRIBE
            else f"{'-':>19}"
            for s in stages
        )
        lines.append(f"{r.name:<{width}}{cells}")
    lines.append("")
    lines.append(
        f"{'pipeline':<{width}}{'ms/frame':>10}{'fps':>9}{'peak MiB':>10}{'fps vs ' + reference:>14}"
        f"{coffee + ' faster by':>18}{'keypoints':>11}{'matches':>9}"
    )
    for r in records:
        kp = f"{np.mean(r.keypoints):>11.0f}" if r.keypoints else f"{'-':>11}"
        nm = f"{np.mean(r.matches):>9.0f}" if r.matches else f"{'-':>9}"
        lines.append(
            f"{r.name:<{width}}{r.frame_ms:>10.1f}{_fps(r.frame_ms):>9.1f}{r.peak_mib:>10.1f}"
            f"{_ratio(ref, r):>13.2f}x{_ratio(r, coffees.get(r.device)):>17.2f}x{kp}{nm}"
        )
    for r in records:
        if r.note:
            lines.append(f"  {r.name}: {r.note}")
    return "\n".join(lines)


def bench_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """The options every pipeline-style bench shares (frames, COFFEE, budgets, rounds, devices, threads)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--size", type=int, default=512, help="image side when frames are rendered here")
    p.add_argument("--pairs", type=int, default=4, help="pairs (frames) to time")
    p.add_argument("--data", default=None, help="root of a generated split to read instead of rendering")
    p.add_argument("--split", default="test")
    p.add_argument(
        "--checkpoint", default=None, help="COFFEE weights, .pt or .ckpt (default: the shipped reference)"
    )
    p.add_argument(
        "--random-weights",
        action="store_true",
        help="COFFEE's default architecture with random weights instead of any weights file",
    )
    p.add_argument("--max-keypoints", type=int, default=2048, help="keypoint budget of the other methods")
    p.add_argument(
        "--coffee-max-keypoints",
        type=int,
        default=None,
        help="COFFEE's keypoint budget (default: its weights', as Coffee.relative_pose runs them)",
    )
    p.add_argument("--pose-k", type=int, default=500, help="best matches given to every pose solver")
    p.add_argument("--repeats", type=int, default=2, help="rounds: each method once over the frames")
    p.add_argument(
        "--device", default="auto", choices=["auto", "cpu", "cuda"], help="COFFEE and learned devices"
    )
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads, the same for all")
    p.add_argument("--no-adaptive", action="store_true", help="COFFEE's matcher without adaptive depth/width")
    p.add_argument(
        "--pose-trials", type=int, default=3, help="runs of every pose solver, the best kept (1: one run)"
    )
    p.add_argument(
        "--retry-matches", type=int, default=None, help="COFFEE's second look below this many matches "
        "(Coffee.retry_matches; default: as it ships, 0: one look)",
    )  # fmt: skip
    p.add_argument(
        "--matcher-rank", type=int, action="append", default=None, metavar="R",
        help="also time COFFEE with its matcher compressed to rank R (coffee.matching.compress); repeatable",
    )  # fmt: skip
    p.add_argument(
        "--runtime", nargs="+", default=["auto"], choices=list(RUNTIMES),
        help="COFFEE's runtimes to time (Coffee.from_pretrained's; default auto, as it ships: ONNX Runtime "
        "for the shipped weights on a CPU); the first is the COFFEE row",
    )  # fmt: skip
    p.add_argument(
        "--calibration", default=None, metavar="ROOT:SPLIT[:N]",
        help="pairs --matcher-rank is fitted on (default: 4 val pairs rendered here, seed 1)",
    )  # fmt: skip
    return p


def _devices(choice: str) -> list[torch.device]:
    devices = [torch.device("cpu")] if choice in ("auto", "cpu") else []
    if choice in ("auto", "cuda") and torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    if not devices:
        raise SystemExit("--device cuda but no GPU is visible")
    return devices


def run_benchmarks(args: argparse.Namespace, opencv: list[str], learned: list[str]) -> list[StageTimes]:
    """COFFEE and the ``learned`` methods on every device, the ``opencv`` ones on the CPU, in rounds; prints
    the machine, the report and the targets and returns the records (COFFEE first, then OpenCV, learned)."""
    import cv2

    # One thread count for torch and OpenCV: the comparison is per core, whatever the machine has.
    set_threads(args.threads)
    frames = render_pairs(args.data, args.split, args.pairs, args.size)
    devices = _devices(args.device)
    h, w = frames[0]["image0"].shape[-2:]
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    coffee_budget = args.coffee_max_keypoints or "its weights'"
    print(
        f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
        f"{torch.get_num_threads()} torch / {cv2.getNumThreads()} OpenCV threads, {gpu}; {len(frames)} pairs "
        f"of {w}x{h}, {args.repeats} rounds, {args.max_keypoints} keypoints max (COFFEE: {coffee_budget}), "
        f"pose on the {args.pose_k} best matches, {args.pose_trials} run(s) of the solver"
    )
    trials = args.pose_trials
    runtimes = list(dict.fromkeys(getattr(args, "runtime", None) or ["auto"]))
    if args.random_weights and {"onnx", "int8", "bf16"} & set(runtimes):
        raise SystemExit("--runtime onnx / int8 / bf16 run trained weights: drop --random-weights")
    # Each runtime's row; ONNX, int8 and bf16 run on the CPU only (auto: PyTorch on a GPU). The first
    # runtime's is the "COFFEE" row.
    variants = [
        (rt, dev) for rt in runtimes for dev in devices if rt in ("auto", "torch") or dev.type == "cpu"
    ]

    def label(base: str, rt: str) -> str:
        return base if rt == runtimes[0] else f"{base} {rt}"

    coffee = [
        lambda dev=dev, rt=rt: bench_coffee(
            frames,
            dev,
            args.checkpoint,
            args.coffee_max_keypoints,
            args.pose_k,
            adaptive=not args.no_adaptive,
            pose_trials=trials,
            retry_matches=args.retry_matches,
            model_config={} if args.random_weights else None,
            name=label("COFFEE", rt),
            runtime=rt,
        )
        for rt, dev in variants
    ]
    for rank, path in _compressed(args, w):
        coffee += [
            lambda dev=dev, rank=rank, path=path, rt=rt: bench_coffee(
                frames,
                dev,
                path,
                args.coffee_max_keypoints,
                args.pose_k,
                adaptive=not args.no_adaptive,
                pose_trials=trials,
                retry_matches=args.retry_matches,
                name=label(f"COFFEE r{rank}", rt),
                runtime=rt,
            )
            for rt, dev in variants
        ]
    classical = [
        lambda name=name: bench_opencv(
            name, frames, args.max_keypoints, pose_k=args.pose_k, pose_trials=trials
        )
        for name in opencv
    ]
    deep = []
    for dev in devices:
        for name in learned:
            method = build_method(name, max_keypoints=args.max_keypoints, device=str(dev))
            if method.unavailable:
                print(f"{method.name}: {method.unavailable}")
                continue
            deep.append(lambda method=method: bench_method(method, frames, args.pose_k, pose_trials=trials))
    records = run_rounds([*coffee, *classical, *deep], args.repeats)
    print(report(records))
    _targets(records, w)
    return records


def _compressed(args: argparse.Namespace, size: int) -> list[tuple[int, str]]:
    """``(rank, weights file)`` of each ``--matcher-rank``: the timed weights with the matcher compressed,
    written to a temporary directory (none without ``--matcher-rank``)."""
    ranks = getattr(args, "matcher_rank", None) or []
    if not ranks:
        return []
    if args.random_weights:
        raise SystemExit("--matcher-rank compresses trained weights: drop --random-weights")
    import tempfile
    from pathlib import Path

    from coffee.eval.data import load_pairs
    from coffee.matching.compress import compress_model
    from coffee.weights import load_weights, save_weights, weights_path

    if args.calibration is None:
        samples = render_pairs(None, "val", 4, size, seed=1)
        source = "4 val pairs rendered here (seed 1)"
    else:
        root, _, rest = args.calibration.partition(":")
        split, _, n = rest.partition(":")
        samples = load_pairs(root, split or "val", int(n) if n else 4)
        source = f"{len(samples)} pairs of {root}:{split or 'val'}"
    base = load_weights(weights_path(args.checkpoint or "reference")).eval()
    out = Path(tempfile.mkdtemp(prefix="coffee-rank-"))
    print(f"matcher compressed to rank {', '.join(map(str, ranks))}, fitted on {source}")
    return [(r, str(save_weights(compress_model(base, samples, r), out / f"rank{r}.pt"))) for r in ranks]


def _targets(records: list[StageTimes], size: int) -> None:
    """The paper's speed claims, read off the records."""
    by_name = {r.name: r for r in records}
    cpu, sift = by_name.get("COFFEE (cpu)"), by_name.get("SIFT")
    if cpu is not None and sift is not None:
        verdict = "yes" if cpu.frame_ms <= sift.frame_ms else "no"
        ratio = sift.frame_ms / cpu.frame_ms
        print(
            f"target (CPU, 512 px; here {size} px): COFFEE at least as fast as SIFT: {verdict} ({ratio:.2f}x)"
        )
    for dev, rec in ((r.device, r) for r in records if r.name.startswith("COFFEE (")):
        deep = [r for r in records if r.device == dev and DETECT_DESCRIBE in r.stages]  # one-pass networks
        if deep:
            cells = ", ".join(f"{r.name} {_ratio(r, rec):.1f}x" for r in deep)
            n = sum(_ratio(r, rec) >= 10 for r in deep)
            print(
                f"target ({dev}): an order of magnitude faster than deep learning pipelines: "
                f"{n} of {len(deep)} at least 10x ({cells})"
            )
    gpu_rec = by_name.get("COFFEE (cuda)")
    if gpu_rec is not None:
        fps = _fps(gpu_rec.frame_ms)
        print(f"target (GPU): faster than the paper's 70 fps: {'yes' if fps > 70 else 'no'} ({fps:.1f} fps)")


def main(argv: list[str] | None = None) -> None:
    p = bench_parser("python -m coffee.bench pipeline", __doc__.splitlines()[0])
    p.add_argument("--methods", default="sift,orb,akaze", help="OpenCV pipelines beside COFFEE")
    p.add_argument(
        "--learned", default="disk,aliked,xfeat", help="learned pipelines (coffee.eval.baselines names)"
    )
    p.add_argument("--no-learned", action="store_true", help="skip the learned pipelines (quick runs)")
    args = p.parse_args(argv)
    learned = [] if args.no_learned else [m for m in args.learned.split(",") if m]
    run_benchmarks(args, [m for m in args.methods.split(",") if m], learned)
