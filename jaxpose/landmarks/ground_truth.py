"""Ground-truth 2D landmarks z* = pi_T*(x) with visibility, and the boxes built on them.

The paper's box (§3.2): the axis-aligned rectangle enclosing all projected landmarks,
relaxed by a margin, clipped to the image. Boxes are (x_min, y_min, x_max, y_max) in
0-based pixels; the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxpose.data import in_frame
from jaxpose.geometry import Camera, depth, project


def project_landmarks(
    points: Float[Array, "n 3"], q: Float[Array, "b 4"], t: Float[Array, "b 3"], camera: Camera
) -> tuple[Float[Array, "b n 2"], Bool[Array, "b n"]]:
    """z* for every image, and v* = 1 where the landmark falls inside the frame."""
    X = jnp.broadcast_to(jnp.asarray(points), (q.shape[0],) + jnp.shape(points))
    uv = project(q, t, X, camera)
    visible = in_frame(uv, camera.width, camera.height, depth(q, t, X))
    return uv, visible


def landmark_boxes(
    uv: Float[Array, "b n 2"], camera: Camera, margin: float = 0.1, clip: bool = True
) -> Float[Array, "b 4"]:
    """Relaxed, clipped bounding boxes of the projected landmarks.

    Every landmark counts, in frame or not, so a satellite cut by the image border gets the
    box of its visible part rather than of its in-frame landmarks only. ``clip=False``: the
    relaxed box itself, reaching past the frame.
    """
    lo = jnp.min(uv, axis=-2)
    hi = jnp.max(uv, axis=-2)
    pad = margin * (hi - lo)
    lo, hi = lo - pad, hi + pad
    if not clip:
        return jnp.concatenate([lo, hi], axis=-1)
    limit = jnp.array([camera.width - 0.5, camera.height - 0.5], dtype=uv.dtype)
    lo = jnp.clip(lo, -0.5, limit)
    hi = jnp.clip(hi, -0.5, limit)
    return jnp.concatenate([lo, hi], axis=-1)
