"""Derivatives of the refined pose with respect to the 2D landmarks, and what they tell.

``salmpe_jacobian`` refines a batch and pulls the seven pose coordinates' unit cotangents
back to the 2D landmarks through the config's adjoint, from one forward pass. It is one
jit-compiled function (the expensive compilation of the refinement's derivative) shared by
the pose loss's gradient (``jaxpose.train.pose_loss``) and the landmark influences here;
callers that keep the batch size fixed (``chunks``) reuse one compilation.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxpose.pose.config import RefineConfig
from jaxpose.pose.correspondences import Correspondences
from jaxpose.pose.salmpe import SALMPEResult, Schedule, salmpe_jit


class PoseJacobian(NamedTuple):
    result: SALMPEResult
    q: Float[Array, "batch 4 n 2"]  # dq_b / dz_b, image b's own landmarks
    t: Float[Array, "batch 3 n 2"]


@functools.partial(jax.jit, static_argnames=("config",))
def salmpe_jacobian(corr: Correspondences, schedule: Schedule, *, config: RefineConfig) -> PoseJacobian:
    """SA-LMPE's result and the Jacobian of each image's (q, t) with respect to its own
    ``corr.points2d``: one forward pass, then one pull-back per pose coordinate (each image's
    pose depends only on its own landmarks, so a cotangent tiled over the batch gives every
    image's row at once)."""

    def pose(z):
        res = salmpe_jit(dataclasses.replace(corr, points2d=z), schedule, config=config)
        return (res.q, res.t), res

    _, pull, res = jax.vjp(pose, corr.points2d, has_aux=True)
    b, dtype = corr.batch, res.q.dtype
    basis = jnp.eye(7, dtype=dtype)
    rows = jax.vmap(lambda e: pull((jnp.tile(e[:4], (b, 1)), jnp.tile(e[4:], (b, 1))))[0])(basis)
    rows = jnp.moveaxis(rows, 0, 1)  # (batch, 7, n, 2)
    return PoseJacobian(res, rows[:, :4], rows[:, 4:])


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
        jac = jax.tree.map(np.asarray, salmpe_jacobian(corr.take(idx), schedule, config=config))
        res, Jq, Jt = jac.result, jac.q, jac.t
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
