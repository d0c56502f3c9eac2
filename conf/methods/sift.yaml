# @package methods.sift
# OpenCV SIFT, brute-force 2-NN with a Lowe ratio.
_target_: coffee.eval.baselines.OpenCVMethod
kind: sift
max_keypoints: ${max_keypoints}
ratio: ${ratio}
