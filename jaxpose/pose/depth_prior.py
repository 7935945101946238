"""A range for the body origin's depth from a detected box: RANSAC's distance prior.

A satellite of known shape that spans w pixels cannot be at any distance: the landmarks'
extent along any direction lies between the smallest width of the landmark set over all
directions (d_min) and its diameter (d_max), whatever the attitude. With u_i = x_i / z_i the
landmarks' normalised image coordinates and u_0 = t_x / t_z the body origin's, the identity
u_i - u_0 = e . (R X_i) / z_i with e = (1, 0, -u_0) makes the box's width (w / f_x) that
extent times |e| over the landmarks' depths, which lie within the model's radius r (the
farthest landmark from the body origin) of t_z. Hence, per image axis,
    |e| d_min / w - r  <=  t_z  <=  |e| d_max / w + r,
intersected over the two axes, then widened by a slack factor for the detector's error
(and for the first-order treatment of perspective; bench numbers in the tests).
"""

from __future__ import annotations

import itertools

import numpy as np
from jaxtyping import Float

from jaxpose.errors import JaxposeInputError
from jaxpose.pose.config import RefineConfig


def depth_rows_ok(depth_range: Float[np.ndarray, "b 2"]) -> np.ndarray:
    """(B,) bool: the rows of a (min, max) depth range that are 0 <= min <= max (NaN fails)."""
    d = np.asarray(depth_range, dtype=np.float64)
    return (d[:, 0] >= 0) & (d[:, 0] <= d[:, 1])


def model_extents(points3d: Float[np.ndarray, "n 3"]) -> tuple[float, float, float]:
    """(d_min, d_max, r) of a landmark set: its smallest width over all directions, its
    diameter, and the largest distance of a landmark from the body origin (metres).

    d_min is exact: the minimal width of a convex polytope is attained along the normal of
    a face or across two edges, i.e. along the cross product of two difference vectors,
    and every other direction gives a width at least as large."""
    X = np.asarray(points3d, dtype=np.float64)
    X = X[np.all(np.isfinite(X), -1)]
    if len(X) < 2:
        raise JaxposeInputError(f"model_extents: points3d needs >= 2 finite points, got {len(X)}")
    diff = np.array([X[j] - X[i] for i, j in itertools.combinations(range(len(X)), 2)])
    d_max = float(np.max(np.linalg.norm(diff, axis=-1)))
    pairs = np.array(list(itertools.combinations(range(len(diff)), 2))) if len(diff) > 1 else np.zeros((0, 2), int)
    normals = np.cross(diff[pairs[:, 0]], diff[pairs[:, 1]]) if len(pairs) else np.zeros((0, 3))
    norm = np.linalg.norm(normals, axis=-1)
    normals = normals[norm > 1e-12 * d_max**2] / norm[norm > 1e-12 * d_max**2, None]
    proj = X @ normals.T
    d_min = float(np.min(proj.max(0) - proj.min(0))) if len(normals) else 0.0
    return d_min, d_max, float(np.max(np.linalg.norm(X, axis=-1)))


def box_depth_range(
    boxes: Float[np.ndarray, "b 4"],
    points3d: Float[np.ndarray, "n 3"],
    K: Float[np.ndarray, "3 3"],
    margin: float = 0.1,
    slack: float = RefineConfig.ransac_depth_slack,
    image_size: tuple[int, int] | None = None,
) -> Float[np.ndarray, "b 2"]:
    """(min, max) of the body origin's depth t_z (metres) per image, for ransac_pnp's
    ``depth_range``, from boxes (u0, v0, u1, v1) in pixels that are the landmarks'
    projected box grown by ``margin`` of its size per side (landmarks.landmark_boxes).

    With ``image_size`` (width, height), a side that touches the image border is cut, so
    the box's size there is only a lower bound of the landmarks' extent: it gives no lower
    bound on the depth. A box that is not finite or has no positive size gives (0, inf)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise JaxposeInputError(f"box_depth_range: boxes must be (B, 4) (u0, v0, u1, v1), got {boxes.shape}")
    if not slack >= 1:
        raise JaxposeInputError(f"box_depth_range: slack must be >= 1, got {slack!r}")
    if not margin >= 0:
        raise JaxposeInputError(f"box_depth_range: margin must be >= 0, got {margin!r}")
    K = np.asarray(K, dtype=np.float64)
    d_min, d_max, r = model_extents(points3d)
    size = (boxes[:, 2:] - boxes[:, :2]) / (1 + 2 * margin)
    centre = (boxes[:, 2:] + boxes[:, :2]) / 2
    focal = np.array([K[0, 0], K[1, 1]])
    offset = (centre - K[:2, 2]) / focal
    ok = np.all(np.isfinite(boxes), -1) & np.all(size > 0, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        extent = np.where(ok[:, None], size / focal / np.sqrt(1 + offset**2), np.nan)  # (B, 2)
        lo = d_min / extent - r
        hi = d_max / extent + r
    if image_size is not None:
        limit = np.array(image_size, dtype=np.float64) - 0.5
        cut = (boxes[:, :2] <= -0.5 + 1e-6) | (boxes[:, 2:] >= limit - 1e-6)
        lo = np.where(cut, 0.0, lo)
    lo = np.where(ok, np.max(lo, -1), 0.0)
    hi = np.where(ok, np.min(hi, -1), np.inf)
    return np.stack([np.maximum(lo, 0.0) / slack, hi * slack], -1)
