# @package methods.dedode
# DeDoDe with mutual nearest neighbours: no package ships its weights, so it needs weights.dedode=FILE.
_target_: coffee.eval.learned.LearnedMethod
extractor: dedode
matcher: mnn
weights: ${weights.dedode}
max_keypoints: ${max_keypoints}
ratio: ${ratio}
device: ${device}
