"""The evaluation's timing: stage clocks that wait for the GPU, peak memory, per-frame stage records.

Stages are timed with :func:`coffee.timing.stage` (seconds added to a dict; ``cuda=True`` on a GPU, whose
kernels run asynchronously). :class:`StageTimes` keeps every frame's stages of one method,
:func:`run_frames` and :func:`run_rounds` run the methods over the frames.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import statistics
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = [
    "DETECT_DESCRIBE",
    "PARTS",
    "PeakMemory",
    "StageTimes",
    "median_seconds",
    "run_frames",
    "run_rounds",
    "set_threads",
]

# One stage for methods whose network detects and describes in one pass (the learned baselines); for the
# others it is the sum of their resample, detector and descriptor stages.
DETECT_DESCRIBE = "detect+describe"
PARTS = ("resample", "detector", "descriptor")


def set_threads(threads: int | None) -> None:
    """One thread count for torch and OpenCV, so that a comparison is per core (None or 0: as they are)."""
    if threads:
        import cv2

        torch.set_num_threads(int(threads))
        cv2.setNumThreads(int(threads))


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``repeats`` calls of ``fn`` after one warm-up call."""
    fn()
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t)
    return statistics.median(runs)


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

    def add(self, name: str, seconds: float) -> None:
        self.stages.setdefault(name, []).append(seconds)

    def add_frame(self, timings: Mapping[str, float], keypoints: int, matches: int) -> None:
        """One frame: its stages' seconds (a :func:`coffee.timing.stage` dict) and its counts."""
        for name, seconds in timings.items():
            self.add(name, seconds)
        self.keypoints.append(int(keypoints))
        self.matches.append(int(matches))

    def ms(self, name: str) -> float:
        """Median of a stage in ms (``detect+describe``: the sum of the parts where it is not one stage)."""
        if name == DETECT_DESCRIBE and name not in self.stages and any(s in self.stages for s in PARTS):
            return sum(self.ms(s) for s in PARTS if s in self.stages)
        v = self.stages.get(name, [])
        return 1e3 * float(np.median(v)) if v else float("nan")

    def extend(self, other: StageTimes) -> None:
        """Add another run's frames of the same method (one more round)."""
        for name, seconds in other.stages.items():
            self.stages.setdefault(name, []).extend(seconds)
        self.keypoints += other.keypoints
        self.matches += other.matches
        self.peak_mib = float(np.nanmax([self.peak_mib, other.peak_mib]))

    @property
    def frame_ms(self) -> float:
        """One tracking step: every stage once (median of each)."""
        return float(sum(self.ms(s) for s in self.stages))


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
