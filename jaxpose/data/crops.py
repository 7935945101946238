"""Square crops around boxes: the affine, the warp, its inverse, and training augmentation.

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


def square_crop_affine(
    box: Float[np.ndarray, "4"],
    size: int,
    margin: float,
    *,
    scale: float = 1.0,
    rotation_deg: float = 0.0,
    shift: tuple[float, float] = (0.0, 0.0),
) -> Float[np.ndarray, "2 3"]:
    """The square of side ``margin * max(box w, h) / scale`` at the box centre (+ ``shift``
    pixels), rotated by ``rotation_deg``, mapped onto a ``size`` x ``size`` window."""
    x0, y0, x1, y1 = (float(v) for v in box)
    side = margin * max(x1 - x0, y1 - y0, 1.0) / scale
    cx, cy = 0.5 * (x0 + x1) + shift[0], 0.5 * (y0 + y1) + shift[1]
    k = size / side  # the square [c - side/2, c + side/2] covers [-0.5, size - 0.5]
    a = math.radians(rotation_deg)
    M = k * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    t = (size - 1) / 2 - M @ np.array([cx, cy])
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


def warp_crop(image: UInt8[np.ndarray, "h w"], A: Float[np.ndarray, "2 3"], size: int) -> UInt8[np.ndarray, "s s"]:
    """The crop; outside the image is black (space)."""
    return cv2.warpAffine(
        image, A, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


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


def jittered_affine(box: Float[np.ndarray, "4"], size: int, margin: float, jitter: CropJitter) -> Float[np.ndarray, "2 3"]:
    side = max(box[2] - box[0], box[3] - box[1])
    shift = (jitter.shift[0] * side, jitter.shift[1] * side)
    return square_crop_affine(box, size, margin, scale=jitter.scale, rotation_deg=jitter.rotation_deg, shift=shift)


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
