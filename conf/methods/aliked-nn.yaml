# @package methods.aliked-nn
# ALIKED with mutual nearest neighbours and a Lowe ratio.
_target_: coffee.eval.learned.LearnedMethod
extractor: aliked
matcher: mnn
weights: ${weights.aliked}
max_keypoints: ${max_keypoints}
ratio: ${ratio}
device: ${device}
