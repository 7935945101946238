"""Derivatives of the refined pose with respect to the 2D landmarks, and what they tell.

``salmpe_vjp`` pulls cotangents of SA-LMPE's (q, t) back to the 2D landmarks through the
config's adjoint. It is one jit-compiled function (the expensive compilation of the
refinement's derivative) shared by the pose loss's gradient (``jaxpose.train.pose_loss``)
and the landmark influences here; callers that keep the batch size fixed (``chunks``) reuse
one compilation.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxpose.pose.config import RefineConfig
from jaxpose.pose.correspondences import Correspondences
from jaxpose.pose.salmpe import Schedule, salmpe_jit


@functools.partial(jax.jit, static_argnames=("config",))
def salmpe_vjp(
    corr: Correspondences, schedule: Schedule, ct_q: Float[Array, "batch 4"], ct_t: Float[Array, "batch 3"], *,
    config: RefineConfig,
) -> Float[Array, "batch n 2"]:
    """sum_b <ct_q_b, dq_b/dz> + <ct_t_b, dt_b/dz> with respect to ``corr.points2d``. Each
    image's pose depends only on its own landmarks, so row b is image b's own pull-back."""

    def pose(z):
        res = salmpe_jit(dataclasses.replace(corr, points2d=z), schedule, config=config)
        return res.q, res.t

    _, pull = jax.vjp(pose, corr.points2d)
    dtype = jnp.dtype(config.dtype)  # the refined pose's
    return pull((ct_q.astype(dtype), ct_t.astype(dtype)))[0]


def chunks(n: int, size: int) -> Iterator[tuple[np.ndarray, int]]:
    """(row indices, how many are real) of ``n`` rows in chunks of exactly ``size``, the last
    padded by repeating its final row, so that every chunk has the shape one compilation was
    made for."""
    for start in range(0, n, size):
        idx = np.arange(start, min(start + size, n))
        yield np.concatenate([idx, np.full(size - len(idx), idx[-1])]), len(idx)


def landmark_influence(corr: Correspondences, *, config: RefineConfig, chunk: int) -> dict[str, np.ndarray]:
    """Per image and landmark of ``corr``, how far the refined pose moves per pixel of that landmark:
    ``rotation`` = ||d angle / d z_i|| (rad/px, the Frobenius norm of 2 (I - q q^T) dq/dz_i,
    the rotation angle's rate), ``translation`` = ||dt/dz_i|| / ||t|| (1/px, S_T's rate);
    both in the units of the score. Also the refined ``q``, ``t``, ``inliers``, ``valid``,
    ``lm_converged``: the influences are the implicit adjoint's, exact only where
    lm_converged (average over those). An outlier has influence 0 (it is masked out of the
    final round)."""
    corr = corr.astype(config.dtype)
    schedule = Schedule.from_config(config)
    fields = ("q", "t", "inliers", "valid", "lm_converged")
    out = {k: [] for k in ("rotation", "translation") + fields}
    for idx, real in chunks(corr.batch, chunk):
        part = corr.take(idx)
        res = jax.tree.map(np.asarray, salmpe_jit(part, schedule, config=config))
        # Rows of the Jacobians: one pull-back per pose coordinate, batched over the images.
        eye_q, eye_t = np.eye(4), np.eye(3)
        zero_q, zero_t = np.zeros((chunk, 4)), np.zeros((chunk, 3))
        Jq = np.stack([np.asarray(salmpe_vjp(part, schedule, np.tile(eye_q[k], (chunk, 1)), zero_t, config=config)) for k in range(4)], 1)
        Jt = np.stack([np.asarray(salmpe_vjp(part, schedule, zero_q, np.tile(eye_t[k], (chunk, 1)), config=config)) for k in range(3)], 1)
        tangent = np.eye(4) - res.q[:, :, None] * res.q[:, None, :]  # d angle = 2 |P dq| for unit q
        d_angle = 2 * np.einsum("bij,bjnc->binc", tangent, Jq)
        norm_t = np.linalg.norm(res.t, axis=1)[:, None]
        # A failed image keeps its initial pose (t may be 0) and has zero derivatives.
        per_t = np.where(norm_t > 0, 1 / np.where(norm_t > 0, norm_t, 1.0), 0.0)
        out["rotation"].append(np.sqrt(np.sum(d_angle**2, axis=(1, 3)))[:real])
        out["translation"].append((np.sqrt(np.sum(Jt**2, axis=(1, 3))) * per_t)[:real])
        for k in fields:
            out[k].append(getattr(res, k)[:real])
    return {k: np.concatenate(v) for k, v in out.items()}
