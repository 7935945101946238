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
    H, W = h.shape[-2:]
    xs = jnp.arange(W, dtype=h.dtype)
    ys = jnp.arange(H, dtype=h.dtype)
    # Powers, not softmax(beta * log h): log 0 = -inf would give NaN gradients.
    w = jnp.where(h > 0, h, 0.0) ** beta
    if radius is not None:
        # The window's position is not differentiable; the weights inside it are.
        cx, cy = jax.lax.stop_gradient(_argmax_2d(h))
        inside_x = jnp.abs(xs - cx[..., None]) <= radius  # b k w
        inside_y = jnp.abs(ys - cy[..., None]) <= radius  # b k h
        w = w * (inside_y[..., :, None] & inside_x[..., None, :])
    p = w / jnp.maximum(w.sum(axis=(-2, -1), keepdims=True), jnp.finfo(h.dtype).tiny)
    x = jnp.sum(p.sum(axis=-2) * xs, axis=-1)
    y = jnp.sum(p.sum(axis=-1) * ys, axis=-1)
    return jnp.stack([x, y], axis=-1)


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
    stride = input_size / heatmaps.shape[2]
    uv_window = heatmap_to_input(decoder(heatmaps), stride)
    return apply_affine(invert_affine(affine), uv_window), peak_confidence(heatmaps)
