"""Whole sequences: keyframes, loop closures, a pose graph over the attitudes, and the body's spin state.

``Coffee.track_sequence(frames, K, suns)`` is the front door (:func:`track_sequence` with COFFEE's
:class:`CoffeeFrontend`); :mod:`coffee.sequence.graph` is the pose graph (gtsam), :mod:`coffee.sequence.spin`
the spin fits (a principal-axis spin; a torque-free tumble, beyond the paper).
"""

from coffee.sequence.graph import (
    Edge,
    GraphSolution,
    solve_pose_graph,
    solve_translations,
    spanning_tree_rotations,
)
from coffee.sequence.spin import (
    SpinFit,
    TumbleFit,
    angular_velocities,
    fit_spin,
    fit_torque_free,
    spin_rotations,
)
from coffee.sequence.tracker import (
    CoffeeFrontend,
    FeatureMethodFrontend,
    Frontend,
    PairPose,
    SequenceEstimate,
    SequenceOptions,
    check_sequence,
    track_sequence,
)

__all__ = [
    "CoffeeFrontend",
    "Edge",
    "FeatureMethodFrontend",
    "Frontend",
    "GraphSolution",
    "PairPose",
    "SequenceEstimate",
    "SequenceOptions",
    "SpinFit",
    "TumbleFit",
    "angular_velocities",
    "check_sequence",
    "fit_spin",
    "fit_torque_free",
    "solve_pose_graph",
    "solve_translations",
    "spanning_tree_rotations",
    "spin_rotations",
    "track_sequence",
]
