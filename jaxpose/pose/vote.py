"""An attitude vote among poses of one image from independent views of it.

The landmark net mistakes a satellite for its own quarter or half turn about the panel normal
on a few per cent of the images (the body is nearly square; docs/results.md, "2026-12-18
15:50"), and it does so on different images from different views of the same crop. So besides
the pooled pose (RANSAC over every chain's candidates, then SA-LMPE) each test-time view of the
first chain gives a pose of its own, and the poses vote: each supports every pose whose
attitude lies within ``tol_rad`` of its own, with a weight (its SA-LMPE inliers, the pooled
pose all of its landmarks). The pooled pose stands unless another has strictly more support.
The choice is discrete: nothing is differentiated through it.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from jaxpose.geometry import rotation_angle_between


def attitude_vote(
    q: Float[Array, "b p 4"], weight: Float[Array, "b p"], tol_rad: float
) -> Int[Array, "b"]:
    """Per image, the index of the pose with the most support: the summed ``weight`` of the
    poses (itself included) within ``tol_rad`` of its attitude. Pose 0 (the pooled one) is
    kept where no other has strictly more; among the others the first wins ties. Poses with
    a NaN quaternion, or a weight of 0 (a voter whose SA-LMPE kept no inlier: its pose is
    its RANSAC start), support nothing and get no support."""
    angle = rotation_angle_between(q[:, :, None], q[:, None, :])  # (b, p, p); NaN where either is
    close = jnp.nan_to_num(angle, nan=jnp.inf) < tol_rad
    weight = jnp.nan_to_num(weight, nan=0.0)
    support = jnp.sum(jnp.where(close, weight[:, None, :], 0.0), axis=2)
    support = jnp.where(weight > 0, support, 0.0)
    best = jnp.argmax(support, axis=1)
    return jnp.where(support[:, 0] >= jnp.max(support, axis=1), 0, best)
