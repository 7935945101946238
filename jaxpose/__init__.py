"""jaxpose: differentiable satellite pose estimation in JAX (Chen et al., ICCVW 2019)."""
