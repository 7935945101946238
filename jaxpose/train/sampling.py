"""How often each training image is drawn (``train.sampling``): weights from its ground truth."""

from __future__ import annotations

import numpy as np
from jaxtyping import Float

from jaxpose.geometry.host import quat_to_rotmat_np
from jaxpose.train.config import SamplingConfig


def view_cosines(q: Float[np.ndarray, "n 4"], t: Float[np.ndarray, "n 3"], axis) -> Float[np.ndarray, "n"]:
    """cos of the angle between the body axis ``axis`` and the direction from the body to the
    camera (the camera's position in the body frame is -R^T t)."""
    R = quat_to_rotmat_np(q)
    to_camera = -np.einsum("nji,nj->ni", R, np.asarray(t, np.float64))
    axis = np.asarray(axis, np.float64)
    return to_camera @ axis / (np.linalg.norm(to_camera, axis=1) * np.linalg.norm(axis))


def sampling_weights(
    q: Float[np.ndarray, "n 4"], t: Float[np.ndarray, "n 3"], boxes: Float[np.ndarray, "n 4"], cfg: SamplingConfig
) -> Float[np.ndarray, "n"]:
    """Each image's weight: ``side_view_weight`` if seen within ``side_view_cos`` of edge-on to
    ``view_axis``, times ``small_box_weight`` if its box's larger side is under ``small_box_px``."""
    side = np.abs(view_cosines(q, t, cfg.view_axis)) < cfg.side_view_cos
    boxes = np.asarray(boxes, np.float64)
    small = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) < cfg.small_box_px
    return np.where(side, cfg.side_view_weight, 1.0) * np.where(small, cfg.small_box_weight, 1.0)
