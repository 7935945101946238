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
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float

from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera
from jaxpose.pose.config import RefineConfig
from jaxpose.pose.salmpe import SALMPEResult, Schedule, salmpe_args, salmpe_jit

AXIS = "batch"
# salmpe_jit's positional arguments: which are per image (split) and which shared.
_PER_IMAGE = (True, False, False, False, True, True, True, False)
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
    """jit(points2d, points3d, K, dist, q0, t0, confidence, schedule) -> SALMPEResult, like
    `salmpe_jit`, on a batch that divides by ``mesh.size``; cached per (config, mesh)."""
    split, shared = _shardings(mesh)
    return jax.jit(
        functools.partial(salmpe_jit, config=config),
        in_shardings=tuple(split if per else shared for per in _PER_IMAGE),
        out_shardings=split,
    )


def _shardings(mesh: Mesh) -> tuple[NamedSharding, NamedSharding]:
    return NamedSharding(mesh, PartitionSpec(AXIS)), NamedSharding(mesh, PartitionSpec())


def pad_batch(args: tuple, devices: int) -> tuple[tuple, int]:
    """`salmpe_args` with the per-image arrays padded to a multiple of ``devices`` rows (copies
    of the last image); and the real batch size."""
    batch = int(np.shape(args[0])[0])
    pad = -batch % devices
    if not pad:
        return args, batch

    def grow(a):
        return jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)])

    return tuple(grow(a) if per else a for a, per in zip(args, _PER_IMAGE)), batch


def place(args: tuple, mesh: Mesh) -> tuple:
    """The arguments on the mesh: per-image arrays split over it, the rest replicated."""
    split, shared = _shardings(mesh)
    return tuple(jax.device_put(a, split if per else shared) for a, per in zip(args, _PER_IMAGE))


def salmpe_sharded(
    points2d: Float[Array, "batch n 2"],
    points3d: Float[Array, "n 3"],
    camera: Camera,
    q0: Float[Array, "batch 4"],
    t0: Float[Array, "batch 3"],
    confidence: Float[Array, "batch n"] | None = None,
    schedule: Schedule | None = None,
    *,
    config: RefineConfig = RefineConfig(),
    devices: int | Sequence[jax.Device] = 1,
) -> SALMPEResult:
    """`salmpe` with the batch split over ``devices`` (a count of local devices, or the
    devices); the same result as on one device. Any batch size."""
    mesh = refine_mesh(devices)
    args, batch = pad_batch(salmpe_args(points2d, points3d, camera, q0, t0, confidence, schedule, config=config), mesh.size)
    out = sharded_salmpe_jit(config, mesh)(*place(args, mesh))
    return jax.tree.map(lambda a: a[:batch], out)
