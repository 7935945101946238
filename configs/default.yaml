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
