"""A pose's translation fitted to a box, its rotation kept: the fallback for untrusted poses.

A pose that its landmarks do not support (``valid`` False: too few inliers, or a large
residual) can still sit far from where the satellite is: on four points SA-LMPE may slide it
along the line of sight to two or three times the true distance. The box of the predicted
landmarks holds the satellite's extent and place even where they are mixed up, and at a
given attitude the model's projected box fixes the translation. So the translation is
chosen such that the box of the projected model (grown by the ground truth's margin) matches
the target box on its sides inside the frame (the others are the frame's): damped
Gauss-Newton on the side residuals, in (t_x / t_z, t_y / t_z, log t_z). The fallback
(``box_fallback``) takes a fit only where it brings the pose nearer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxpose.geometry import Camera, box_iou, project
from jaxpose.landmarks import landmark_boxes

# Gauss-Newton steps and their damping (relative to the Gauss-Newton matrix's diagonal):
# from the refined pose, a few steps reach the fit (the residuals are piecewise linear in
# the image-plane offsets and nearly so in log depth).
STEPS = 12
DAMPING = 1e-3
# A side of the target box within this many pixels of the frame is the frame's, not the satellite's.
FRAME_PX = 1.0


def _translation(x: Float[Array, "3"]) -> Float[Array, "3"]:
    z = jnp.exp(x[2])
    return jnp.stack([x[0] * z, x[1] * z, z])


def _free_sides(box: Float[Array, "4"], camera: Camera) -> Bool[Array, "4"]:
    """The sides inside the frame (a box's side may be cut at either border)."""
    limit = jnp.array([camera.width - 0.5, camera.height - 0.5] * 2)
    return (box > -0.5 + FRAME_PX) & (box < limit - FRAME_PX)


def _fit_one(q, t, points3d, box, camera: Camera, margin: float):
    free = _free_sides(box, camera)

    def residual(x):
        # Unclipped: a side of the model's box that strays past the frame keeps its gradient.
        own = landmark_boxes(project(q, _translation(x), points3d, camera)[None], camera, margin, clip=False)[0]
        return jnp.where(free, own - box, 0.0)

    def step(_, x):
        r, J = residual(x), jax.jacfwd(residual)(x)
        A = J.T @ J
        A = A + DAMPING * jnp.diag(jnp.diag(A)) + 1e-12 * jnp.eye(3)
        return x - jnp.linalg.solve(A, J.T @ r)

    x0 = jnp.stack([t[0] / t[2], t[1] / t[2], jnp.log(t[2])])
    x = jax.lax.fori_loop(0, STEPS, step, x0)
    fitted = _translation(x)
    # Three free sides fix the three unknowns; with fewer (a satellite that fills the frame)
    # the box says too little, and a non-finite fit (a degenerate start) changes nothing.
    ok = (jnp.sum(free) >= 3) & jnp.all(jnp.isfinite(fitted)) & (t[2] > 0)
    return jnp.where(ok, fitted, t), ok


@jax.jit
def fit_translation_to_box(
    q: Float[Array, "b 4"],
    t: Float[Array, "b 3"],
    points3d: Float[Array, "n 3"],
    boxes: Float[Array, "b 4"],
    camera: Camera,
    margin: float,
) -> tuple[Float[Array, "b 3"], Bool[Array, "b"]]:
    """(t, fitted): each pose's translation such that its projected model's box matches
    ``boxes`` (u0, v0, u1, v1, pixels; the landmarks' box grown by ``margin``) on the sides
    not at the frame, the rotation ``q`` kept; ``fitted`` False where the box cannot fix it
    (fewer than three free sides, or the pose behind the camera): t is returned unchanged."""
    return jax.vmap(_fit_one, in_axes=(0, 0, None, 0, None, None))(q, t, points3d, boxes, camera, margin)


def box_fallback(
    q: Float[np.ndarray, "b 4"],
    t: Float[np.ndarray, "b 3"],
    valid: Bool[np.ndarray, "b"],
    points3d: Float[np.ndarray, "n 3"],
    uv: Float[np.ndarray, "b n 2"],
    camera: Camera,
    margin: float,
    iou_below: float,
) -> tuple[Float[np.ndarray, "b 3"], Bool[np.ndarray, "b"]]:
    """(t, fitted): ``pose.box_fallback_iou``. Where a pose is not ``valid`` and its projected
    model box has an IoU below ``iou_below`` with the box of the predicted landmarks ``uv``
    (NaN points left out; both boxes grown by ``margin``), the translation fitted to that box
    at the pose's rotation if it is nearer the camera; elsewhere ``t``. ``iou_below`` 0:
    nothing changes.

    Nearer only: the failure the fit mends is a pose slid away along the line of sight, and
    the landmarks' box errs the other way, too small where they collapse onto one part of
    a close satellite, so a fit that moves a pose away mostly moves a right one wrong. On three
    runs' held-out folds (docs/results.md, "2026-12-18 18:40") the fits that moved poses
    away raised their summed S_T from 7.4 to 11.7; those that brought them nearer lowered it
    from 18.9 to 15.1."""
    t = np.asarray(t, np.float64)
    if not iou_below:
        return t, np.zeros(len(t), bool)
    fitted_t, fitted, iou = _fit_to_landmarks(jnp.asarray(q), jnp.asarray(t), jnp.asarray(points3d), jnp.asarray(uv),
                                              camera, margin)
    fitted_t = np.asarray(fitted_t)
    use = ~np.asarray(valid) & (np.asarray(iou) < iou_below) & np.asarray(fitted) & (fitted_t[:, 2] < t[:, 2])
    return np.where(use[:, None], fitted_t, t), use


@jax.jit
def _fit_to_landmarks(q, t, points3d, uv, camera: Camera, margin):
    """(fitted t, fitted, IoU of each pose's model box with its landmarks' box)."""
    # A NaN point takes its image's mean point, which moves neither side of the box.
    uv = jnp.where(jnp.isfinite(uv), uv, jnp.nanmean(uv, axis=1, keepdims=True))
    target = landmark_boxes(uv, camera, margin)
    X = jnp.broadcast_to(points3d, (q.shape[0],) + points3d.shape)
    own = landmark_boxes(project(q, t, X, camera), camera, margin)
    fitted_t, fitted = fit_translation_to_box(q, t, points3d, target, camera, margin)
    return fitted_t, fitted, box_iou(own, target)
