"""The training state (params, BN statistics, optimiser state, step) and the optimiser."""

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

    @classmethod
    def create(cls, apply_fn: Callable, variables: dict, tx: optax.GradientTransformation) -> "TrainState":
        params = variables["params"]
        return cls(
            step=jnp.zeros((), jnp.int32),
            params=params,
            batch_stats=variables.get("batch_stats", {}),
            opt_state=tx.init(params),
            apply_fn=apply_fn,
            tx=tx,
        )

    @property
    def variables(self) -> dict:
        return {"params": self.params, "batch_stats": self.batch_stats}

    def apply_gradients(self, grads: Any, batch_stats: Any) -> "TrainState":
        updates, opt_state = self.tx.update(grads, self.opt_state, self.params)
        return self.replace(
            step=self.step + 1,
            params=optax.apply_updates(self.params, updates),
            batch_stats=batch_stats,
            opt_state=opt_state,
        )

    def checkpoint_tree(self) -> dict:
        """What is saved: everything but the functions."""
        return {"step": self.step, "params": self.params, "batch_stats": self.batch_stats, "opt_state": self.opt_state}

    def with_checkpoint_tree(self, tree: dict) -> "TrainState":
        return self.replace(**tree)


def _boundaries(cfg: TrainConfig, steps_per_epoch: int) -> tuple[int, ...]:
    return tuple(int(e * steps_per_epoch) for e in cfg.lr_step_epochs)


@functools.lru_cache(maxsize=32)
def _schedule(lr: float, boundaries: tuple[int, ...], factor: float) -> optax.Schedule:
    return optax.piecewise_constant_schedule(lr, {b: factor for b in boundaries})


def lr_schedule(cfg: TrainConfig, steps_per_epoch: int) -> optax.Schedule:
    """lr, multiplied by ``lr_factor`` at each epoch of ``lr_step_epochs`` (the paper: 120, 170)."""
    return _schedule(cfg.lr, _boundaries(cfg, steps_per_epoch), cfg.lr_factor)


@functools.lru_cache(maxsize=32)
def _adam(lr: float, boundaries: tuple[int, ...], factor: float) -> optax.GradientTransformation:
    return optax.adam(_schedule(lr, boundaries, factor))


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """Adam on the step schedule. Cached: the optimiser is static in the jitted step, so an
    equal one lets a second run of the same settings reuse the compiled step."""
    return _adam(cfg.lr, _boundaries(cfg, steps_per_epoch), cfg.lr_factor)
