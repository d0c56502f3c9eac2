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
so that a change of a shared machine's load weighs on all of them alike.

Without ``--checkpoint`` COFFEE runs with random weights. The detector and descriptor do not depend on
weights; the matcher's adaptive depth and width do (random weights rarely stop early, so its time is an
upper bound; ``--no-adaptive`` turns both off). Every pose stage solves on the same number of best matches
(``--pose-k``) so that RANSAC sees the same work.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import platform
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from coffee.bench import set_threads
from coffee.checks import as_tensor

__all__ = [
    "DETECT_DESCRIBE",
    "PeakMemory",
    "StageTimes",
    "bench_coffee",
    "bench_opencv",
    "load_frames",
    "main",
    "run_benchmarks",
    "run_frames",
    "run_rounds",
]

# One stage for methods whose network detects and describes in one pass (the learned baselines); for the
# others it is the sum of their resample, detector and descriptor stages.
DETECT_DESCRIBE = "detect+describe"
_PARTS = ("resample", "detector", "descriptor")


class PeakMemory:
    """Peak memory above the level at entry: CUDA allocator peak on a GPU, sampled resident set on CPU.

    The CPU figure samples ``/proc/self/statm`` every millisecond in a thread (the process's resident set,
    so it includes every library's allocations and is coarse: +-1 MiB). Memory the allocator freed earlier
    but kept resident would be reused without raising the resident set, so glibc is asked to hand it back
    (``malloc_trim``) before the baseline is read.
    """

    def __init__(self, device: torch.device) -> None:
        self.device, self.peak_mib = device, 0.0
        self._stop = threading.Event()

    @staticmethod
    def _rss() -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError):
            return 0

    @staticmethod
    def _trim() -> None:
        with contextlib.suppress(OSError, AttributeError):  # not glibc: the baseline stays as it is
            ctypes.CDLL("libc.so.6").malloc_trim(0)

    def _watch(self) -> None:
        while not self._stop.is_set():
            self._max = max(self._max, self._rss())
            time.sleep(0.001)

    def __enter__(self) -> PeakMemory:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._base = torch.cuda.memory_allocated(self.device)
        else:
            self._trim()
            self._base = self._max = self._rss()
            self._thread = threading.Thread(target=self._watch, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak_mib = (torch.cuda.max_memory_allocated(self.device) - self._base) / 2**20
        else:
            self._stop.set()
            self._thread.join()
            # A last sample: the watcher may not have run since the latest allocation (it waits for the GIL).
            self._max = max(self._max, self._rss())
            self.peak_mib = max(self._max - self._base, 0) / 2**20


@dataclass
class StageTimes:
    """Per-frame wall times (seconds) of each stage, and the peak memory of the whole run."""

    name: str
    stages: dict[str, list[float]] = field(default_factory=dict)
    peak_mib: float = float("nan")
    note: str = ""
    device: str = "cpu"
    keypoints: list[int] = field(default_factory=list)
    matches: list[int] = field(default_factory=list)

    def add(self, stage: str, seconds: float) -> None:
        self.stages.setdefault(stage, []).append(seconds)

    def add_pipeline(self, t0: float, t1: float, t2: float, t3: float, t4: float) -> None:
        """One frame's detector, descriptor, matcher and pose times from five time stamps."""
        stamps = (t0, t1, t2, t3, t4)
        for i, stage in enumerate(("detector", "descriptor", "matcher", "pose")):
            self.add(stage, stamps[i + 1] - stamps[i])

    def ms(self, stage: str) -> float:
        """Median of a stage in ms (``detect+describe``: the sum of the parts where it is not one stage)."""
        if stage == DETECT_DESCRIBE and stage not in self.stages and any(s in self.stages for s in _PARTS):
            return sum(self.ms(s) for s in _PARTS if s in self.stages)
        v = self.stages.get(stage, [])
        return 1e3 * float(np.median(v)) if v else float("nan")

    def extend(self, other: StageTimes) -> None:
        """Add another run's frames of the same method (one more round)."""
        for stage, seconds in other.stages.items():
            self.stages.setdefault(stage, []).extend(seconds)
        self.keypoints += other.keypoints
        self.matches += other.matches
        self.peak_mib = float(np.nanmax([self.peak_mib, other.peak_mib]))

    @property
    def frame_ms(self) -> float:
        """One tracking step: every stage once (median of each)."""
        return float(sum(self.ms(s) for s in self.stages))


def _timer(device: torch.device) -> Callable[[], float]:
    if device.type == "cuda":

        def now() -> float:
            torch.cuda.synchronize(device)
            return time.perf_counter()

        return now
    return time.perf_counter


def load_frames(data: str | None, split: str, num_pairs: int, size: int, seed: int = 0) -> list[dict]:
    """Pairs from ``data/split`` (an existing generated split), or a split rendered now.

    Rendered frames follow the reference data's recipe (icosphere level 6, 4 spp), the surfaces the model
    was trained on: the coarse meshes of the tests' tiny splits show so few shadows at 512 px that every
    method finds a few dozen keypoints, and the matcher's share of the time, which grows with them, shrinks.
    """
    from coffee.data import AsteroidPairs, generate_split
    from coffee.data.options import REFERENCE_DATA_OPTIONS

    if data is not None:
        ds = AsteroidPairs(data, split)
    else:
        root = Path(tempfile.mkdtemp(prefix="coffee-bench-"))
        generate_split(root, split, num_pairs, size, seed=seed, progress=False, **REFERENCE_DATA_OPTIONS)
        ds = AsteroidPairs(root, split)
    return [ds[i] for i in range(min(num_pairs, len(ds)))]


def run_frames(
    rec: StageTimes, one: Callable[[dict, bool], None], frames: list[dict], device: torch.device, repeats: int
) -> StageTimes:
    """``one(sample, record)`` on one warm-up frame, then ``repeats`` passes over ``frames`` (peak memory)."""
    one(frames[0], False)  # lazy initialisation and allocations stay out of the times
    with PeakMemory(device) as mem:
        for _ in range(repeats):
            for sample in frames:
                one(sample, True)
    rec.peak_mib = mem.peak_mib
    return rec


def run_rounds(benches: list[Callable[[], StageTimes]], rounds: int) -> list[StageTimes]:
    """Each bench once per round, in turn, its records merged over the rounds.

    Round-robin rather than one method after the other, so that a change of the machine's load (a shared
    machine) reaches every method alike; the report takes medians over all the frames of all rounds.
    """
    records: list[StageTimes] = []
    for _ in range(rounds):
        for i, bench in enumerate(benches):
            rec = bench()
            if len(records) <= i:
                records.append(rec)
            else:
                records[i].extend(rec)
    return records


def _top(matches: np.ndarray, scores: np.ndarray, k: int) -> np.ndarray:
    return matches[np.argsort(-scores, kind="stable")[:k]]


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
) -> StageTimes:
    """Time COFFEE's stages on every pair (frame 1 described, matched with frame 0, pose solved).

    Every stage is the one model's: ``CoffeeModel.extract`` (resampling to the working scale, detector,
    descriptor, timed inside it), ``Coffee.match_pair`` (the matcher and the shipped match rule, and the
    second look on a pair with few matches), then the pose stage: the match refiner and its confidence
    (when the weights have one; it runs inside ``match_pair``, its time is moved here) and the solver on
    the best ``pose_k`` with the pipeline's threshold and polish (``pose_refine``), run ``pose_trials``
    times: ``Coffee.pose_from_matches``, as ``relative_pose``. ``retry_matches``: the pipeline's second
    look (None: as it ships); the note says on how many pairs it ran.
    """
    from coffee.model import CoffeeModel
    from coffee.pipeline import Coffee

    if checkpoint:
        coffee = Coffee.from_pretrained(checkpoint, map_location=device, pose_trials=pose_trials)
        note = f"weights: {checkpoint}"
    else:
        coffee = Coffee(CoffeeModel(), pose_trials=pose_trials)
        note = "random weights (timing of detector/descriptor does not depend on them; matcher: upper bound)"
    if max_keypoints is not None:
        coffee.detector.max_keypoints = max_keypoints
    if not adaptive:
        coffee.matcher.depth_confidence, coffee.matcher.width_confidence = -1.0, -1.0
    if retry_matches is not None:
        coffee.retry_matches = int(retry_matches)
    coffee = coffee.to(device).eval()
    model = coffee.model
    now = _timer(device)
    rec = StageTimes(
        f"COFFEE ({device.type})", note=note + "; resample: to the working scale", device=device.type
    )

    looks: list[bool] = []  # per recorded pair: did it take the second look

    def prep(x, shape):
        return as_tensor(x, torch.float32, device).reshape(shape)

    def one(sample: dict, record: bool) -> None:
        img0 = prep(sample["image0"], (1, 1, *sample["image0"].shape[-2:]))
        img1 = prep(sample["image1"], (1, 1, *sample["image1"].shape[-2:]))
        K0, K1 = prep(sample["K0"], (1, 3, 3)), prep(sample["K1"], (1, 3, 3))
        s0, s1 = prep(sample["sun0"], (1, 3)), prep(sample["sun1"], (1, 3))
        stages: dict[str, float] = {}
        with torch.inference_mode():
            f0 = model.extract(img0, K0, s0)
            f1 = model.extract(img1, K1, s1, timings=stages)
        # Coffee.match_pair, as relative_pose: the matcher and the rule (with the second look, when the pair
        # takes it: its detection counts here too), then the match refinement and its confidence (when the
        # model ships a refiner), which is counted in the pose stage with the solver on the best pose_k.
        match: dict[str, float] = {}
        t2 = now()
        f0, f1, pairs, scores, points1 = coffee.match_pair(f0, f1, match)
        t3 = now()
        top = slice(0, pose_k)
        K0, K1 = sample["K0"].numpy(), sample["K1"].numpy()
        coffee.pose_from_matches(f0, f1, pairs[top], scores[top], K0, K1, points1=points1[top])
        t4 = time.perf_counter()
        if record:
            refine = match.get("refine", 0.0)
            for stage, seconds in {**stages, "matcher": t3 - t2 - refine, "pose": t4 - t3 + refine}.items():
                rec.add(stage, seconds)
            rec.keypoints.append(int(f1.mask.sum()))
            rec.matches.append(len(pairs))
            looks.append("redetect" in match)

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
    from coffee.eval.baselines import OpenCVMethod, match_descriptors
    from coffee.geometry import estimate_relative_pose

    method = OpenCVMethod(kind, max_keypoints, ratio)
    det = method._det
    rec = StageTimes(method.name, note="OpenCV, CPU")

    def u8(x) -> np.ndarray:
        return np.clip(np.rint(np.asarray(x, np.float32).squeeze() * 255), 0, 255).astype(np.uint8)

    def one(sample: dict, record: bool) -> None:
        f0 = method.detect_and_describe(np.asarray(sample["image0"]).squeeze())
        img1 = u8(sample["image1"])
        t0 = time.perf_counter()
        kps = det.detect(img1, None)
        if kind == "akaze" and len(kps) > max_keypoints:
            kps = sorted(kps, key=lambda k: -k.response)[:max_keypoints]
        t1 = time.perf_counter()
        kps, desc = det.compute(img1, kps)
        t2 = time.perf_counter()
        if desc is None:
            desc = np.zeros((0, f0.descriptors.shape[1]), f0.descriptors.dtype)
        matches, scores = match_descriptors(f0.descriptors, desc, ratio, method.binary)
        t3 = time.perf_counter()
        k1 = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
        top = _top(matches, scores, pose_k)
        estimate_relative_pose(
            f0.keypoints[top[:, 0]],
            k1[top[:, 1]],
            sample["K0"].numpy(),
            sample["K1"].numpy(),
            trials=pose_trials,
        )
        t4 = time.perf_counter()
        if record:
            rec.add_pipeline(t0, t1, t2, t3, t4)
            rec.keypoints.append(len(kps))
            rec.matches.append(len(matches))

    return run_frames(rec, one, frames, torch.device("cpu"), repeats)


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
    stages = (*_PARTS, DETECT_DESCRIBE, "matcher", "pose")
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
        "--checkpoint", default=None, help="COFFEE weights, .pt or .ckpt (default: random weights)"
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

    from coffee.bench.learned import bench_method
    from coffee.eval.baselines import build_method

    # One thread count for torch and OpenCV: the comparison is per core, whatever the machine has.
    set_threads(args.threads)
    frames = load_frames(args.data, args.split, args.pairs, args.size)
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
    coffee = [
        lambda dev=dev: bench_coffee(
            frames,
            dev,
            args.checkpoint,
            args.coffee_max_keypoints,
            args.pose_k,
            adaptive=not args.no_adaptive,
            pose_trials=trials,
            retry_matches=args.retry_matches,
        )
        for dev in devices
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
