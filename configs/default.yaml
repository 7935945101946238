# The defaults of jaxpose.config.Config, written out: the synthetic SPEED-format set.
data:
  root: data/synthetic
  scale: 1.0
  n_folds: 6
  skip_bad: false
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
pose:  # RANSAC PnP initialisation and SA-LMPE (paper §3.4, the authors' settings)
  conf_threshold: 0.23
  ransac_reproj_px: 3.0
  ransac_iterations: 1000
  ransac_confidence: 0.999
  delta0: 5.0
  eps0: 50.0
  delta_min: 1.0
  eps_min: 4.0
  lambda_delta: 0.7
  lambda_eps: 0.7
  t_max: 10
  confidence_gate: false
  gate_confidence: 0.8
  huber_scale: delta
  confidence_weighting: false
  max_lm_steps: 5
  rtol: 1.0e-08
  atol: 1.0e-08
  dtype: float64
  adjoint: implicit
