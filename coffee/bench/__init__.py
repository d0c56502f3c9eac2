"""Benchmarks: ``python -m coffee.bench detector|descriptor|pipeline``."""


def set_threads(threads: int | None) -> None:
    """One thread count for torch and OpenCV, so that a comparison is per core (None or 0: as they are)."""
    if threads:
        import cv2
        import torch

        torch.set_num_threads(int(threads))
        cv2.setNumThreads(int(threads))


def add_pose_refine_argument(parser) -> None:
    """``--pose-refine`` of the benches that put COFFEE beside SIFT: both methods' solvers alike."""
    parser.add_argument(
        "--pose-refine",
        action="store_true",
        help="polish every pose, COFFEE's and SIFT's, on its inliers (estimate_relative_pose's refine)",
    )
