"""Single-object localiser: SPEED shows exactly one satellite per image, so instead of a
region-proposal detector an HRNet predicts, on the downscaled full image, a centre heatmap
(channel 0, decoded by windowed soft-argmax) and the box's log width and height relative to
the input window's width (channels 1-2, read at the centre). The centre map is trained with
the per-pixel MSE or as a spatial-softmax distribution (``loss``, as the landmark heatmaps).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxpose.heatmaps import gaussian_heatmaps, heatmap_loss, heatmap_to_input, input_to_heatmap, output_maps, soft_argmax

N_OUTPUTS = 3  # centre heatmap, log w, log h


def _sample(maps: Float[Array, "b h w c"], xy: Float[Array, "b 2"]) -> Float[Array, "b c"]:
    """Bilinear value of each map at its image's point (heatmap pixels)."""

    def one(m, p):
        coords = [jnp.full((1,), p[1]), jnp.full((1,), p[0])]
        return jax.vmap(lambda ch: jax.scipy.ndimage.map_coordinates(ch, coords, order=1, mode="nearest")[0])(
            jnp.moveaxis(m, -1, 0)
        )

    return jax.vmap(one)(maps, xy)


def box_centre_size(boxes: Float[Array, "b 4"]) -> tuple[Float[Array, "b 2"], Float[Array, "b 2"]]:
    return 0.5 * (boxes[:, :2] + boxes[:, 2:]), boxes[:, 2:] - boxes[:, :2]


def detector_loss(
    out: Float[Array, "b h w 3"],
    boxes: Float[Array, "b 4"],
    input_size: int,
    sigma: float,
    size_weight: float,
    weight: Float[Array, "b"],
    loss: str = "mse",
) -> Float[Array, ""]:
    """Centre-heatmap loss (``loss``: "mse" or "softmax_kl") + ``size_weight`` x L1 of the
    log size read at the true centre.

    ``boxes`` are in input-window pixels, ``input_size`` is the window's width; ``weight`` 0
    drops an image (an unreadable one)."""
    stride = input_size / out.shape[2]
    centre, size = box_centre_size(boxes)
    centre_hm = input_to_heatmap(centre, stride)
    target = gaussian_heatmaps(centre_hm[:, None], out.shape[1], out.shape[2], sigma)
    log_size = jnp.log(jnp.maximum(size, 1.0) / input_size)
    size_err = jnp.abs(_sample(out[..., 1:], centre_hm) - log_size).mean(axis=-1)
    centre_loss = heatmap_loss(loss, out[..., :1], target.astype(out.dtype), weight[:, None])
    return centre_loss + size_weight * jnp.mean(weight * size_err)


def detector_maps(out: Float[Array, "b h w 3"], loss: str, sigma: float) -> Float[Array, "b h w 3"]:
    """The centre heatmap as a net trained with ``loss`` predicts it, beside the raw log sizes
    (what fold ensembles average, and what ``decode_boxes`` reads)."""
    return jnp.concatenate([output_maps(out[..., :1], loss, sigma), out[..., 1:]], axis=-1)


def decode_boxes(
    out: Float[Array, "b h w 3"], input_size: int, radius: int, size_unit: int | None = None
) -> tuple[Float[Array, "b 4"], Float[Array, "b"]]:
    """Boxes in input-window pixels and their confidence (the centre heatmap's peak), from
    ``detector_maps``; ``input_size`` is the window's width, ``size_unit`` the width the
    sizes are fractions of: the window the net trained at (default: this one)."""
    stride = input_size / out.shape[2]
    centre_hm = soft_argmax(out[..., :1], radius=radius)[:, 0]
    size = jnp.exp(_sample(out[..., 1:], centre_hm)) * (input_size if size_unit is None else size_unit)
    centre = heatmap_to_input(centre_hm, stride)
    return jnp.concatenate([centre - size / 2, centre + size / 2], axis=-1), out[..., 0].max(axis=(1, 2))


def decode_box_candidates(
    out: Float[Array, "b h w 3"], input_size: int, radius: int, n: int, nms_radius: float, size_unit: int | None = None
) -> tuple[Float[Array, "b n 4"], Float[Array, "b n"]]:
    """``n`` boxes per image and their confidences, best first: box k is ``decode_boxes`` of
    the centre map with a disc of ``nms_radius`` heatmap pixels set to the map's minimum around
    the top pixel of each earlier box's map (a small satellite over clouds is often a lesser
    peak; box 0 is ``decode_boxes``'s)."""
    yy, xx = jnp.mgrid[: out.shape[1], : out.shape[2]]
    floor = out[..., 0].min(axis=(1, 2), keepdims=True)
    boxes, confs = [], []
    for _ in range(n):
        b, c = decode_boxes(out, input_size, radius, size_unit)
        boxes.append(b)
        confs.append(c)
        top = out[..., 0].reshape(out.shape[0], -1).argmax(-1)
        py, px = top // out.shape[2], top % out.shape[2]
        disc = (yy - py[:, None, None]) ** 2 + (xx - px[:, None, None]) ** 2 <= nms_radius**2
        out = out.at[..., 0].set(jnp.where(disc, floor, out[..., 0]))
    return jnp.stack(boxes, 1), jnp.stack(confs, 1)
