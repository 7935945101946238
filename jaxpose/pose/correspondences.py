"""The batch of 2D-3D correspondences that SA-LMPE refines: one type for every pose function.

`salmpe`, `salmpe_sharded`, `tune_schedule`, `landmark_influence` and the pose loss all take a
`Correspondences`, so that a new input is added here, in one place. ``Correspondences.create``
validates the arrays (errors name the array) and is the constructor to use; JAX rebuilds
the type from its fields through the plain ``__init__`` (see the note at the class).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera
from jaxpose.pose.depth_prior import depth_rows_ok

# The fields that have one row per image (split over devices, padded, vmapped); the others
# (the landmarks and the camera) are shared by the batch.
PER_IMAGE = ("points2d", "q0", "t0", "confidence", "depth_range")


# A frozen dataclass registered as a pytree (every field a leaf, ``dist`` None an empty
# subtree): jit, vmap and grad see its arrays, and a gradient comes back as a Correspondences
# of cotangents. Not a NamedTuple, whose tuple unpacking would let callers pass the fields
# positionally again. JAX's unflatten calls __init__ with tracers, axis specs or shardings in
# the fields, so the checks are in `create`, not __post_init__.
@dataclasses.dataclass(frozen=True)
class Correspondences:
    points2d: Float[Array, "batch n 2"]  # 0-based pixels; NaN rows are missing landmarks
    points3d: Float[Array, "n 3"]  # the landmarks, metres, body frame
    K: Float[Array, "3 3"]
    dist: Float[Array, "5"] | None  # OpenCV k1, k2, p1, p2, k3; None: no distortion (a static fast path)
    q0: Float[Array, "batch 4"]  # initial pose, scalar-first body -> camera
    t0: Float[Array, "batch 3"]  # metres
    confidence: Float[Array, "batch n"]  # heatmap confidences
    # (min, max) of the body origin's depth t_z (m) that the image's box allows
    # (jaxpose.pose.depth_prior); SA-LMPE keeps its pose within it. Default (0, inf).
    depth_range: Float[Array, "batch 2"]

    @classmethod
    def create(
        cls,
        points2d: Float[Array, "batch n 2"],
        points3d: Float[Array, "n 3"],
        camera: Camera,
        q0: Float[Array, "batch 4"],
        t0: Float[Array, "batch 3"],
        confidence: Float[Array, "batch n"] | None = None,
        depth_range: Float[Array, "batch 2"] | None = None,
    ) -> Correspondences:
        """The checked batch. ``confidence`` defaults to ones, ``depth_range`` to (0, inf)
        (rows of min <= max, min >= 0, when concrete). A camera whose distortion is
        concretely zero takes the distortion-free path (the polynomial and its Jacobian are a
        large part of an LM step); a traced one (e.g. differentiated) keeps it. Works on
        traced arrays (the shape checks are static; the camera's values are checked when concrete)."""
        points2d = _checked("points2d", points2d, "(batch, n, 2)", (None, None, 2))
        batch, n = points2d.shape[:2]
        confidence = jnp.ones((batch, n)) if confidence is None else confidence
        if depth_range is None:
            depth_range = jnp.tile(jnp.array([0.0, jnp.inf]), (batch, 1))
        depth_range = _checked("depth_range", depth_range, "(batch, 2)", (batch, 2))
        if not isinstance(depth_range, jax.core.Tracer):
            d = np.asarray(depth_range)
            bad = np.flatnonzero(~depth_rows_ok(d))
            if bad.size:
                raise JaxposeInputError(
                    f"Correspondences: depth_range rows {bad[:5].tolist()} are not 0 <= min <= max: {d[bad[:3]].tolist()}"
                )
        arrays = {
            "points3d": _checked("points3d", points3d, "(n, 3)", (n, 3)),
            "K": _checked("K", camera.K, "(3, 3)", (3, 3)),
            "q0": _checked("q0", q0, "(batch, 4)", (batch, 4)),
            "t0": _checked("t0", t0, "(batch, 3)", (batch, 3)),
            "confidence": _checked("confidence", confidence, "(batch, n)", (batch, n)),
            "depth_range": depth_range,
        }
        if not any(isinstance(a, jax.core.Tracer) for a in (camera.K, camera.dist)):
            camera.validate("Correspondences: camera")  # e.g. a zero focal length, named as K
        dist = camera.dist
        if not isinstance(dist, jax.core.Tracer) and not np.any(np.asarray(dist) != 0):
            dist = None
        return cls(points2d=points2d, dist=None if dist is None else _checked("dist", dist, "(5,)", (5,)), **arrays)

    @property
    def batch(self) -> int:
        return self.points2d.shape[0]

    def map(self, per_image: Callable, shared: Callable) -> Correspondences:
        """``per_image`` applied to the per-image fields, ``shared`` to the others (an absent
        ``dist`` stays None). The results may be anything: arrays, vmap axes, shardings."""
        out = {}
        for field in dataclasses.fields(self):
            a = getattr(self, field.name)
            out[field.name] = None if a is None else (per_image if field.name in PER_IMAGE else shared)(a)
        return Correspondences(**out)

    def batch_axes(self) -> Correspondences:
        """vmap's ``in_axes`` for this batch: 0 for the per-image fields, None for the shared."""
        return self.map(lambda _: 0, lambda _: None)

    def take(self, rows) -> Correspondences:
        """The images ``rows`` (indices, which may repeat); the shared fields as they are."""
        return self.map(lambda a: a[rows], lambda a: a)

    def astype(self, dtype) -> Correspondences:
        cast = lambda a: jnp.asarray(a, dtype)
        return self.map(cast, cast)


def _checked(name: str, a, labels: str, shape: tuple) -> Array:
    """``a`` as a JAX array if it holds numbers and has ``shape`` (None: any size)."""
    a = a if isinstance(a, jax.Array) else np.asarray(a)  # a tracer is a jax.Array
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise JaxposeInputError(f"Correspondences: {name} must hold numbers, got dtype {a.dtype}")
    if a.ndim != len(shape) or any(s is not None and d != s for d, s in zip(a.shape, shape)):
        sizes = ", ".join("?" if s is None else str(s) for s in shape)
        raise JaxposeInputError(f"Correspondences: {name} must have shape {labels} = ({sizes}), got {tuple(a.shape)}")
    return jnp.asarray(a)


jax.tree_util.register_dataclass(
    Correspondences, data_fields=[f.name for f in dataclasses.fields(Correspondences)], meta_fields=[]
)
