"""SA-LMPE over a mesh of local devices: the batch split on its axis, one `salmpe_jit` per device.

A thin wrapper: `salmpe_jit` compiled with its per-image inputs and outputs split over the
mesh and the shared ones replicated; XLA partitions the vmapped refinement, whose images are
independent (vmapped LM loops stop per image), so each image's result is the one-device one.
A batch that does not divide by the device count is padded with copies of its last image,
whose results are dropped. (``shard_map`` would spare the loops' cross-device "any image
left?" reductions, but lineax's structure checks reject its varying-axis shapes.)

On a CPU the devices are ``--xla_force_host_platform_device_count`` host devices (set before
JAX starts; `host_device_flag`); they share one thread pool.
"""

from __future__ import annotations

import functools
import os
from typing import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxpose.errors import JaxposeInputError
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.correspondences import Correspondences
from jaxpose.pose.salmpe import SALMPEResult, Schedule, _dtype, salmpe_jit

AXIS = "batch"
_HOST_DEVICES = "--xla_force_host_platform_device_count"


def host_device_flag(n: int) -> None:
    """Ask for ``n`` CPU devices (XLA_FLAGS), unless the flag is already set. Only takes effect
    before JAX's backend starts; accelerators are unaffected."""
    flags = os.environ.get("XLA_FLAGS", "")
    if n > 1 and _HOST_DEVICES not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_HOST_DEVICES}={n}".strip()


def refine_mesh(devices: int | Sequence[jax.Device]) -> Mesh:
    """A 1-D mesh over the first ``devices`` local devices (or the given ones)."""
    if isinstance(devices, int):
        local = jax.local_devices()
        if not 1 <= devices <= len(local):
            raise JaxposeInputError(
                f"--devices {devices}: this process has {len(local)} {local[0].platform} device(s); on a CPU "
                f"start with XLA_FLAGS={_HOST_DEVICES}=N for N host devices"
            )
        devices = local[:devices]
    return Mesh(np.array(list(devices)), (AXIS,))


@functools.lru_cache(maxsize=16)
def sharded_salmpe_jit(config: RefineConfig, mesh: Mesh):
    """jit(corr, schedule) -> SALMPEResult, like `salmpe_jit`, on arguments that `place` put
    on ``mesh`` (the input shardings are theirs) with a batch that divides by ``mesh.size``;
    cached per (config, mesh)."""
    return jax.jit(functools.partial(salmpe_jit, config=config), out_shardings=_shardings(mesh)[0])


def _shardings(mesh: Mesh) -> tuple[NamedSharding, NamedSharding]:
    return NamedSharding(mesh, PartitionSpec(AXIS)), NamedSharding(mesh, PartitionSpec())


def pad_batch(corr: Correspondences, devices: int) -> Correspondences:
    """``corr`` with its images padded to a multiple of ``devices`` (copies of the last one)."""
    return corr.take(np.minimum(np.arange(corr.batch + -corr.batch % devices), corr.batch - 1))


def place(corr: Correspondences, schedule: Schedule, mesh: Mesh) -> tuple[Correspondences, Schedule]:
    """The arguments on the mesh: the per-image arrays split over it, the rest replicated."""
    split, shared = _shardings(mesh)
    corr = corr.map(lambda a: jax.device_put(a, split), lambda a: jax.device_put(a, shared))
    return corr, jax.device_put(schedule, shared)


def salmpe_sharded(
    corr: Correspondences,
    schedule: Schedule | None = None,
    *,
    config: RefineConfig = RefineConfig(),
    devices: int | Sequence[jax.Device] = 1,
) -> SALMPEResult:
    """`salmpe` with the batch split over ``devices`` (a count of local devices, or the
    devices); the same result as on one device. Any batch size."""
    mesh = refine_mesh(devices)
    schedule = Schedule.from_config(config) if schedule is None else schedule
    corr = corr.astype(_dtype(config))  # as in `salmpe`: one compilation for float32 and float64 landmarks
    out = sharded_salmpe_jit(config, mesh)(*place(pad_batch(corr, mesh.size), schedule, mesh))
    return jax.tree.map(lambda a: a[: corr.batch], out)
