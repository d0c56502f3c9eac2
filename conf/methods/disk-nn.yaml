# @package methods.disk-nn
# DISK with mutual nearest neighbours and a Lowe ratio (the paper's DISK row).
_target_: coffee.eval.learned.LearnedMethod
extractor: disk
matcher: mnn
weights: ${weights.disk}
max_keypoints: ${max_keypoints}
ratio: ${ratio}
device: ${device}
