"""Features: the sun-aware shadow keypoint detector and the sparse descriptor."""

from coffee.feature.descriptor import SparseBottleneck, SparseResNetDescriptor, keypoints_to_sparse
from coffee.feature.shadow import ShadowKeypointDetector, ShadowKeypoints, detect_shadow_keypoints

__all__ = [
    "ShadowKeypointDetector",
    "ShadowKeypoints",
    "SparseBottleneck",
    "SparseResNetDescriptor",
    "detect_shadow_keypoints",
    "keypoints_to_sparse",
]
