"""Heatmap decoders: heatmap-pixel coordinates and a confidence (the peak value) per channel,
then mapped back through the crop's affine to full-image pixels.

- ``soft_argmax``: the expected position under weights relu(h)^beta (= softmax(beta log h));
  differentiable. A Gaussian stays a Gaussian under the power, so a clean map is decoded
  without bias, and zero background carries no weight (softmax(beta h) would give every
  background pixel weight 1 and pull the estimate toward the map centre). Global over the
  whole map, or windowed (``radius``) around the argmax, so that background noise of a
  predicted map cannot bias it either.
- ``argmax_quarter``: the official HRNet decoding: argmax, shifted a quarter pixel toward
  the larger neighbour on each axis.
- ``dark``: DARK (Zhang et al. 2020): Gaussian-smooth the map, then a Newton step of the
  log-heatmap at the argmax (gradient and Hessian from central differences).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxpose.data.crops import apply_affine, invert_affine
from jaxpose.heatmaps.targets import heatmap_to_input

# log() of a heatmap needs positive values; predictions can dip to or below 0.
DARK_FLOOR = 1e-10


def _channels_first(h: Float[Array, "b h w k"]) -> Float[Array, "b k h w"]:
    return jnp.moveaxis(h, -1, 1)


def _argmax_2d(h: Float[Array, "*b h w"]) -> tuple[Array, Array]:
    """Integer (x, y) of each map's maximum."""
    w = h.shape[-1]
    flat = jnp.argmax(h.reshape(h.shape[:-2] + (-1,)), axis=-1)
    return flat % w, flat // w


def _take(h: Float[Array, "*b h w"], x: Array, y: Array) -> Array:
    """h[..., y, x] with x, y clipped to the map."""
    x = jnp.clip(x, 0, h.shape[-1] - 1)
    y = jnp.clip(y, 0, h.shape[-2] - 1)
    flat = h.reshape(h.shape[:-2] + (-1,))
    return jnp.take_along_axis(flat, (y * h.shape[-1] + x)[..., None], axis=-1)[..., 0]


def soft_argmax(
    heatmaps: Float[Array, "b h w k"], beta: float = 1.0, radius: int | None = None
) -> Float[Array, "b k 2"]:
    """E[(x, y)] under relu(h)^beta (beta >= 1), over the map or the (2r+1)^2 window at the argmax."""
    h = _channels_first(heatmaps)
    # Powers, not softmax(beta * log h): log 0 = -inf would give NaN gradients.
    w = jnp.where(h > 0, h, 0.0) ** beta
    if radius is not None:
        w = _window(w, *_argmax_2d(h), radius)
    return _expected_xy(w)


def _window(w: Float[Array, "*b h w"], cx: Array, cy: Array, radius: int) -> Float[Array, "*b h w"]:
    """``w`` inside the (2r+1)^2 window at integer (cx, cy), 0 outside. The window's position
    is not differentiable; the weights inside it are."""
    cx, cy = jax.lax.stop_gradient((cx, cy))
    xs = jnp.arange(w.shape[-1])
    ys = jnp.arange(w.shape[-2])
    inside_x = jnp.abs(xs - cx[..., None]) <= radius  # *b w
    inside_y = jnp.abs(ys - cy[..., None]) <= radius  # *b h
    return w * (inside_y[..., :, None] & inside_x[..., None, :])


def _expected_xy(w: Float[Array, "*b h w"]) -> Float[Array, "*b 2"]:
    xs = jnp.arange(w.shape[-1], dtype=w.dtype)
    ys = jnp.arange(w.shape[-2], dtype=w.dtype)
    p = w / jnp.maximum(w.sum(axis=(-2, -1), keepdims=True), jnp.finfo(w.dtype).tiny)
    x = jnp.sum(p.sum(axis=-2) * xs, axis=-1)
    y = jnp.sum(p.sum(axis=-1) * ys, axis=-1)
    return jnp.stack([x, y], axis=-1)


def peak_candidates(
    heatmaps: Float[Array, "b h w k"], decoder: "Decoder", n: int, radius: int, min_ratio: float, beta: float = 1.0
) -> tuple[Float[Array, "b k n 2"], Float[Array, "b k n"]]:
    """Up to ``n`` positions per map: the decoder's point first, then the next-highest local
    maxima (each the highest point of its (2r+1)^2 window), at least ``min_ratio`` of the top
    peak, refined by the windowed soft-argmax; NaN (value 0) where a map has fewer.

    A landmark mistaken for a symmetric one often still shows its true position as a lesser
    peak, which RANSAC can pick up when one candidate per landmark enters each hypothesis."""
    h = _channels_first(heatmaps)
    H, W = h.shape[-2:]
    window = (1,) * (h.ndim - 2) + (2 * radius + 1, 2 * radius + 1)
    local_max = jax.lax.reduce_window(h, -jnp.inf, jax.lax.max, window, (1,) * h.ndim, "SAME")
    top = h.max(axis=(-2, -1))
    is_peak = (h >= local_max) & (h > 0)
    values, flat = jax.lax.top_k(jnp.where(is_peak, h, -jnp.inf).reshape(h.shape[:-2] + (H * W,)), n)
    # The top peak is the decoder's point; the others start at index 1.
    cx, cy = flat[..., 1:] % W, flat[..., 1:] // W
    w = jnp.where(h > 0, h, 0.0) ** beta
    others = _expected_xy(_window(w[..., None, :, :], cx, cy, radius))  # b k n-1 2
    keep = values[..., 1:] >= min_ratio * top[..., None]
    others = jnp.where(keep[..., None], others, jnp.nan)
    uv = jnp.concatenate([decoder(heatmaps)[..., None, :], others], axis=-2)
    conf = jnp.concatenate([top[..., None], jnp.where(keep, values[..., 1:], 0.0)], axis=-1)
    return uv.astype(h.dtype), conf


def argmax_quarter(heatmaps: Float[Array, "b h w k"]) -> Float[Array, "b k 2"]:
    h = _channels_first(heatmaps)
    x, y = _argmax_2d(h)
    dx = _take(h, x + 1, y) - _take(h, x - 1, y)
    dy = _take(h, x, y + 1) - _take(h, x, y - 1)
    return jnp.stack([x + 0.25 * jnp.sign(dx), y + 0.25 * jnp.sign(dy)], axis=-1).astype(h.dtype)


def _gaussian_blur(h: Float[Array, "n h w"], sigma: float) -> Float[Array, "n h w"]:
    """Separable Gaussian smoothing (radius 3 sigma, zero padding)."""
    r = max(1, int(round(3 * sigma)))
    t = jnp.arange(-r, r + 1, dtype=h.dtype)
    g = jnp.exp(-(t**2) / (2 * sigma**2))
    g = g / g.sum()
    blur = jax.vmap(lambda row: jnp.convolve(row, g, mode="same"))
    h = jax.vmap(blur)(h)  # along w
    return jnp.swapaxes(jax.vmap(blur)(jnp.swapaxes(h, -1, -2)), -1, -2)  # along h


def dark(heatmaps: Float[Array, "b h w k"], blur_sigma: float = 0.0) -> Float[Array, "b k 2"]:
    """DARK sub-pixel refinement; ``blur_sigma`` 0 skips the smoothing (for clean maps)."""
    h = _channels_first(heatmaps)
    if blur_sigma > 0:
        b, k, H, W = h.shape
        peak = h.max(axis=(-2, -1), keepdims=True)
        h = _gaussian_blur(h.reshape(b * k, H, W), blur_sigma).reshape(h.shape)
        # Smoothing lowers the peak; rescale so the map keeps its maximum, as DARK does.
        h = h * peak / jnp.maximum(h.max(axis=(-2, -1), keepdims=True), DARK_FLOOR)
    x, y = _argmax_2d(h)
    L = jnp.log(jnp.maximum(h, DARK_FLOOR))

    def at(ox, oy):
        return _take(L, x + ox, y + oy)

    c = at(0, 0)
    gx, gy = 0.5 * (at(1, 0) - at(-1, 0)), 0.5 * (at(0, 1) - at(0, -1))
    hxx = at(1, 0) - 2 * c + at(-1, 0)
    hyy = at(0, 1) - 2 * c + at(0, -1)
    hxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
    det = hxx * hyy - hxy**2
    # Newton step -H^-1 g; only where the log-map is locally concave (else keep the argmax).
    ok = (det > 0) & (hxx < 0)
    safe = jnp.where(ok, det, 1.0)
    ox = jnp.where(ok, -(hyy * gx - hxy * gy) / safe, 0.0)
    oy = jnp.where(ok, -(hxx * gy - hxy * gx) / safe, 0.0)
    # A step beyond a pixel means the quadratic model does not hold there.
    ox, oy = jnp.clip(ox, -1.0, 1.0), jnp.clip(oy, -1.0, 1.0)
    return jnp.stack([x + ox, y + oy], axis=-1).astype(h.dtype)


def peak_confidence(heatmaps: Float[Array, "b h w k"]) -> Float[Array, "b k"]:
    return jnp.max(heatmaps, axis=(1, 2))


Decoder = Callable[[Float[Array, "b h w k"]], Float[Array, "b k 2"]]
# Those with a useful gradient with respect to the heatmap (the argmax ones have none).
DIFFERENTIABLE_DECODERS = ("soft_argmax", "soft_argmax_window")


def make_decoder(name: str, *, beta: float = 1.0, radius: int = 3, blur_sigma: float = 0.0) -> Decoder:
    """The decoder called ``name`` with its settings bound."""
    decoders = {
        "soft_argmax": lambda h: soft_argmax(h, beta),
        "soft_argmax_window": lambda h: soft_argmax(h, beta, radius),
        "argmax_quarter": argmax_quarter,
        "dark": lambda h: dark(h, blur_sigma),
    }
    if name not in decoders:
        raise ValueError(f"unknown heatmap decoder {name!r}; valid: {sorted(decoders)}")
    return decoders[name]


def decode_to_image(
    decoder: Decoder,
    heatmaps: Float[Array, "b h w k"],
    affine: Float[Array, "b 2 3"],
    input_size: int,
) -> tuple[Float[Array, "b k 2"], Float[Array, "b k"]]:
    """Full-image pixel coordinates and confidences; ``affine`` maps image -> input window."""
    return window_to_image(decoder(heatmaps), affine, input_size / heatmaps.shape[2]), peak_confidence(heatmaps)


def window_to_image(uv: Float[Array, "b *k 2"], affine: Float[Array, "b 2 3"], stride: float) -> Float[Array, "b *k 2"]:
    """Heatmap-pixel points of each image to full-image pixels."""
    flat = heatmap_to_input(uv, stride).reshape(uv.shape[0], -1, 2)
    return apply_affine(invert_affine(affine), flat).reshape(uv.shape)
