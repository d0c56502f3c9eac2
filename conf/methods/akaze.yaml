# @package methods.akaze
# OpenCV AKAZE, brute-force 2-NN with a Lowe ratio.
_target_: coffee.eval.baselines.OpenCVMethod
kind: akaze
max_keypoints: ${max_keypoints}
ratio: ${ratio}
