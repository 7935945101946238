# The paper's settings on real SPEED, for a GPU node (Chen et al. 2019 and their code):
# HRNet-W32 from scratch, 768x768 crops and heatmaps, sigma 2, Adam 1e-3 x0.1 at epochs
# 120 and 170 of 180, six folds (run train.fold = 1..6).
data:
  root: data/speed
  scale: 1.0
  n_folds: 6
  skip_bad: true
landmarks:
  margin: 0.1
model:
  width: 32
  stage1_planes: 64
  stage1_blocks: 4
  stage_modules: [1, 4, 3]
  stage_blocks: [4, 4, 4]
  head: full
  head_channels: 32
  dtype: float32
heatmaps:
  input_size: 768
  margin: 1.25
  sigma: 2.0
  decoder: argmax_quarter
train:
  seed: 0
  fold: 1
  epochs: 180
  batch_size: 32
  lr: 0.001
  lr_step_epochs: [120, 170]
  lr_factor: 0.1
  checkpoint_every: 1000
  keep_checkpoints: 2
  workers: 16
  prefetch: 8
  log_every: 50
  augment:
    scale_sigma: 0.25
    scale_max: 0.25
    rotation_sigma_deg: 30.0
    rotation_max_deg: 60.0
    rotation_prob: 0.6
    box_shift_sigma: 0.05
    brightness: 0.2
    contrast: 0.2
detector:
  model:
    width: 18
    stage1_planes: 64
    stage1_blocks: 4
    stage_modules: [1, 4, 3]
    stage_blocks: [4, 4, 4]
    head: quarter
  input_size: 512
  sigma: 2.0
  size_weight: 0.02
  radius: 6
  train:
    epochs: 60
    batch_size: 32
    lr: 0.001
    lr_step_epochs: [40, 55]
    workers: 16
    prefetch: 8
