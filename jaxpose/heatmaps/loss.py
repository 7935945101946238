"""The paper's eq. (2): visibility-weighted mean squared heatmap error."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def heatmap_mse(
    pred: Float[Array, "b h w k"], target: Float[Array, "b h w k"], weight: Float[Array, "b k"]
) -> Float[Array, ""]:
    """l = (1/N) sum_i v_i * mean_pixels (h(z_i) - h(z_i*))^2 per image, averaged over the batch.

    The per-pixel mean (as the official HRNet loss, without its factor 0.5) keeps the loss
    scale independent of the heatmap size; dividing by all N landmarks, visible or not,
    follows eq. (2).
    """
    per_landmark = jnp.mean((pred - target) ** 2, axis=(1, 2))  # b k
    return jnp.mean(jnp.mean(weight * per_landmark, axis=-1))
