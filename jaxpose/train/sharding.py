"""Data parallelism: a Mesh over every device (of every host), the batch split on its axis.

Parameters are replicated; jit partitions the step, so batch-norm statistics and the loss
are over the global batch and the result equals one device's. Under
``jax.distributed.initialize()`` each host loads its own slice of the global batch and
``jax.make_array_from_process_local_data`` assembles the global array.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (BATCH_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def check_batch_size(global_batch: int, mesh: Mesh) -> None:
    if global_batch % mesh.size or global_batch % jax.process_count():
        raise ValueError(
            f"train.batch_size {global_batch} must divide by the {mesh.size} devices and {jax.process_count()} hosts"
        )


def local_slice(global_batch: int) -> slice:
    """This host's rows of the global batch."""
    per = global_batch // jax.process_count()
    return slice(jax.process_index() * per, (jax.process_index() + 1) * per)


def put_batch(local: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    sharding = batch_sharding(mesh)
    return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in local.items()}


def put_replicated(tree: Any, mesh: Mesh) -> Any:
    """``tree`` (the same values in every process) on every device of ``mesh``."""
    sharding = replicated(mesh)
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)
    # device_put cannot reach other processes' devices: each process supplies its (full) copy.
    return jax.tree.map(lambda x: _replicate_across_processes(x, sharding), tree)


def _replicate_across_processes(x: Any, sharding: NamedSharding) -> jax.Array:
    if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
        data = jax.make_array_from_process_local_data(sharding, np.asarray(jax.random.key_data(x)))
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    return jax.make_array_from_process_local_data(sharding, np.asarray(x))


def to_local(tree: Any) -> Any:
    """Replicated arrays spanning several processes as this process's copy (on one local
    device), for work each process does alone (prediction); other arrays unchanged."""
    return jax.tree.map(lambda a: a if a.is_fully_addressable else a.addressable_data(0), tree)
