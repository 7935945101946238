"""The training state (params, BN statistics, optimiser state, step, and optionally a moving
average of the weights) and the optimiser."""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxpose.train.config import TrainConfig


class TrainState(struct.PyTreeNode):
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    apply_fn: Callable = struct.field(pytree_node=False)
    tx: optax.GradientTransformation = struct.field(pytree_node=False)
    # {"params", "batch_stats"} averaged over the steps (train.ema_decay; the training loop
    # moves it), or None.
    ema: Any = None

    @classmethod
    def create(
        cls, apply_fn: Callable, variables: dict, tx: optax.GradientTransformation, ema_decay: float = 0.0
    ) -> "TrainState":
        params = variables["params"]
        batch_stats = variables.get("batch_stats", {})
        return cls(
            step=jnp.zeros((), jnp.int32),
            params=params,
            batch_stats=batch_stats,
            opt_state=tx.init(params),
            apply_fn=apply_fn,
            tx=tx,
            ema={"params": params, "batch_stats": batch_stats} if ema_decay else None,
        )

    @property
    def variables(self) -> dict:
        """The variables the net predicts with: the moving average where the run keeps one."""
        if self.ema is not None:
            return self.ema
        return {"params": self.params, "batch_stats": self.batch_stats}

    def apply_gradients(self, grads: Any, batch_stats: Any) -> "TrainState":
        """One optimiser step. The moving average is moved by the training loop, in a program
        of its own (``ema_update``): inside the step XLA could fuse the two and round the
        training weights otherwise than a run without the average."""
        updates, opt_state = self.tx.update(grads, self.opt_state, self.params)
        return self.replace(
            step=self.step + 1,
            params=optax.apply_updates(self.params, updates),
            batch_stats=batch_stats,
            opt_state=opt_state,
        )

    def with_predicting_batch_stats(self, batch_stats: Any) -> "TrainState":
        """These BN statistics for the variables the net predicts with (precise BN)."""
        if self.ema is not None:
            return self.replace(ema={**self.ema, "batch_stats": batch_stats})
        return self.replace(batch_stats=batch_stats)

    def checkpoint_tree(self) -> dict:
        """What is saved: everything but the functions (the average only where it is kept, so a
        run without one saves the tree it always did)."""
        tree = {"step": self.step, "params": self.params, "batch_stats": self.batch_stats, "opt_state": self.opt_state}
        if self.ema is not None:
            tree["ema"] = self.ema
        return tree

    def with_checkpoint_tree(self, tree: dict) -> "TrainState":
        return self.replace(**tree)


def ema_decay_at(decay: float, step: jax.Array) -> jax.Array:
    """The average's decay after ``step`` updates: ``decay``, but at most (1 + step) / (10 +
    step), so the first steps do not leave the initial weights in it for ~1 / (1 - decay) steps."""
    step = jnp.asarray(step, jnp.float32)
    return jnp.minimum(jnp.float32(decay), (1 + step) / (10 + step))


def ema_update(average: Any, latest: Any, decay: float, step: jax.Array) -> Any:
    """``average`` moved toward ``latest``: d average + (1 - d) latest, d = ema_decay_at(step)."""
    d = ema_decay_at(decay, step)
    return jax.tree.map(lambda a, x: (d * a + (1 - d) * x).astype(a.dtype), average, latest)


def _boundaries(cfg: TrainConfig, steps_per_epoch: int) -> tuple[int, ...]:
    return tuple(int(e * steps_per_epoch) for e in cfg.lr_step_epochs)


@functools.lru_cache(maxsize=32)
def _schedule(
    kind: str, lr: float, boundaries: tuple[int, ...], factor: float, warmup: int, total: int
) -> optax.Schedule:
    if kind == "cosine":
        # warmup_cosine_decay_schedule counts its decay steps from 0, warm-up included.
        return optax.warmup_cosine_decay_schedule(0.0, lr, warmup, max(total, warmup + 1))
    # join_schedules restarts the step count at the warm-up's end: shift the boundaries by it
    # (drops inside the warm-up all apply at its end).
    shifted: dict[int, float] = {}
    for b in (max(b - warmup, 0) for b in boundaries):
        shifted[b] = shifted.get(b, 1.0) * factor
    steps = optax.piecewise_constant_schedule(lr, shifted)
    if not warmup:
        return steps
    return optax.join_schedules([optax.linear_schedule(0.0, lr, warmup), steps], [warmup])


def _schedule_args(cfg: TrainConfig, steps_per_epoch: int) -> tuple:
    warmup = int(round(cfg.warmup_epochs * steps_per_epoch))
    return (cfg.lr_schedule, cfg.lr, _boundaries(cfg, steps_per_epoch), cfg.lr_factor, warmup, cfg.epochs * steps_per_epoch)


def lr_schedule(cfg: TrainConfig, steps_per_epoch: int) -> optax.Schedule:
    """``step``: lr, multiplied by ``lr_factor`` at each epoch of ``lr_step_epochs`` (the paper:
    120, 170). ``cosine``: a half cosine from lr to 0 over the run. Both after a linear warm-up
    from 0 over ``warmup_epochs``."""
    return _schedule(*_schedule_args(cfg, steps_per_epoch))


@functools.lru_cache(maxsize=32)
def _adam(*schedule_args) -> optax.GradientTransformation:
    return optax.adam(_schedule(*schedule_args))


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """Adam on ``lr_schedule``. Cached: the optimiser is static in the jitted step, so an
    equal one lets a second run of the same settings reuse the compiled step."""
    return _adam(*_schedule_args(cfg, steps_per_epoch))
