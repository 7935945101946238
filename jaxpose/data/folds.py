"""Cross-validation folds by the authors' rule, and landmark visibility.

SPEED's 12000 training images come in two halves; fold f (1-based) holds the f-th sixth
of each half: indices [(f-1)*1000, f*1000) and [6000+(f-1)*1000, 6000+f*1000). For n
images and k folds the same rule splits each half into k near-equal consecutive parts.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Array, Bool, Float

from jaxpose.errors import JaxposeInputError


def fold_indices(n: int, fold: int, n_folds: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """(train, held_out) indices of ``fold`` in 1..n_folds, both sorted."""
    if not 1 <= fold <= n_folds:
        raise JaxposeInputError(f"fold {fold} is out of range 1..{n_folds}")
    if n < 2 * n_folds:
        raise JaxposeInputError(f"{n} images are too few for {n_folds} folds (need {2 * n_folds})")
    half = n // 2
    held = []
    for start, size in ((0, half), (half, n - half)):
        edges = start + (np.arange(n_folds + 1) * size) // n_folds
        held.append(np.arange(edges[fold - 1], edges[fold]))
    held_out = np.concatenate(held)
    mask = np.zeros(n, dtype=bool)
    mask[held_out] = True
    return np.flatnonzero(~mask), held_out


def in_frame(
    uv: Float[Array, "*b n 2"], width: int, height: int, z: Float[Array, "*b n"] | None = None
) -> Bool[Array, "*b n"]:
    """Whether each point falls on the image (pixel areas span [-0.5, W - 0.5)), and in
    front of the camera when its depth ``z`` is given."""
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    if z is not None:
        inside = inside & (z > 0)
    return inside
