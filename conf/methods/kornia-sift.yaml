# @package methods.kornia-sift
# kornia's SIFT (no weights), matched like OpenCV's.
_target_: coffee.eval.baselines.KorniaSIFT
max_keypoints: ${max_keypoints}
ratio: ${ratio}
device: ${device}
