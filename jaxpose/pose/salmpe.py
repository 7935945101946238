"""SA-LMPE (paper Algorithm 1): LMPE rounds with a cooling Huber scale and outlier removal.

One jit-compiled function: the rounds are a ``lax.scan`` and the batch a ``vmap``, so a
whole fold is one call. Each round solves LMPE(H_t, T_t, delta), then keeps the points
with raw residual r_i(T_{t+1}) <= eps (with the confidence gate: drops a point only if it
is also below ``gate_confidence``), then cools delta and eps. A removal that would leave
fewer than 4 points is not made (the pose would no longer be determined). H_t is held as a
weight per point, 0 or 1; with ``mask_softness_px`` > 0 a smooth step in [0, 1] instead
(a point is an inlier while its weight is >= 1/2).

Each round's LM is bounded by ``max_lm_steps``; the final round first runs Newton steps
with the robust loss's curvature (`lmpe.polish`, at most ``polish_steps``) to LM's
tolerance, so that its LM converges (``lm_converged``) and the implicit adjoint, which
differentiates its optimality condition, is exact.

Degenerate images (fewer than 4 usable points, or all of them (nearly) coincident or
collinear, non-finite inputs, every usable point behind the camera at the initial pose)
return their initial pose with valid=False and lm_converged=False. They still run, on a
well-posed stand-in problem, so that no NaN reaches their outputs or the gradients with
respect to the landmarks and K that the batch shares. Every other image gets its refined
pose and ``valid`` by the criteria of jaxpose.pose.validity; a refined pose beyond the
image's ``depth_range`` (what its box allows) is moved along its ray onto the nearer bound,
with valid=False.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import (
    camera_to_pixels,
    quat_normalize,
    quat_to_rotmat,
    rotmat_to_quat,
    transform,
)
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.correspondences import Correspondences
from jaxpose.pose.validity import image_spread_px, is_valid
from jaxpose.pose.lmpe import (
    MIN_DEPTH,
    Problem,
    huber_scale,
    pose_std,
    reprojection,
    solve_round,
)

MIN_POINTS = 4


class Schedule(NamedTuple):
    """The cooling schedule as arrays, so that the refinement can be differentiated
    with respect to it (e.g. ``delta_min``, the final round's Huber scale)."""

    delta0: Float[Array, ""]
    eps0: Float[Array, ""]
    delta_min: Float[Array, ""]
    eps_min: Float[Array, ""]
    lambda_delta: Float[Array, ""]
    lambda_eps: Float[Array, ""]

    @classmethod
    def from_config(cls, config: RefineConfig) -> Schedule:
        return cls(*(jnp.asarray(getattr(config, f), _dtype(config)) for f in cls._fields))


class SALMPEResult(NamedTuple):
    q: Float[Array, "batch 4"]  # scalar-first body -> camera
    t: Float[Array, "batch 3"]  # metres
    inliers: Bool[Array, "batch n"]  # H_tmax
    # The pose is usable: RefineConfig's valid_* criteria (jaxpose.pose.validity) hold.
    valid: Bool[Array, " batch"]
    # The final round's LM met its tolerance (the implicit adjoint's premise); False for an
    # image that was not solved. This was ``converged``: renamed, as it says nothing of validity.
    lm_converged: Bool[Array, " batch"]
    num_steps: Int[Array, " batch"]  # LM steps over all rounds
    # T_1 .. T_tmax, the rounds' solutions (t above may differ: moved into corr.depth_range);
    # with the implicit adjoint and the hard mask, those before T_tmax are not differentiated
    round_q: Float[Array, "batch rounds 4"]
    round_t: Float[Array, "batch rounds 3"]
    round_inliers: Bool[Array, "batch rounds n"]  # H_1 .. H_tmax
    pose_std: Float[Array, "batch 6"]  # rotation (deg, camera axes), translation (m); inf if unknown


def _dtype(config: RefineConfig):
    if config.dtype == "float64" and not jax.config.jax_enable_x64:
        raise JaxposeInputError(
            "pose.dtype is float64 but JAX runs in float32: set jax.config.update('jax_enable_x64', True) "
            "or pose.dtype=float32"
        )
    return jnp.dtype(config.dtype)


def _all_finite(x, axis=-1):
    return jnp.all(jnp.isfinite(x), axis=axis)


def _cool(schedule: Schedule, delta, eps):
    """One round's cooling of the Huber scale and the outlier threshold."""
    return jnp.maximum(schedule.delta_min, schedule.lambda_delta * delta), jnp.maximum(schedule.eps_min, schedule.lambda_eps * eps)


def _keep_weights(keep, r, eps, droppable, softness: float):
    """H_t+1 as weights: ``keep`` times whether each residual r_i is within eps (a C^1 step
    of half-width ``softness`` px, or the hard test at 0); ``keep`` unchanged if that would
    leave fewer than MIN_POINTS points."""
    s = jnp.sum(r * r, axis=-1)
    if softness == 0:
        stay = (s <= eps * eps).astype(keep.dtype)
    else:
        # ||r|| with a finite gradient at r = 0.
        norm = jnp.where(s > 0, jnp.sqrt(jnp.where(s > 0, s, 1.0)), 0.0)
        x = jnp.clip((eps + softness - norm) / (2 * softness), 0.0, 1.0)
        stay = x * x * (3 - 2 * x)
    new = keep * jnp.where(droppable, stay, 1.0)
    return jnp.where(jnp.sum(new > 0) >= MIN_POINTS, new, keep)


def _salmpe_one(corr: Correspondences, schedule: Schedule, config: RefineConfig):
    """One image's refinement: ``corr``'s per-image fields are that image's rows."""
    points2d, points3d, K, dist = corr.points2d, corr.points3d, corr.K, corr.dist
    q0, t0, confidence = corr.q0, corr.t0, corr.confidence
    ok2d, ok3d = _all_finite(points2d), _all_finite(points3d)
    z = jnp.where(ok2d[:, None], points2d, 0.0)
    X = jnp.where(ok3d[:, None], points3d, 0.0)
    conf = jnp.where(jnp.isfinite(confidence), confidence, 0.0)

    init_ok = _all_finite(q0) & _all_finite(t0) & (jnp.sum(jnp.where(jnp.isfinite(q0), q0, 0.0) ** 2) > 0)
    q_init = jnp.where(init_ok, quat_normalize(jnp.where(init_ok, q0, 1.0)), jnp.array([1.0, 0, 0, 0], q0.dtype))
    t_init = jnp.where(init_ok, t0, 0.0)
    R_init = quat_to_rotmat(q_init)
    kept0 = ok2d & ok3d & jnp.isfinite(confidence) & (transform(R_init, t_init, X)[:, 2] > MIN_DEPTH)
    # An image whose problem has no isolated minimum (too few points, or all coincident or
    # collinear) is not solved: its implicit adjoint would divide by a singular matrix.
    spread = jax.lax.stop_gradient(image_spread_px(z, kept0, jnp))
    solvable = init_ok & (jnp.sum(kept0) >= MIN_POINTS) & (spread >= config.valid_min_spread_px)

    # Stand-in for an unsolvable image: the landmarks seen noiselessly from straight ahead.
    t_stand = jnp.zeros(3, X.dtype).at[2].set(1.0 + 2.0 * jnp.max(jnp.abs(X)))
    z_stand = jax.lax.stop_gradient(camera_to_pixels(X + t_stand, K, dist))
    z = jnp.where(solvable, z, z_stand)
    R_start = jnp.where(solvable, R_init, jnp.eye(3, dtype=X.dtype))
    t_start = jnp.where(solvable, t_init, t_stand)
    kept_start = jnp.where(solvable, kept0, ok3d)
    base_weight = conf if config.confidence_weighting else jnp.ones_like(conf)
    droppable = conf < config.gate_confidence if config.confidence_gate else jnp.ones_like(kept0)

    def round_(data, carry, final: bool | Bool[Array, ""]):
        z, X, K, dist, base_weight, schedule = data
        R, t, keep, delta, eps = carry
        problem = Problem(z, X, K, dist, base_weight * keep)
        R, t, ok, steps = solve_round(R, t, problem, huber_scale(delta, config), config, polished=final)
        r, _ = reprojection(R, t, problem)
        keep = _keep_weights(keep, r, eps, droppable, config.mask_softness_px)
        return (R, t, keep, *_cool(schedule, delta, eps)), (R, t, keep, ok, steps)

    # With the implicit adjoint and the hard mask the rounds before the last carry no
    # derivative: the final round's minimiser does not depend on where its LM starts, and the
    # hard mask is piecewise constant. Their scan then runs on stop-gradient inputs, so that
    # a derivative does not linearise and transpose it (about half the trace and compile of
    # SA-LMPE's derivative, 4.5x its backward pass at 256 images; docs/results.md,
    # "2026-12-18 10:45"); only the Huber scale and outlier threshold they hand on stay
    # functions of the schedule. Their poses (round_q, round_t before the last) are then
    # values only. The schedule rides in ``data``, not in round_'s closure: closed over, its
    # tangent reached the detached scan and linearised it again (the implicit-adjoint
    # derivative with respect to delta_min at -O0: compile 13.6 -> 6.3 s; "2026-12-18 13:15").
    # The final round is polished to LM's tolerance: the optimum whose optimality condition
    # the implicit adjoint differentiates.
    data = (z, X, K, dist, base_weight, schedule)
    carry = (R_start, t_start, kept_start.astype(X.dtype), schedule.delta0, schedule.eps0)
    if config.adjoint == "implicit" and config.mask_softness_px == 0:
        values, carry = jax.lax.stop_gradient((data, carry))
        carry, early = jax.lax.scan(lambda c, _: round_(values, c, False), carry, length=config.t_max - 1)
        cooled = jax.lax.fori_loop(0, config.t_max - 1, lambda _, c: _cool(schedule, *c), (schedule.delta0, schedule.eps0))
        (R, t, keep, _, _), last = round_(data, (*carry[:3], *cooled), True)
        Rs, ts, keeps, oks, steps = (jnp.concatenate([a, b[None]]) for a, b in zip(early, last))
    else:
        # Every round carries a derivative: one scan over all of them, the last polished
        # under a cond on the round's index, so that a derivative traces and compiles one
        # round's body instead of two (the schedule tuning's gradient: docs/results.md,
        # "2026-12-18 13:15").
        final_round = config.t_max - 1
        (R, t, keep, _, _), (Rs, ts, keeps, oks, steps) = jax.lax.scan(
            lambda c, k: round_(data, c, k == final_round), carry, jnp.arange(config.t_max)
        )

    q = rotmat_to_quat(R)
    # A solve that ran off beyond the plausible depths (a handful of kept points, mostly
    # mixed up, pulled the model towards a point far away: 8e7 m seen) is no estimate: the
    # initial pose is returned, flagged.
    depth_ok = (t[2] >= config.valid_min_depth_m) & (t[2] <= config.valid_max_depth_m)
    good = solvable & _all_finite(q) & _all_finite(t) & jax.lax.stop_gradient(depth_ok)
    # A solve beyond the depths the image's box allows (corr.depth_range) followed landmarks
    # that crowd into part of the satellite or onto another object (a pose at 208 m for a
    # satellite at 3.4 m seen, from an image where RANSAC had found no consensus). Its pose is
    # moved along its ray onto the nearer bound: the same rotation and image position of the
    # body origin, at a distance the box allows. Flagged invalid (not an LM solution).
    lo, hi = corr.depth_range[0], corr.depth_range[1]
    in_range = jax.lax.stop_gradient((t[2] >= lo) & (t[2] <= hi))
    stays = in_range | ~depth_ok  # (a solve off the plausible depths gets the initial pose, below)
    t = jnp.where(stays, t, t * (jnp.clip(t[2], lo, hi) / jnp.where(stays, 1.0, t[2])))
    kept = (keep >= 0.5) & good
    final = Problem(z, X, K, dist, kept.astype(X.dtype))
    r, _ = reprojection(R, t, final)
    # Flags only: nothing is differentiated through the criteria (eigvalsh's derivative is
    # not finite at repeated eigenvalues).
    geometry = jax.lax.stop_gradient((transform(R, t, X), t, r, z, K))
    usable = is_valid(*geometry, kept, config, jnp)
    std = pose_std(R, t, final)
    return SALMPEResult(
        q=jnp.where(good, q, q_init),
        t=jnp.where(good, t, t_init),
        inliers=kept,
        valid=jax.lax.stop_gradient(good & usable & in_range),
        lm_converged=good & oks[-1],
        num_steps=jnp.sum(steps),
        round_q=jnp.where(good, rotmat_to_quat(Rs), q_init),
        round_t=jnp.where(good, ts, t_init),
        round_inliers=(keeps >= 0.5) & good,
        pose_std=jnp.where(good & in_range, std, jnp.inf),
    )


@functools.partial(jax.jit, static_argnames=("config",))
def salmpe_jit(corr: Correspondences, schedule: Schedule, *, config: RefineConfig) -> SALMPEResult:
    """`salmpe` with the schedule given; for ahead-of-time compilation (``salmpe_jit.lower``)."""
    dtype = _dtype(config)
    schedule = jax.tree.map(lambda a: jnp.asarray(a, dtype), schedule)
    one = functools.partial(_salmpe_one, schedule=schedule, config=config)
    return jax.vmap(one, in_axes=(corr.batch_axes(),))(corr.astype(dtype))


def salmpe(
    corr: Correspondences, schedule: Schedule | None = None, *, config: RefineConfig = RefineConfig()
) -> SALMPEResult:
    """SA-LMPE of a batch of images sharing the landmarks and the camera (``corr``, from
    `Correspondences.create`), from their initial poses. ``schedule`` defaults to the
    config's. Computes in ``config.dtype``, in one jit-compiled call. Differentiable with
    respect to every float field of ``corr`` and the schedule (``config.adjoint``).
    """
    # Cast before the jit, not in it: float32 landmarks (a net's) then reuse the compilation
    # float64 ones made.
    corr = corr.astype(_dtype(config))
    return salmpe_jit(corr, Schedule.from_config(config) if schedule is None else schedule, config=config)
