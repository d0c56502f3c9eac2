# CoffeeModule: the paper's architecture (shadow detector, 17-layer sparse ResNet 256-d, LightGlue 256-d x 9
# layers x 4 heads) and its training recipe (Adam at 1e-5, x0.95 per epoch). The other model options start
# from this file and change the architecture only: paper (4096 keypoints), reference, tiny.
#
# The layers are `_partial_: true` targets: CoffeeModule receives functools.partial objects and stores their
# keyword arguments (coffee.lit.targets), so a checkpoint rebuilds the model without Hydra. The optimiser and
# scheduler are partials too, called with the parameters / the optimiser in configure_optimizers.
_target_: coffee.lit.CoffeeModule
_convert_: all          # layers get plain dicts and lists, never a DictConfig
detector:
  _target_: coffee.feature.ShadowKeypointDetector
  _partial_: true
  max_keypoints: 2048   # the authors keep 4096 at 1024 px
  nms_radius: 1         # px: keypoints >= 2 px apart, so that most 1 px correspondences are unique
descriptor:
  _target_: coffee.feature.SparseResNetDescriptor
  _partial_: true
  descriptor_dim: 256   # the paper's net otherwise (SparseResNetDescriptor's defaults)
matcher:
  _target_: coffee.matching.CoffeeGlue
  _partial_: true
  input_dim: ${..descriptor.descriptor_dim}   # what the descriptor outputs
  descriptor_dim: 256   # the transformer's width
  n_layers: 9
  num_heads: 4
loss: paper             # paper: -sum(S * G) with uniform noise on G | lightglue: NLL + deep supervision
loss_kwargs: {}
pose_loss_weight: 0.0   # > 0 adds the pose-aware loss through kornia's five-point solver
pose_loss_kwargs: {}
teacher: null           # weights (a file or reference / fast) whose matcher teaches this one
distill_weight: 0.0     # > 0 (with a teacher) adds the distillation loss towards the teacher's assignments
optimizer:              # the paper: Adam; the authors' code: AdamW at 1e-4
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-5
  weight_decay: 0.0     # explicit: AdamW's own default is 0.01
scheduler:              # null keeps the learning rate constant
  _target_: torch.optim.lr_scheduler.ExponentialLR
  _partial_: true
  gamma: 0.95
scheduler_interval: epoch  # or step: how often the scheduler steps
gt_threshold: 1.0       # px: reprojection distance under which two keypoints correspond
min_gt_matches: 65      # the authors skip pairs with 64 ground-truth matches or fewer (1024 px)
augment: true           # one random scale/shift/rotation of the matcher's keypoints, shared by both frames
augment_scale: [0.8, 1.25]
augment_shift: 0.1
augment_rotation: 3.141592653589793
eval_top_k: 100         # validation precision at K (the paper's table: K = 100, 200, 500)
train_detector: false   # the paper trains descriptor + matcher; true: the detector's settings too
train_descriptor: true  # false: the descriptor frozen (batch norm statistics too), only the matcher learns
cache_detections: true  # frozen detector: keep each pair's keypoints and ground truth after its first epoch
train_at_working_scale: false  # train on frames resampled to working_scale, as inference runs (needs a fixed one)
train_max_keypoints: null  # keypoint budget of training steps only (e.g. 128: ~3x the steps); null: the detector's
