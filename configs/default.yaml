# Every default of jaxpose.config.Config, written out (the paper's settings; the
# synthetic set as data). configs/quick.yaml is the CPU default of the experiments.
data:
  root: data/synthetic
  scale: 1.0
  n_folds: 6
  skip_bad: false
  cache_mb: 4096.0  # decoded images kept in memory (MiB per process; 0: none)
synthetic:
  n: 1200
  seed: 0
  scale: 0.25
landmarks:
  annotations: landmarks_2d.json
  margin: 0.1
  min_views: 2
  min_ray_angle_deg: 1.0
  max_steps: 200
model:
  width: 32
  stem_channels: 64
  stage1_planes: 64
  stage1_blocks: 4
  stage_modules:
  - 1
  - 4
  - 3
  stage_blocks:
  - 4
  - 4
  - 4
  lowest_branch_blocks: 0
  head: full
  head_channels: 32
  upsample: 0
  init: official
  dtype: float32
  conv_path: xla
  up2_path: auto
  block_outputs: auto
heatmaps:
  input_size: 768
  margin: 1.25
  sigma: 2.0
  loss: mse
  decoder: argmax_quarter
  beta: 1.0
  radius: 6
  dark_blur_sigma: 2.0
  coord_weight: 0.0
  landmark_weights: []  # per landmark, in the landmarks file's order; empty: all 1
  recrop: 0
  first_margin: null
  recrop_margin: null
  chain_rotation_deg: []
  candidates: 1
  candidate_min_ratio: 0.1
  test_rotations: 1
  view_voters: false
detector:
  model:
    width: 18
    stem_channels: 64
    stage1_planes: 64
    stage1_blocks: 4
    stage_modules:
    - 1
    - 4
    - 3
    stage_blocks:
    - 4
    - 4
    - 4
    lowest_branch_blocks: 0
    head: quarter
    head_channels: 32
    upsample: 0
    init: official
    dtype: float32
    conv_path: xla
    up2_path: auto
    block_outputs: auto
  train:
    seed: 0
    fold: 1
    epochs: 60
    batch_size: 16
    lr: 0.001
    lr_step_epochs:
    - 120
    - 170
    lr_factor: 0.1
    lr_schedule: step
    warmup_epochs: 0.0
    augment:
      scale_sigma: 0.25
      scale_max: 0.25
      rotation_sigma_deg: 30.0
      rotation_max_deg: 60.0
      rotation_prob: 0.6
      box_shift_sigma: 0.05
      brightness: 0.2
      contrast: 0.2
    sampling:  # uniform: each training image once an epoch (train.sampling in the README)
      side_view_weight: 1.0
      side_view_cos: 0.3
      view_axis: [0.0, 0.0, 1.0]
      small_box_weight: 1.0
      small_box_px: 96.0
    checkpoint_every: 1000
    keep_checkpoints: 2
    workers: 4
    prefetch: 4
    log_every: 20
    bn_stats_images: 0
    # detectors trained with seeds seed, seed + 1, ...; their maps averaged at prediction
    ensemble: 1
    # predict with a moving average of the weights, this decay per step; 0: the last step's
    ema_decay: 0.0
  input_size: 512
  input_height: null
  loss: mse
  sigma: 2.0
  size_weight: 0.02
  radius: 6
  test_flips: 1
  box_candidates: 1
  box_nms_radius: 6.0
  box_switch_ratio: 2.0
  box_confidence_power: 0.0
  box_check_passes: 1
  test_windows: []
train:
  seed: 0
  fold: 1
  epochs: 180
  batch_size: 32
  lr: 0.001
  lr_step_epochs:
  - 120
  - 170
  lr_factor: 0.1
  lr_schedule: step
  warmup_epochs: 0.0
  augment:
    scale_sigma: 0.25
    scale_max: 0.25
    rotation_sigma_deg: 30.0
    rotation_max_deg: 60.0
    rotation_prob: 0.6
    box_shift_sigma: 0.05
    brightness: 0.2
    contrast: 0.2
  sampling:  # uniform: each training image once an epoch (train.sampling in the README)
    side_view_weight: 1.0
    side_view_cos: 0.3
    view_axis: [0.0, 0.0, 1.0]
    small_box_weight: 1.0
    small_box_px: 96.0
  checkpoint_every: 1000
  keep_checkpoints: 2
  workers: 4
  prefetch: 4
  log_every: 20
  bn_stats_images: 0
  # nets trained with seeds seed, seed + 1, ...; their heatmaps averaged at prediction
  ensemble: 1
  # predict with a moving average of the weights and BN statistics, this decay per step
  # (~1 / (1 - decay) steps averaged); 0: the last step's (the paper's)
  ema_decay: 0.0
pose:
  conf_threshold: 0.23
  ransac_reproj_px: 3.0
  ransac_iterations: 1000
  ransac_confidence: 0.999
  ransac_seed: 0
  ransac_depth_range_m: [0.5, 500.0]
  ransac_depth_slack: 1.5
  refine_from_inliers: false
  delta0: 5.0
  eps0: 50.0
  delta_min: 1.0
  eps_min: 4.0
  lambda_delta: 0.7
  lambda_eps: 0.7
  t_max: 10
  confidence_gate: false
  gate_confidence: 0.8
  mask_softness_px: 0.0
  huber_scale: delta
  confidence_weighting: false
  max_lm_steps: 3
  polish_steps: 4
  rtol: 1.0e-08
  atol: 1.0e-08
  dtype: float64
  adjoint: implicit
  valid_min_points: 6
  valid_min_spread_px: 1.0
  valid_min_depth_m: 0.5
  valid_max_depth_m: 500.0
  valid_max_condition: 100000000.0
  valid_max_rms_px: 10.0
  box_fallback_iou: 0.0
  vote_tol_rad: 0.3
