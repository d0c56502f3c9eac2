# @package methods.orb
# OpenCV ORB, brute-force 2-NN with a Lowe ratio.
_target_: coffee.eval.baselines.OpenCVMethod
kind: orb
max_keypoints: ${max_keypoints}
ratio: ${ratio}
