"""Rotations in the SPEED convention.

Quaternions are scalar-first Hamilton ``q = (w, x, y, z)``; ``R(q)`` is the standard
Hamilton rotation matrix (MATLAB ``quat2rotm``). In SPEED, ``q_vbs2tango`` rotates body
coordinates into the camera frame: ``p_cam = R(q) @ X_body + t``. ``q`` and ``-q`` are
the same rotation; functions that return a quaternion return the one with ``w >= 0``.

Every function is jit/vmap/grad-safe, including at the zero rotation and at 180 degrees:
near-singular branches use Taylor series selected with ``jnp.where`` on *safe* inputs,
so that the unused branch never produces a NaN that would poison the gradient.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

# Below this squared angle the closed forms lose accuracy; the Taylor series used
# instead are exact to ~1e-22 there.
_SMALL_ANGLE_SQ = 1e-6


def quat_normalize(q: Float[Array, "... 4"]) -> Float[Array, "... 4"]:
    """Unit quaternion with non-negative scalar part."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_conjugate(q: Float[Array, "... 4"]) -> Float[Array, "... 4"]:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_multiply(a: Float[Array, "... 4"], b: Float[Array, "... 4"]) -> Float[Array, "... 4"]:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_rotmat(q: Float[Array, "... 4"]) -> Float[Array, "... 3 3"]:
    """Hamilton rotation matrix of a quaternion (normalised first)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def rotmat_to_quat(R: Float[Array, "... 3 3"]) -> Float[Array, "... 4"]:
    """Quaternion (w >= 0) of a rotation matrix, by Shepperd's method.

    Of the four candidate formulas, the one with the largest pivot is used, so the
    square root is always taken of a number >= 1 and the division is well-conditioned.
    """
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22

    def candidate(s_sq, parts):
        s = 2.0 * jnp.sqrt(jnp.maximum(s_sq, 1e-12))
        return jnp.stack([p / s for p in parts], axis=-1)

    d10, d01 = R[..., 1, 0], R[..., 0, 1]
    d20, d02 = R[..., 2, 0], R[..., 0, 2]
    d21, d12 = R[..., 2, 1], R[..., 1, 2]
    s0 = 1.0 + trace
    s1 = 1.0 + m00 - m11 - m22
    s2 = 1.0 - m00 + m11 - m22
    s3 = 1.0 - m00 - m11 + m22
    # s_k = 4 w^2, 4 x^2, 4 y^2, 4 z^2: pivot on the largest component.
    choice = jnp.argmax(jnp.stack([s0, s1, s2, s3], axis=-1), axis=-1)
    cands = jnp.stack(
        [
            candidate(s0, [s0, d21 - d12, d02 - d20, d10 - d01]),
            candidate(s1, [d21 - d12, s1, d01 + d10, d02 + d20]),
            candidate(s2, [d02 - d20, d01 + d10, s2, d12 + d21]),
            candidate(s3, [d10 - d01, d02 + d20, d12 + d21, s3]),
        ],
        axis=-2,
    )
    q = jnp.take_along_axis(cands, choice[..., None, None], axis=-2)[..., 0, :]
    return quat_normalize(q)


def _sin_over_angle_terms(theta_sq: Float[Array, "..."]):
    """sin(t)/t and (1 - cos t)/t^2 as functions of t^2, safe at t = 0."""
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(safe_sq)
    half = 0.5 * theta
    a = jnp.where(small, 1.0 - theta_sq / 6.0 + theta_sq**2 / 120.0, jnp.sin(theta) / theta)
    # 0.5 * (sin(t/2) / (t/2))^2 avoids the cancellation in 1 - cos t.
    b = jnp.where(
        small,
        0.5 - theta_sq / 24.0 + theta_sq**2 / 720.0,
        0.5 * (jnp.sin(half) / half) ** 2,
    )
    return a, b


def skew(v: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    x, y, z = jnp.moveaxis(v, -1, 0)
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def rotvec_to_rotmat(w: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rodrigues' formula, R = I + a [w]x + b [w]x^2."""
    a, b = _sin_over_angle_terms(jnp.sum(w * w, axis=-1))
    W = skew(w)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def rotvec_to_quat(w: Float[Array, "... 3"]) -> Float[Array, "... 4"]:
    theta_sq = jnp.sum(w * w, axis=-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    theta = jnp.sqrt(jnp.where(small, 1.0, theta_sq))
    # sin(t/2)/t, Taylor: 1/2 - t^2/48 + t^4/3840.
    k = jnp.where(
        small, 0.5 - theta_sq / 48.0 + theta_sq**2 / 3840.0, jnp.sin(0.5 * theta) / theta
    )
    c = jnp.where(small, 1.0 - theta_sq / 8.0 + theta_sq**2 / 384.0, jnp.cos(0.5 * theta))
    return quat_normalize(jnp.concatenate([c[..., None], k[..., None] * w], axis=-1))


def quat_to_rotvec(q: Float[Array, "... 4"]) -> Float[Array, "... 3"]:
    """Axis times angle, angle in [0, pi]."""
    q = quat_normalize(q)
    w, v = q[..., 0], q[..., 1:]
    n_sq = jnp.sum(v * v, axis=-1)
    small = n_sq < _SMALL_ANGLE_SQ
    n = jnp.sqrt(jnp.where(small, 1.0, n_sq))
    # angle / |v| = 2 atan2(|v|, w) / |v|; for small |v| (then w ~ 1) its series in |v|^2/w^2.
    w_safe = jnp.where(small, w, 1.0)
    r = n_sq / (w_safe * w_safe)
    scale = jnp.where(
        small,
        (2.0 / w_safe) * (1.0 - r / 3.0 + r * r / 5.0),
        2.0 * jnp.arctan2(n, w) / n,
    )
    return scale[..., None] * v


def rotmat_to_rotvec(R: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    return quat_to_rotvec(rotmat_to_quat(R))


def rotation_angle_between(q_a: Float[Array, "... 4"], q_b: Float[Array, "... 4"]) -> Float[Array, "..."]:
    """Angle (radians, in [0, pi]) of the rotation taking ``q_b`` to ``q_a``.

    Equals ``2 arccos(|<q_a, q_b>|)`` for unit quaternions, but is computed as
    ``2 atan2(|vec|, |scalar|)`` of ``q_a * conj(q_b)``: accurate near zero, where arccos
    loses half the digits, and with a finite gradient (zero) at exactly zero.
    """
    q_a = q_a / jnp.linalg.norm(q_a, axis=-1, keepdims=True)
    q_b = q_b / jnp.linalg.norm(q_b, axis=-1, keepdims=True)
    rel = quat_multiply(q_a, quat_conjugate(q_b))
    n_sq = jnp.sum(rel[..., 1:] ** 2, axis=-1)
    pos = n_sq > 0
    n = jnp.where(pos, jnp.sqrt(jnp.where(pos, n_sq, 1.0)), 0.0)
    return 2.0 * jnp.arctan2(n, jnp.abs(rel[..., 0]))
