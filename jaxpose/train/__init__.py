"""Training: config, state, loader, loop, checkpoints, data parallelism, fold ensembles."""
