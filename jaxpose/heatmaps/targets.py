"""Gaussian heatmap targets and the map between heatmap and input-window pixels.

Heatmap pixel centres sit at integer coordinates, as input pixels do; a heatmap with
``stride`` input pixels per heatmap pixel covers the same area as the input, so an input
pixel u and heatmap coordinate x relate by ``u + 0.5 = stride * (x + 0.5)``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def input_to_heatmap(uv: Float[Array, "*b 2"], stride: float) -> Float[Array, "*b 2"]:
    return (uv + 0.5) / stride - 0.5


def heatmap_to_input(xy: Float[Array, "*b 2"], stride: float) -> Float[Array, "*b 2"]:
    return (xy + 0.5) * stride - 0.5


def gaussian_heatmaps(
    centres: Float[Array, "b k 2"], height: int, width: int, sigma: float
) -> Float[Array, "b height width k"]:
    """Unnormalised Gaussians (peak 1 at the exact sub-pixel centre), one channel per point."""
    x = jnp.arange(width, dtype=centres.dtype)
    y = jnp.arange(height, dtype=centres.dtype)
    # Separable: exp(-(dx^2 + dy^2) / 2s^2) = gx * gy.
    gx = jnp.exp(-((x[None, None, :] - centres[..., 0:1]) ** 2) / (2 * sigma**2))  # b k w
    gy = jnp.exp(-((y[None, None, :] - centres[..., 1:2]) ** 2) / (2 * sigma**2))  # b k h
    return jnp.einsum("bkh,bkw->bhwk", gy, gx)
