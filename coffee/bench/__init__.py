"""Benchmarks: ``python -m coffee.bench detector|descriptor|pipeline``."""


def set_threads(threads: int | None) -> None:
    """One thread count for torch and OpenCV, so that a comparison is per core (None or 0: as they are)."""
    if threads:
        import cv2
        import torch

        torch.set_num_threads(int(threads))
        cv2.setNumThreads(int(threads))
