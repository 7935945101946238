"""Ensembles (paper §4.2: of the fold models): the models' heatmaps averaged in one jitted call."""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


def stack_variables(variables: Sequence[dict]) -> dict:
    """Per-fold variables -> one tree with a leading model axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *variables)


def ensemble_heatmaps(
    model: nn.Module,
    stacked: dict,
    images: Float[Array, "b h w c"],
    to_maps: Callable[[Array], Array] = lambda out: out,
) -> Float[Array, "b ho wo k"]:
    """The mean over the stacked models of ``to_maps`` of each one's output (the heatmaps
    of a net whose raw output is not one, e.g. a spatial-softmax net's logits).

    The models run one after the other (``lax.map``), not vmapped: on XLA's CPU backend a
    vmap over the kernels becomes grouped convolutions, 5x the time of two nets in turn
    (docs/results.md, "2026-12-24 00:25")."""
    per_model = jax.lax.map(lambda v: to_maps(model.apply(v, images, train=False)), stacked)
    return per_model.mean(axis=0)
