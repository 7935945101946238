"""NumPy twins of the projection, for per-image host code (rendering, benchmarks) where
dispatching to JAX for a handful of points would cost more than the arithmetic.

Same conventions as ``jaxpose.geometry``; distortion-free cameras only (``K``).
"""

from __future__ import annotations

import numpy as np


def quat_to_rotmat_np(q: np.ndarray) -> np.ndarray:
    """Hamilton R(q) of (..., 4) scalar-first quaternions (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def camera_to_pixels_np(P: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) to 0-based pixels with an upper-triangular K."""
    x, y = P[..., 0] / P[..., 2], P[..., 1] / P[..., 2]
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)


def project_np(q: np.ndarray, t: np.ndarray, X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (..., N, 2) of body points X (N, 3) under SPEED poses q (..., 4), t (..., 3)."""
    P = np.einsum("...ij,nj->...ni", quat_to_rotmat_np(q), X) + np.asarray(t)[..., None, :]
    return camera_to_pixels_np(P, np.asarray(K))
