"""Whether a pose is usable: the criteria of RefineConfig's ``valid_*`` settings.

One definition for SA-LMPE (JAX, one image under vmap) and RANSAC's poses (NumPy, one image
at a time): every function takes ``xp``, the array module (``numpy`` or ``jax.numpy``), and
one image's arrays, and uses only elementwise formulas, reductions and ``eigvalsh``, so it
jits, vmaps and never raises on non-finite input (a non-finite quantity fails its test).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Array, Bool, Float

from jaxpose.pose.config import RefineConfig

CHECKS = ("finite", "points", "spread", "depth", "condition", "rms")


def _weights(kept, xp):
    return xp.where(kept, 1.0, 0.0)


def image_spread_px(points2d: Float[Array, "n 2"], kept: Bool[Array, " n"], xp=np) -> Float[Array, ""]:
    """RMS distance (px) of the kept points from their centroid along their thinnest direction:
    the root of the smaller eigenvalue of their 2 x 2 covariance; 0 when they are coincident
    or collinear."""
    w = _weights(kept, xp)
    n = xp.maximum(xp.sum(w), 1.0)
    z = xp.where(kept[:, None], points2d, 0.0)
    d = xp.where(kept[:, None], z - xp.sum(z * w[:, None], axis=0) / n, 0.0)
    a, b, c = (xp.sum(d[:, i] * d[:, j]) / n for i, j in ((0, 0), (0, 1), (1, 1)))
    smaller = 0.5 * (a + c) - xp.sqrt(0.25 * (a - c) ** 2 + b * b)
    return xp.sqrt(xp.maximum(smaller, 0.0))


def gauss_newton_condition(
    P: Float[Array, "n 3"], t: Float[Array, " 3"], K: Float[Array, "3 3"], kept: Bool[Array, " n"], xp=np
) -> Float[Array, ""]:
    """Condition number of J^T J, J the pinhole reprojection Jacobian of the kept points in
    the pose's 6 parameters (a rotation about the body origin, as LM's, and the translation),
    after Jacobi scaling (unit diagonal: free of the parameters' units). ``P`` the kept
    points in the camera frame. inf when J^T J is singular or not finite. Distortion is left
    out: it barely changes the conditioning."""
    front = kept & (P[:, 2] > 0)
    depth = xp.where(front, P[:, 2], 1.0)
    x, y = P[:, 0] / depth, P[:, 1] / depth
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    zero = xp.zeros_like(x)
    du = xp.stack([fx + zero, s + zero, -(fx * x + s * y)], -1) / depth[:, None]
    dv = xp.stack([zero, fy + zero, -fy * y], -1) / depth[:, None]
    a = P - t
    # dP/domega_k = e_k x a
    dP_domega = xp.stack(
        [xp.stack([zero, -a[:, 2], a[:, 1]], -1), xp.stack([a[:, 2], zero, -a[:, 0]], -1),
         xp.stack([-a[:, 1], a[:, 0], zero], -1)], -1
    )  # (n, 3 components, 3 parameters)
    rows = [xp.concatenate([xp.einsum("nc,nck->nk", d, dP_domega), d], -1) for d in (du, dv)]
    J = xp.stack(rows, 1) * _weights(front, xp)[:, None, None]
    G = xp.einsum("nik,nil->kl", J, J)
    diag = xp.diagonal(G)
    ok = xp.all(xp.isfinite(G)) & xp.all(diag > 0)
    scale = 1.0 / xp.sqrt(xp.where(ok, diag, 1.0))
    eig = xp.linalg.eigvalsh(xp.where(ok, G * scale[:, None] * scale[None, :], xp.eye(6)))
    return xp.where(ok & (eig[0] > 0), eig[-1] / xp.where(eig[0] > 0, eig[0], 1.0), xp.inf)


def validity_checks(
    P: Float[Array, "n 3"],
    t: Float[Array, " 3"],
    residuals: Float[Array, "n 2"],
    points2d: Float[Array, "n 2"],
    K: Float[Array, "3 3"],
    kept: Bool[Array, " n"],
    config: RefineConfig,
    xp=np,
) -> dict[str, Bool[Array, ""]]:
    """Each criterion of a usable pose (``CHECKS``; RefineConfig's valid_* settings) for one
    image: ``P`` its landmarks in the camera frame under the pose (t its translation),
    ``residuals`` their reprojection errors z_i - pi(x_i) in px (the caller's projection,
    with its distortion), ``kept`` the landmarks the pose was fitted to."""
    finite_rows = xp.all(xp.isfinite(P), -1) & xp.all(xp.isfinite(residuals), -1) & xp.all(xp.isfinite(points2d), -1)
    kept = kept & finite_rows
    n = xp.sum(_weights(kept, xp))
    sq = xp.where(kept, xp.sum(xp.where(kept[:, None], residuals, 0.0) ** 2, -1), 0.0)
    rms = xp.sqrt(xp.sum(sq) / xp.maximum(n, 1.0))
    depth = xp.where(kept, P[:, 2], config.valid_min_depth_m)
    return {
        "finite": xp.all(xp.isfinite(t)) & xp.all(xp.where(kept, finite_rows, True)),
        "points": n >= config.valid_min_points,
        "spread": image_spread_px(points2d, kept, xp) >= config.valid_min_spread_px,
        "depth": xp.all((depth >= config.valid_min_depth_m) & (depth <= config.valid_max_depth_m)),
        "condition": gauss_newton_condition(P, t, K, kept, xp) <= config.valid_max_condition,
        "rms": rms <= config.valid_max_rms_px,
    }


def is_valid(P, t, residuals, points2d, K, kept, config: RefineConfig, xp=np) -> Bool[Array, ""]:
    """All of `validity_checks` (the same arguments)."""
    checks = validity_checks(P, t, residuals, points2d, K, kept, config, xp)
    out = checks["finite"]
    for name in CHECKS[1:]:
        out = out & checks[name]
    return out
