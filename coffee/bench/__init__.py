"""Benchmarks: ``python -m coffee.bench detector|descriptor|pipeline``."""


def set_threads(threads: int | None) -> None:
    """One thread count for torch and OpenCV, so that a comparison is per core (None or 0: as they are)."""
    if threads:
        import cv2
        import torch

        torch.set_num_threads(int(threads))
        cv2.setNumThreads(int(threads))


def add_pose_refine_argument(parser) -> None:
    """``--pose-refine`` of the benches that put COFFEE beside SIFT: SIFT's solver as COFFEE's ships."""
    parser.add_argument(
        "--pose-refine",
        action="store_true",
        help="polish SIFT's poses on their inliers too, as COFFEE polishes its own (estimate_relative_pose's "
        "refine; Coffee.pose_refine)",
    )


def pose_refine_note(coffee: bool, sift: bool) -> str:
    """The benches' header note on which methods' poses are polished on their inliers."""
    polished = [name for name, on in (("COFFEE's", coffee), ("SIFT's", sift)) if on]
    return f"; {' and '.join(polished)} poses polished on their inliers" if polished else ""
