"""The paper's eq. (2), visibility-weighted mean squared heatmap error, and an optional
integral-regression term on decoded coordinates."""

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


def coordinate_l1(
    pred: Float[Array, "b k 2"], target: Float[Array, "b k 2"], weight: Float[Array, "b k"]
) -> Float[Array, ""]:
    """Weighted mean L1 distance |dx| + |dy| over the landmarks with weight (0 if none).

    Through a soft-argmax this pulls each map's mass toward its landmark directly, which
    the per-pixel MSE only does once a blob has formed near it (Sun et al. 2018, integral
    regression).
    """
    per_landmark = jnp.sum(jnp.abs(pred - target), axis=-1)
    return jnp.sum(weight * per_landmark) / jnp.maximum(jnp.sum(weight), 1.0)
