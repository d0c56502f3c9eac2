# CoffeeModule at the paper's sizes: shadow detector, 17-layer sparse ResNet (256-d), LightGlue 9x4x256.
_target_: coffee.lit.CoffeeModule
_convert_: all          # layers get plain dicts and lists, never a DictConfig
detector:
  max_keypoints: 2048   # the authors keep 4096 at 1024 px
  nms_radius: 1         # px: keypoints >= 2 px apart, so that most 1 px correspondences are unique
descriptor: {}          # SparseResNetDescriptor defaults: the paper's net, 256-d out
matcher:
  descriptor_dim: 256   # must equal the descriptor's output size
  n_layers: 9
  num_heads: 4
loss: paper             # paper: -sum(S * G) with uniform noise on G | lightglue: NLL + deep supervision
loss_kwargs: {}
pose_loss_weight: 0.0   # > 0 adds the pose-aware loss through kornia's five-point solver
pose_loss_kwargs: {}
optimizer: adam         # the paper: Adam; the authors' code: AdamW at 1e-4
lr: 1.0e-5
weight_decay: 0.0
lr_gamma: 0.95          # exponential decay per epoch
gt_threshold: 1.0       # px: reprojection distance under which two keypoints correspond
min_gt_matches: 65      # the authors skip pairs with 64 ground-truth matches or fewer (1024 px)
augment: true           # one random scale/shift/rotation of the matcher's keypoints, shared by both frames
augment_scale: [0.8, 1.25]
augment_shift: 0.1
augment_rotation: 3.141592653589793
eval_top_k: 100         # validation precision at K (the paper's table: K = 100, 200, 500)
train_detector: false   # the paper trains descriptor + matcher; finetune_pose also the detector
cache_detections: true  # frozen detector: keep each pair's keypoints and ground truth after its first epoch
