"""Crops around boxes: the affine, the warp, its inverse, and training augmentation.

An affine ``A`` (2x3) maps full-image pixels to crop pixels, ``u_crop = A[:, :2] u + A[:, 2]``;
both use 0-based pixel centres, so ``cv2.warpAffine`` with ``A`` samples the crop exactly where
``apply_affine(A, .)`` sends the labels, and ``invert_affine(A)`` maps predictions back.
Geometric jitter (scale, rotation, box shift) is drawn in NumPy in the loader threads;
brightness/contrast jitter runs on the device inside the train step.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, UInt8

if TYPE_CHECKING:
    from jaxpose.train.config import AugmentConfig


def _xp(a):
    return jnp if isinstance(a, jax.Array) else np


def window_shape(size: int | tuple[int, int]) -> tuple[int, int]:
    """(width, height) of a window given as a side or as (width, height)."""
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def crop_affine(
    box: Float[np.ndarray, "4"],
    size: int | tuple[int, int],
    margin: float,
    *,
    scale: float = 1.0,
    rotation_deg: float = 0.0,
    shift: tuple[float, float] = (0.0, 0.0),
) -> Float[np.ndarray, "2 3"]:
    """The smallest rectangle of the window's aspect that holds the box grown by ``margin``
    (divided by ``scale``), at the box centre (+ ``shift`` pixels), rotated by
    ``rotation_deg``, mapped onto the window (``size`` x ``size``, or (width, height)).
    For a square window this is the square of side ``margin * max(box w, h) / scale``."""
    x0, y0, x1, y1 = (float(v) for v in box)
    W, H = window_shape(size)
    k = scale * min(W / max(x1 - x0, 1.0), H / max(y1 - y0, 1.0)) / margin
    cx, cy = 0.5 * (x0 + x1) + shift[0], 0.5 * (y0 + y1) + shift[1]
    a = math.radians(rotation_deg)
    M = k * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    # The rectangle's edges land on the window's outer pixel edges, [-0.5, W - 0.5].
    t = np.array([(W - 1) / 2, (H - 1) / 2]) - M @ np.array([cx, cy])
    return np.concatenate([M, t[:, None]], axis=1)


def apply_affine(A: Float[Array, "*b 2 3"], uv: Float[Array, "*b n 2"]) -> Float[Array, "*b n 2"]:
    """NumPy or JAX arrays alike."""
    return uv @ A[..., :2].swapaxes(-1, -2) + A[..., None, :, 2]


def invert_affine(A: Float[Array, "*b 2 3"]) -> Float[Array, "*b 2 3"]:
    xp = _xp(A)
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a * d - b * c
    Minv = xp.stack([xp.stack([d, -b], -1), xp.stack([-c, a], -1)], -2) / det[..., None, None]
    t = -(Minv @ A[..., :, 2:3])
    return xp.concatenate([Minv, t], axis=-1)


def warp_crop(
    image: UInt8[np.ndarray, "h w"], A: Float[np.ndarray, "2 3"], size: int | tuple[int, int]
) -> UInt8[np.ndarray, "wh ww"]:
    """The crop, antialiased; outside the image is black (space).

    Bilinear sampling alone aliases when the crop shrinks the image (the detector's window
    shrinks a 960-px frame ~4x; thin antennas flicker in and out), so the image is first
    area-resized to about the crop's scale, and the affine adjusted to match exactly."""
    W, H = window_shape(size)
    k = math.sqrt(abs(float(np.linalg.det(A[:, :2]))))
    if k < 0.8:
        h, w = image.shape
        w2, h2 = max(1, round(w * k)), max(1, round(h * k))
        image = cv2.resize(image, (w2, h2), interpolation=cv2.INTER_AREA)
        # Pixel centres under the resize: u' = s (u + 0.5) - 0.5, per axis (as cv2.resize).
        s = np.array([w2 / w, h2 / h])
        M = A[:, :2] / s
        A = np.concatenate([M, (A[:, 2] + M @ (0.5 - 0.5 * s))[:, None]], axis=1)
    return cv2.warpAffine(image, A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclasses.dataclass(frozen=True)
class CropJitter:
    scale: float = 1.0
    rotation_deg: float = 0.0
    shift: tuple[float, float] = (0.0, 0.0)  # in units of the box's larger side


def sample_jitter(rng: np.random.Generator, cfg: "AugmentConfig") -> CropJitter:
    """The authors' geometric augmentation: scale clip(1 + 0.25 N, 0.75, 1.25); with
    probability p, rotation clip(30 N, -60, 60) degrees; plus a box shift."""
    scale = float(np.clip(1 + cfg.scale_sigma * rng.standard_normal(), 1 - cfg.scale_max, 1 + cfg.scale_max))
    rot = float(np.clip(cfg.rotation_sigma_deg * rng.standard_normal(), -cfg.rotation_max_deg, cfg.rotation_max_deg))
    rot = rot if rng.random() < cfg.rotation_prob else 0.0
    shift = cfg.box_shift_sigma * rng.standard_normal(2)
    return CropJitter(scale, rot, (float(shift[0]), float(shift[1])))


def jittered_affine(
    box: Float[np.ndarray, "4"], size: int | tuple[int, int], margin: float, jitter: CropJitter
) -> Float[np.ndarray, "2 3"]:
    side = max(box[2] - box[0], box[3] - box[1])
    shift = (jitter.shift[0] * side, jitter.shift[1] * side)
    return crop_affine(box, size, margin, scale=jitter.scale, rotation_deg=jitter.rotation_deg, shift=shift)


def colour_jitter(
    key: Array, images: Float[Array, "b h w c"], brightness: float, contrast: float
) -> Float[Array, "b h w c"]:
    """Per image: contrast x U(1 -+ contrast) about the image mean, then + U(-+ brightness); [0, 1] kept."""
    kb, kc = jax.random.split(key)
    shape = (images.shape[0], 1, 1, 1)
    c = jax.random.uniform(kc, shape, images.dtype, 1 - contrast, 1 + contrast)
    b = jax.random.uniform(kb, shape, images.dtype, -brightness, brightness)
    mean = images.mean(axis=(1, 2, 3), keepdims=True)
    return jnp.clip((images - mean) * c + mean + b, 0.0, 1.0)
