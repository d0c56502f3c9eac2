# @package _global_
# The recipe of the shipped model, coffee/weights/coffee-reference.pt: seven stages on 2 CPU cores, each
# started from the weights of the one before (ckpt=..., a fresh optimiser) and ended at the checkpoint
# named, converted with python -m coffee.lit.export. The matcher of stage 2 on is the LightGlue ALIKED's
# authors trained on real image pairs (Apache-2.0; python -m coffee.eval.install_baselines installs it).
#
# 1. The first reference, from scratch: one process of 4 pairs at every keypoint, 1280 pairs, AdamW at
#    1e-3 decayed x0.95 an epoch; its best epoch (20), its matcher replaced by ALIKED's LightGlue:
#      python -m coffee.train +experiment=reference trainer=cpu data.batch_size=4 data.num_pairs.train=1280 \
#          model.train_max_keypoints=null model.scheduler.gamma=0.95
#      python -m coffee.lit.export BEST.ckpt stage1.pt --working-scale reference --matcher-from aliked
# 2. LightGlue's loss, AdamW at 1e-4 decayed x0.95 an epoch, two processes of 2 pairs, validating twice an
#    epoch; step 799, its working scale made 2x finer:
#      python -m coffee.train +experiment=reference ckpt=stage1.pt ckpt_weights_only=true \
#          data.batch_size=2 data.num_pairs.train=1280 model.train_max_keypoints=null \
#          model.scheduler.gamma=0.95 model.loss=lightglue model.optimizer.lr=1e-4 \
#          trainer.val_check_interval=0.5 trainer.max_time=00:01:40:00
#      python -m coffee.lit.export STEP799.ckpt stage2.pt --working-scale-factor 2
# 3. Twice the pairs, a cosine per step from 1e-4 to 2e-6 over 1600 steps, validating every 160; step 1440:
#      the command of 2 with ckpt=stage2.pt +schedule=cosine_steps data.num_pairs.train=2560 \
#          model.scheduler.T_max=1600 trainer.max_steps=1600 trainer.val_check_interval=0.25 \
#          trainer.max_time=00:01:55:00 callbacks.lr_monitor.logging_interval=step \
#          'callbacks.model_checkpoint.filename=step{step:05d}-p100{val/precision@100:.4f}'
#      python -m coffee.lit.export STEP1440.ckpt stage3.pt
# 4. On the frames resampled to the working scale, as inference resamples them; step 960:
#      the command of 3 with ckpt=stage3.pt model.train_at_working_scale=true model.scheduler.T_max=1100 \
#          trainer.max_steps=1100 trainer.max_time=00:01:45:00
#      python -m coffee.lit.export STEP960.ckpt stage4.pt
# 5. Keypoints 2 px apart in the 2x working frame (1 px of the renders, the ground truth's threshold), a
#    linear warm-up over 80 steps to 5e-5 then a cosine over 960, the start validated first; step 960:
#      python -m coffee.lit.export stage4.pt start5.pt --nms-radius 2
#      the command of 4 with ckpt=start5.pt, +schedule=warmup_cosine_steps in place of cosine_steps, \
#          validate_first=true model.optimizer.lr=5e-5 model.scheduler.warmup_steps=80 \
#          model.scheduler.T_max=960 trainer.max_steps=960 trainer.max_time=00:01:50:00
#      python -m coffee.lit.export STEP960.ckpt stage5.pt
# 6. Again at 3e-5 over 1600 steps; step 960, shipped with the match rule calibrate match-rule ranked first:
#      the command of 5 with ckpt=stage5.pt model.optimizer.lr=3e-5 model.scheduler.T_max=1600 \
#          trainer.max_steps=1600
#      python -m coffee.lit.export STEP960.ckpt stage6.pt --match-rule 0.1 400 16
# 7. This file: the reference's 3840 pairs with 384 pairs turned 20-40 degrees read twice beside them (a
#    sixth of the pairs), one process of 2 pairs, a warm-up to 3e-5 then a cosine over 1600 steps, every
#    validation's checkpoint kept; step 1279 is the shipped model:
#      python -m coffee.data.generate root=data/turns split=train num_pairs=384 seed=31 workers=2 \
#          'options.rotation_deg=[20,40]'
#      python -m coffee.train +experiment=shipped ckpt=stage6.pt     (ckpt=reference: from the shipped model)
#      python -m coffee.lit.export RUN/checkpoints/step01280-*.ckpt coffee-reference.pt
defaults:
  - /experiment/reference
  - /schedule/warmup_cosine_steps
  - override /trainer: cpu
  - _self_

ckpt: null                     # required: the sixth stage's weights (an error otherwise)
ckpt_weights_only: true        # their architecture (256-d, 9 layers, 4 heads), match rule and working scale
validate_first: true           # the start's validation at step 0

data:
  batch_size: 2
  num_pairs:
    train: 3840
    val: 32
  extra_train: [data/turns, data/turns]

model:
  loss: lightglue              # what the pretrained matcher and its confidence heads were trained with
  train_at_working_scale: true
  train_max_keypoints: null    # every keypoint
  optimizer:
    lr: 3.0e-5
  scheduler:
    warmup_steps: 80
    T_max: 1600                # = trainer.max_steps

callbacks:
  lr_monitor:
    logging_interval: step
  model_checkpoint:
    filename: "step{step:05d}-p100{val/precision@100:.4f}"
    save_top_k: -1             # every validation's checkpoint: the choice is made on poses, not P@100

trainer:
  val_check_interval: 320      # training steps between validations
  max_steps: 1600
  max_time: "00:01:25:00"
