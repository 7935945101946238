# CPU default on the synthetic set (480x300, scale 0.25 when generated): one fold of the
# detector and the landmark net in under 15 minutes on 2 cores.
data:
  root: data/synthetic
  scale: 1.0
  n_folds: 6
synthetic:
  n: 1200
  seed: 0
  scale: 0.25
landmarks:
  margin: 0.1
model:
  width: 16
  stage1_planes: 32
  stage1_blocks: 1
  stage_modules: [1, 1, 1]
  stage_blocks: [2, 2, 2]
  head: quarter
heatmaps:
  input_size: 128
  margin: 1.25
  sigma: 1.5
  decoder: soft_argmax_window
  radius: 4
train:
  seed: 0
  fold: 1
  epochs: 30
  batch_size: 16
  lr: 0.002
  lr_step_epochs: [22, 28]
  checkpoint_every: 200
  workers: 2
  prefetch: 4
  log_every: 20
detector:
  model:
    width: 8
    stage1_planes: 16
    stage1_blocks: 1
    stage_modules: [1, 1, 1]
    stage_blocks: [1, 1, 1]
    head: quarter
  input_size: 128
  sigma: 2.0
  size_weight: 0.02
  radius: 6
  train:
    seed: 0
    fold: 1
    epochs: 12
    batch_size: 16
    lr: 0.002
    lr_step_epochs: [10]
    checkpoint_every: 200
    workers: 2
    prefetch: 4
    log_every: 20
    augment:
      rotation_prob: 0.3
