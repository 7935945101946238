"""Projection pi_T(x) of body-frame points into 0-based pixels.

``p = R(q) X + t`` in the camera frame, normalised ``(p_x / p_z, p_y / p_z)``, OpenCV
distortion, then ``K``. All functions broadcast over leading batch axes of the pose.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxpose.geometry.camera import Camera
from jaxpose.geometry.rotations import quat_to_rotmat


def transform(
    R: Float[Array, "*batch 3 3"], t: Float[Array, "*batch 3"], X: Float[Array, "*batch n 3"]
) -> Float[Array, "*batch n 3"]:
    """Body points into the camera frame."""
    return jnp.einsum("...ij,...nj->...ni", R, X) + t[..., None, :]


def distort_xy(x: Float[Array, "*n"], y: Float[Array, "*n"], dist: Float[Array, "5"]):
    """OpenCV radial-tangential distortion (k1, k2, p1, p2, k3) of normalised coordinates,
    by component: callers that keep u and v in separate arrays (the LM residual) use it as is."""
    k1, k2, p1, p2, k3 = (dist[i] for i in range(5))
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def distort(xn: Float[Array, "*batch n 2"], dist: Float[Array, "5"]) -> Float[Array, "*batch n 2"]:
    """OpenCV radial-tangential distortion of normalised coordinates."""
    return jnp.stack(distort_xy(xn[..., 0], xn[..., 1], dist), axis=-1)


def camera_to_pixels(
    p: Float[Array, "*batch n 3"], K: Float[Array, "3 3"], dist: Float[Array, "5"] | None = None
) -> Float[Array, "*batch n 2"]:
    """Camera-frame points to pixels. Points at z <= 0 give meaningless values:
    callers that can meet them (RANSAC, LM) mask them by depth."""
    xn = p[..., :2] / p[..., 2:3]
    if dist is not None:
        xn = distort(xn, dist)
    u = K[0, 0] * xn[..., 0] + K[0, 1] * xn[..., 1] + K[0, 2]
    v = K[1, 1] * xn[..., 1] + K[1, 2]
    return jnp.stack([u, v], axis=-1)


def project_rotmat(
    R: Float[Array, "*batch 3 3"],
    t: Float[Array, "*batch 3"],
    X: Float[Array, "*batch n 3"],
    camera: Camera,
) -> Float[Array, "*batch n 2"]:
    dist = jnp.asarray(camera.dist)
    return camera_to_pixels(transform(R, t, X), jnp.asarray(camera.K), dist)


def project(
    q: Float[Array, "*batch 4"],
    t: Float[Array, "*batch 3"],
    X: Float[Array, "*batch n 3"],
    camera: Camera,
) -> Float[Array, "*batch n 2"]:
    """pi_T(X) for the SPEED pose (q, t): q body -> camera, t body origin in camera, metres."""
    return project_rotmat(quat_to_rotmat(q), t, X, camera)


def depth(
    q: Float[Array, "*batch 4"], t: Float[Array, "*batch 3"], X: Float[Array, "*batch n 3"]
) -> Float[Array, "*batch n"]:
    """z of each body point in the camera frame (positive in front of the camera)."""
    return transform(quat_to_rotmat(q), t, X)[..., 2]
