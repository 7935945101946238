"""The paper's eq. (2), visibility-weighted mean squared heatmap error; a spatial-softmax
KL loss as an alternative; and an optional integral-regression term on decoded coordinates."""

from __future__ import annotations

import jax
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


def _spatial_log_softmax(logits: Float[Array, "b h w k"]) -> Float[Array, "b h w k"]:
    b, h, w, k = logits.shape
    return jax.nn.log_softmax(logits.reshape(b, h * w, k), axis=1).reshape(b, h, w, k)


def softmax_kl(
    logits: Float[Array, "b h w k"], target: Float[Array, "b h w k"], weight: Float[Array, "b k"]
) -> Float[Array, ""]:
    """KL(target || softmax of the map over its pixels) per landmark, the target normalised to
    a distribution; the weighted mean over the landmarks with weight (0 if none).

    Each map gets a loss of order one however small its foreground, where the per-pixel MSE
    is dominated by the background (quick config, 10 epochs: 11.7 px median against 13.2).
    """
    t = target / jnp.maximum(jnp.sum(target, axis=(1, 2), keepdims=True), 1e-30)
    # t log t -> 0 as t -> 0; the where keeps 0 * log 0 out of the value and the gradient.
    t_log_t = jnp.where(t > 0, t * jnp.log(jnp.where(t > 0, t, 1.0)), 0.0)
    kl = jnp.sum(t_log_t - t * _spatial_log_softmax(logits), axis=(1, 2))
    return jnp.sum(weight * kl) / jnp.maximum(jnp.sum(weight), 1.0)


def softmax_maps(logits: Float[Array, "b h w k"], sigma: float) -> Float[Array, "b h w k"]:
    """The heatmaps of a net trained with ``softmax_kl``: each map's spatial softmax times
    2 pi sigma^2, so a map matching its target peaks near 1 like the MSE targets (decoders
    and confidences then read both kinds alike)."""
    return jnp.exp(_spatial_log_softmax(logits)) * (2 * jnp.pi * sigma**2)


HEATMAP_LOSSES = ("mse", "softmax_kl")


def _check_loss(loss: str) -> None:
    if loss not in HEATMAP_LOSSES:
        raise ValueError(f"unknown heatmap loss {loss!r}; valid: {list(HEATMAP_LOSSES)}")


def heatmap_loss(
    loss: str, out: Float[Array, "b h w k"], target: Float[Array, "b h w k"], weight: Float[Array, "b k"]
) -> Float[Array, ""]:
    """The heatmap loss called ``loss`` of the net's raw output against Gaussian targets."""
    _check_loss(loss)
    return softmax_kl(out, target, weight) if loss == "softmax_kl" else heatmap_mse(out, target, weight)


def output_maps(out: Float[Array, "b h w k"], loss: str, sigma: float) -> Float[Array, "b h w k"]:
    """The heatmaps that a net trained with ``loss`` predicts from its raw output ``out``."""
    _check_loss(loss)
    return softmax_maps(out, sigma) if loss == "softmax_kl" else out
