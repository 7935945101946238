"""Fine-tuning the landmark net with a pose loss: the KPEC score of SA-LMPE's refined pose.

    loss = w_heatmap * eq. (2) + w_pose * mean_b (S_R + S_T)(SA-LMPE(decode(net(crop_b))), T*_b)

The pose term is differentiated through a soft-argmax decoder and SA-LMPE's adjoint
(``pose.adjoint``, implicit by default); the RANSAC initial pose is fixed (not
differentiated), as it is a discrete choice. One step runs in three parts:

1. ``forward``: the net in training mode (the update's batch statistics and colour jitter)
   decoded to full-image pixels;
2. on the host: RANSAC PnP of those landmarks (OpenCV), then ``pose_loss_and_grad``:
   SA-LMPE and d loss / d landmarks, by `salmpe_jacobian`;
3. ``update``: the net's pull-back of that cotangent plus the heatmap loss's gradient, Adam.

Splitting it keeps RANSAC on the host, and the refinement's derivative one compilation that
every batch (and `landmark_influence`) shares, instead of one inlined into each train step.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float
from tqdm import tqdm

from jaxpose.data.crops import colour_jitter
from jaxpose.geometry import Camera
from jaxpose.heatmaps import decode_to_image, make_decoder, output_maps
from jaxpose.metrics.pose import kpec_score
from jaxpose.pose import Correspondences, RefineConfig, Schedule, ransac_pnp
from jaxpose.pose.sensitivity import salmpe_jacobian
from jaxpose.train.config import AugmentConfig, HeatmapConfig
from jaxpose.train.loader import Loader, SampleFn
from jaxpose.train.loop import TrainingDiverged
from jaxpose.train.state import TrainState
from jaxpose.train.tasks import Task, to_input

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def pose_score(q, t, q_gt, t_gt, weight: Float[Array, " batch"]) -> Float[Array, ""]:
    """Weighted mean of S_R + S_T. Rows of weight 0 (unreadable images, whose labels are
    zeros) are scored against a stand-in pose, so that no NaN reaches the gradient."""
    real = weight > 0
    q_gt = jnp.where(real[:, None], q_gt, IDENTITY)
    t_gt = jnp.where(real[:, None], t_gt, jnp.array([0.0, 0.0, 1.0]))
    total = jnp.sum(weight)
    return jnp.sum(weight * kpec_score(q_gt, t_gt, q, t)) / jnp.where(total > 0, total, 1.0)


_score_and_cotangent = jax.jit(jax.value_and_grad(pose_score, argnums=(0, 1)))


def pose_loss_and_grad(
    corr: Correspondences,
    q_gt: Float[np.ndarray, "batch 4"],
    t_gt: Float[np.ndarray, "batch 3"],
    weight: Float[np.ndarray, " batch"],
    config: RefineConfig,
) -> tuple[float, np.ndarray]:
    """(mean S of the poses SA-LMPE refines from ``corr`` (its initial poses fixed), its
    gradient with respect to ``corr.points2d``). Images whose final round did not converge
    (``lm_converged`` False: the implicit adjoint's gradient would be wrong) count in the loss,
    not in the gradient. Computed in ``config.dtype`` (inputs are cast first, so that float32
    landmarks from the net reuse the float64 compilation)."""
    dtype = jnp.dtype(config.dtype)
    corr = corr.astype(dtype)
    q_gt, t_gt, weight = (np.asarray(a, dtype) for a in (q_gt, t_gt, weight))
    schedule = Schedule.from_config(config)
    jac = salmpe_jacobian(corr, schedule, config=config)
    loss, (ct_q, ct_t) = _score_and_cotangent(jac.result.q, jac.result.t, q_gt, t_gt, weight)
    # The implicit adjoint is exact only where the final round converged: the other images
    # count in the loss but add nothing to its gradient.
    converged = np.asarray(jac.result.lm_converged)[:, None]
    ct_q, ct_t = np.where(converged, ct_q, 0.0), np.where(converged, ct_t, 0.0)
    grad = np.einsum("bk,bknc->bnc", ct_q, np.asarray(jac.q)) + np.einsum("bk,bknc->bnc", ct_t, np.asarray(jac.t))
    return float(loss), grad


def with_pose(sample: SampleFn, q: np.ndarray, t: np.ndarray) -> SampleFn:
    """``sample`` with the image's ground-truth pose added (``q``, ``t``)."""

    def posed(i: int, rng):
        return {**sample(i, rng), "q": q[i].astype(np.float64), "t": t[i].astype(np.float64)}

    return posed


class FinetuneFns(NamedTuple):
    forward: Callable  # jit(state, batch, key) -> (uv (B, N, 2) full-image px, confidence, heatmap loss)
    update: Callable  # jit(state, batch, key, uv_cotangent, weights (2,)) -> (state, heatmap loss)


def finetune_fns(task: Task, hm: HeatmapConfig, decoder: str, augment: AugmentConfig) -> FinetuneFns:
    """The jitted parts 1 and 3 of a step (module docstring) for ``task``'s net, decoding with
    ``decoder`` (a differentiable one for the pose term)."""
    return _finetune_fns(task.model, task.input_size, task.loss, decoder, hm, augment)


@functools.lru_cache(maxsize=8)
def _finetune_fns(model: nn.Module, input_size: int, heatmap_loss, decoder: str, hm: HeatmapConfig,
                  augment: AugmentConfig) -> FinetuneFns:
    decode = make_decoder(decoder, beta=hm.beta, radius=hm.radius)

    def outputs(params, state: TrainState, batch: dict, key):
        # As the training step: the same colour jitter from (key, step), BN in training mode.
        key = jax.random.fold_in(key, state.step)
        images = colour_jitter(key, to_input(batch["image"]), augment.brightness, augment.contrast)
        variables = {"params": params, "batch_stats": state.batch_stats}
        out, updates = model.apply(variables, images, train=True, mutable=["batch_stats"])
        uv, conf = decode_to_image(decode, output_maps(out, hm.loss, hm.sigma), batch["affine"], input_size)
        return (heatmap_loss(out, batch), uv), (conf, updates["batch_stats"])

    def forward(state, batch, key):
        (loss, uv), (conf, _) = outputs(state.params, state, batch, key)
        return uv, conf, loss

    def update(state, batch, key, uv_cotangent, weights):
        (loss, uv), pull, (_, batch_stats) = jax.vjp(lambda p: outputs(p, state, batch, key), state.params, has_aux=True)
        (grads,) = pull((weights[0].astype(loss.dtype), (weights[1] * uv_cotangent).astype(uv.dtype)))
        return state.apply_gradients(grads, batch_stats), loss

    return FinetuneFns(jax.jit(forward), jax.jit(update))


class FinetuneResult(NamedTuple):
    variables: dict
    history: list[dict]  # per step: heatmap loss, pose loss (None when not computed)


def finetune(
    task: Task,
    variables: dict,
    pose_sample: SampleFn,
    indices: np.ndarray,
    points3d: np.ndarray,
    camera: Camera,
    *,
    hm: HeatmapConfig,
    decoder: str,
    pose_config: RefineConfig,
    steps: int,
    lr: float,
    batch_size: int,
    heatmap_weight: float,
    pose_weight: float,
    seed: int = 0,
    workers: int = 2,
    normalise: bool = False,
    progress: bool = True,
    desc: str = "finetune",
) -> FinetuneResult:
    """``steps`` Adam steps (learning rate ``lr``) from ``variables`` on batches of ``indices``
    (``pose_sample``: a `with_pose` sample function) of the weighted loss (module docstring).
    With ``normalise`` each term is divided by its value on the first batch, so that the
    weights compare relative changes. The pose term is skipped when its weight is 0.
    A non-finite loss or gradient stops with TrainingDiverged."""
    state = TrainState.create(task.model.apply, variables, optax.adam(lr))
    fns = finetune_fns(task, hm, decoder, task.augment)
    key = jax.random.key(seed)
    loader = Loader(pose_sample, indices, batch_size, seed, workers=workers)
    history, scale = [], None
    bar = tqdm(total=steps, desc=desc, disable=not progress, unit="step")
    for batch in loader.iterate(0, steps):
        arrays = batch.arrays
        pose_loss, cotangent = None, np.zeros(arrays["uv"].shape, np.float32)
        if pose_weight:
            uv, conf, hm_loss = (np.asarray(a) for a in fns.forward(state, arrays, key))
            init = ransac_pnp(uv, points3d, camera.K, camera.dist, conf, pose_config)
            corr = Correspondences.create(init.refinement_points(pose_config), points3d, camera, init.q, init.t, conf)
            pose_loss, cotangent = pose_loss_and_grad(corr, arrays["q"], arrays["t"], arrays["valid"], pose_config)
            if scale is None:
                scale = (float(hm_loss), pose_loss) if normalise else (1.0, 1.0)
        elif scale is None:
            scale = (1.0, 1.0)
        weights = jnp.asarray([heatmap_weight / max(scale[0], 1e-30), pose_weight / max(scale[1], 1e-30)], jnp.float32)
        state, hm_loss = fns.update(state, arrays, key, jnp.asarray(cotangent, jnp.float32), weights)
        hm_loss = float(hm_loss)
        if not (np.isfinite(hm_loss) and np.all(np.isfinite(cotangent)) and (pose_loss is None or np.isfinite(pose_loss))):
            raise TrainingDiverged(f"{desc}: non-finite loss or pose gradient at step {batch.step + 1}")
        history.append({"step": batch.step + 1, "heatmap_loss": hm_loss, "pose_loss": pose_loss})
        bar.update(1)
        bar.set_postfix(heatmap=f"{hm_loss:.3g}", **({} if pose_loss is None else {"pose": f"{pose_loss:.3g}"}))
    bar.close()
    return FinetuneResult(state.variables, history)
