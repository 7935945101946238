# A smoke run of every command in a few minutes on a CPU (the README's "Try every command"):
# 60 synthetic images at 192x120, one-epoch nets of width 8 on 64x64 inputs. The numbers it
# gives mean nothing; it shows that the pipeline runs and what it writes.
data:
  root: data/tiny
  n_folds: 6
synthetic:
  n: 60
  seed: 0
  scale: 0.1
model: &net
  width: 8
  stem_channels: 16
  stage1_planes: 8
  stage1_blocks: 1
  stage_modules: [1, 1]
  stage_blocks: [1, 1]
  head: quarter
heatmaps:
  input_size: 64
train: &train
  epochs: 1
  batch_size: 4
  lr_step_epochs: []
  checkpoint_every: 100
detector:
  input_size: 64
  model: *net  # the same tiny net
  train: *train
