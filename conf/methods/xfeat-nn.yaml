# @package methods.xfeat-nn
# XFeat with mutual nearest neighbours and a Lowe ratio.
_target_: coffee.eval.learned.LearnedMethod
extractor: xfeat
matcher: mnn
weights: ${weights.xfeat}
max_keypoints: ${max_keypoints}
ratio: ${ratio}
device: ${device}
