"""The ``coffee`` command: one entry point for the package's command lines.

``coffee SUBCOMMAND ARGS...`` runs the module's own command line, exactly as ``python -m MODULE ARGS...``
does (Hydra overrides included): ``coffee train +experiment=quickstart`` is
``python -m coffee.train +experiment=quickstart``. ``coffee --help`` lists the subcommands.
"""

from __future__ import annotations

import runpy
import sys
from collections.abc import Sequence

__all__ = ["COMMANDS", "main"]

# subcommand -> (module run as __main__, what it does)
COMMANDS: dict[str, tuple[str, str]] = {
    "pose": ("coffee.pose", "relative pose between your own frames (pairs or a sequence)"),
    "train": ("coffee.train", "train a model (Hydra: +experiment=quickstart|smoke|paper|reference|...)"),
    "evaluate": ("coffee.evaluate", "the paper's tables: COFFEE beside the baselines on a split (Hydra)"),
    "generate": ("coffee.data.generate", "render a dataset split of procedural asteroids (Hydra)"),
    "bench": ("coffee.bench", "benchmarks: COFFEE against OpenCV SIFT and others in one run"),
    "calibrate": (
        "coffee.eval.calibrate",
        "choose the match rule and thresholds on validation sets",
    ),
    "export": (
        "coffee.export",
        "ONNX graphs of a model (export onnx OUT_DIR); a Lightning checkpoint to a weights file",
    ),
    "train-refiner": ("coffee.lit.refiner", "train the match refiner on a model's own matches"),
    "install-baselines": ("coffee.eval.install_baselines", "install the learned baselines' weight wheels"),
    "mission-example": ("coffee.mission.example", "a small FITS + SPICE archive to try --spice on"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items())
    return (
        "usage: coffee SUBCOMMAND [ARGS...]   (the same as python -m MODULE [ARGS...])\n\n"
        f"subcommands:\n{rows}\n\n`coffee SUBCOMMAND --help` for a subcommand's own options."
    )


def main(argv: Sequence[str] | None = None) -> None:
    """Run ``coffee SUBCOMMAND ARGS...`` (``argv`` defaults to ``sys.argv[1:]``)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"coffee: unknown subcommand {name!r}\n\n{_usage()}", file=sys.stderr)
        raise SystemExit(2)
    module = COMMANDS[name][0]
    sys.argv = [f"coffee {name}", *rest]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
