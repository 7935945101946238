"""The SA-LMPE schedule tuned by gradient descent on a set of images' mean KPEC score.

The parameters are delta0, eps0, lambda_delta and lambda_eps (delta_min and eps_min stay
the config's), optimised as log delta0, log eps0 and logit lambda so that every step stays
in the valid range. The mean S is differentiated through the unrolled refinement (every LM
step of every round) with the smooth outlier mask (``mask_softness_px``): with the hard mask
S is piecewise constant in eps0 and lambda_eps, and with the smooth one the final round's
weights depend on the earlier rounds' poses, which (bounded by ``max_lm_steps``) are not at
an optimum, so the implicit adjoint's premise holds only for the final round. Unrolled, the
gradient is exact whether or not a round converged, so every image counts (none is skipped
for ``lm_converged``: that would change the objective, the mean S over the images).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float
from tqdm import tqdm

from jaxpose.metrics.pose import kpec_score
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.correspondences import Correspondences
from jaxpose.pose.salmpe import Schedule, salmpe_jit

TUNED_FIELDS = ("delta0", "eps0", "lambda_delta", "lambda_eps")


class ScheduleParams(NamedTuple):
    log_delta0: Float[Array, ""]
    log_eps0: Float[Array, ""]
    logit_lambda_delta: Float[Array, ""]
    logit_lambda_eps: Float[Array, ""]


def to_params(s: Schedule) -> ScheduleParams:
    logit = lambda p: jnp.log(p) - jnp.log1p(-jnp.minimum(p, 1 - 1e-6))
    return ScheduleParams(jnp.log(s.delta0), jnp.log(s.eps0), logit(s.lambda_delta), logit(s.lambda_eps))


def to_schedule(p: ScheduleParams, base: Schedule) -> Schedule:
    return base._replace(
        delta0=jnp.exp(p.log_delta0),
        eps0=jnp.exp(p.log_eps0),
        lambda_delta=jax.nn.sigmoid(p.logit_lambda_delta),
        lambda_eps=jax.nn.sigmoid(p.logit_lambda_eps),
    )


def tuning_config(config: RefineConfig, softness_px: float) -> RefineConfig:
    return dataclasses.replace(config, adjoint="unrolled", mask_softness_px=softness_px)


def mean_score(p: ScheduleParams, base: Schedule, corr: Correspondences, q_gt, t_gt, *, config: RefineConfig):
    """Mean S of the poses SA-LMPE refines from ``corr`` with the schedule of ``p``."""
    res = salmpe_jit(corr, to_schedule(p, base), config=config)
    return jnp.mean(kpec_score(q_gt, t_gt, res.q, res.t))


mean_score_and_grad = jax.jit(jax.value_and_grad(mean_score), static_argnames=("config",))


class TuningResult(NamedTuple):
    schedule: dict[str, float]  # the best step's delta0, eps0, lambda_delta, lambda_eps
    history: list[dict]  # per step: S (smooth mask), the schedule and the gradient


def tune_schedule(
    corr: Correspondences,
    q_gt: Float[np.ndarray, "batch 4"],
    t_gt: Float[np.ndarray, "batch 3"],
    *,
    config: RefineConfig,
    steps: int,
    lr: float,
    softness_px: float,
    progress: bool = True,
) -> TuningResult:
    """Adam on the schedule parameters from the config's schedule, on the images of ``corr``
    against their true poses; returns the schedule of the step with the lowest mean S (the
    first, untuned, included) and the history. A non-finite score or gradient is an error
    (naming the step), not a skipped step."""
    cfg = tuning_config(config, softness_px)
    dtype = jnp.dtype(cfg.dtype)
    corr = corr.astype(dtype)
    base = Schedule.from_config(cfg)
    q_gt, t_gt = jnp.asarray(q_gt, dtype), jnp.asarray(t_gt, dtype)
    p = to_params(base)
    opt = optax.adam(lr)
    state = opt.init(p)
    history = []
    for step in tqdm(range(steps + 1), desc="schedule tuning", disable=not progress, unit="step"):
        value, grad = mean_score_and_grad(p, base, corr, q_gt, t_gt, config=cfg)
        schedule = {k: float(v) for k, v in zip(TUNED_FIELDS, (getattr(to_schedule(p, base), f) for f in TUNED_FIELDS))}
        g = np.asarray(jnp.stack(list(grad)))
        if not (np.isfinite(float(value)) and np.all(np.isfinite(g))):
            raise FloatingPointError(f"schedule tuning: non-finite mean S {float(value)} or gradient {g} at step {step}")
        history.append({"step": step, "S": float(value), "schedule": schedule, "grad": g.tolist()})
        if step < steps:  # the last evaluation scores the last update
            updates, state = opt.update(grad, state, p)
            p = optax.apply_updates(p, updates)
    best = min(history, key=lambda h: h["S"])
    return TuningResult(best["schedule"], history)


def schedule_of(values: dict[str, float], config: RefineConfig) -> Schedule:
    """The config's schedule with ``values`` (a TuningResult.schedule) in place."""
    base = Schedule.from_config(config)
    return base._replace(**{k: jnp.asarray(v, base.delta0.dtype) for k, v in values.items()})
