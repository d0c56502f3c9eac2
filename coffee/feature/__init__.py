"""Features: the sun-aware shadow keypoint detector and the sparse descriptor."""

from coffee.feature.descriptor import SparseBottleneck, SparseResNetDescriptor, keypoints_to_sparse

__all__ = ["SparseBottleneck", "SparseResNetDescriptor", "keypoints_to_sparse"]
