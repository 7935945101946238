"""Correspondences: the checks of its constructor (each error names the array), its defaults,
and that it is a pytree that jit, vmap and grad see through. No refinement runs here."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.errors import JaxposeInputError
from jaxpose.geometry import Camera
from jaxpose.pose import Correspondences

B, N = 3, 11
CAMERA = Camera.speed()


def arrays(seed=0) -> dict:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(B, 4))
    return {
        "points2d": rng.uniform(0, 1000, (B, N, 2)),
        "points3d": TANGO_LANDMARKS,
        "camera": CAMERA,
        "q0": q / np.linalg.norm(q, axis=1, keepdims=True),
        "t0": rng.uniform(5, 10, (B, 3)),
        "confidence": rng.uniform(0, 1, (B, N)),
    }


def zero_focal() -> Camera:
    K = CAMERA.K.copy()
    K[0, 0] = 0.0
    return dataclasses.replace(CAMERA, K=K)


@pytest.mark.parametrize(
    "name, value, message",
    [
        ("points2d", np.zeros((B, N)), r"points2d must have shape \(batch, n, 2\) = \(\?, \?, 2\), got \(3, 11\)"),
        ("points2d", np.full((B, N, 2), "a"), "points2d must hold numbers"),
        ("points3d", TANGO_LANDMARKS[:10], r"points3d must have shape \(n, 3\) = \(11, 3\), got \(10, 3\)"),
        ("q0", np.ones((B + 1, 4)), r"q0 must have shape \(batch, 4\) = \(3, 4\), got \(4, 4\)"),
        ("t0", np.ones((B, 4)), r"t0 must have shape \(batch, 3\) = \(3, 3\), got \(3, 4\)"),
        ("confidence", np.ones(B), r"confidence must have shape \(batch, n\) = \(3, 11\), got \(3,\)"),
        ("camera", dataclasses.replace(CAMERA, K=np.eye(4)), r"K must have shape \(3, 3\)"),
        ("camera", zero_focal(), "camera: K is not an upper-triangular pinhole matrix"),
    ],
)
def test_bad_input_is_an_error_naming_the_array(name, value, message):
    with pytest.raises(JaxposeInputError, match=message):
        Correspondences.create(**{**arrays(), name: value})


def test_defaults_and_the_distortion_free_path():
    a = arrays()
    del a["confidence"]
    corr = Correspondences.create(**a)
    np.testing.assert_array_equal(corr.confidence, np.ones((B, N)))
    assert corr.dist is None and corr.batch == B  # SPEED's zero distortion: the fast path
    dist = np.array([1e-3, 0, 0, 0, 0])
    distorted = Correspondences.create(**{**a, "camera": dataclasses.replace(CAMERA, dist=dist)})
    np.testing.assert_array_equal(distorted.dist, dist)

    # Traced (differentiated) distortion keeps its path even where its value is zero.
    @jax.jit
    def kept(d):
        return Correspondences.create(**{**a, "camera": dataclasses.replace(CAMERA, dist=d)}).dist is not None

    assert kept(jnp.zeros(5))


def test_take_and_map_split_per_image_from_shared():
    corr = Correspondences.create(**arrays())
    rows = np.array([2, 0, 0])
    part = corr.take(rows)
    np.testing.assert_array_equal(part.points2d, np.asarray(corr.points2d)[rows])
    np.testing.assert_array_equal(part.q0, np.asarray(corr.q0)[rows])
    assert part.points3d is corr.points3d and part.K is corr.K
    axes = corr.batch_axes()
    assert (axes.points2d, axes.confidence, axes.q0, axes.t0) == (0, 0, 0, 0)
    assert (axes.points3d, axes.K, axes.dist) == (None, None, None)


def test_jit_vmap_and_grad_see_the_arrays():
    corr = Correspondences.create(**arrays())

    def weighted(c):  # one image's confidence-weighted sum of its points, scaled by K's focal length
        return c.K[0, 0] * jnp.sum(c.confidence[:, None] * c.points2d)

    per_image = jax.jit(jax.vmap(weighted, in_axes=(corr.batch_axes(),)))(corr)
    np.testing.assert_allclose(per_image, CAMERA.K[0, 0] * np.einsum("bn,bnc->b", corr.confidence, corr.points2d))
    grad = jax.grad(lambda c: jnp.sum(jax.vmap(weighted, in_axes=(c.batch_axes(),))(c)))(corr)
    assert isinstance(grad, Correspondences) and grad.dist is None
    np.testing.assert_allclose(grad.points2d, CAMERA.K[0, 0] * np.broadcast_to(corr.confidence[..., None], (B, N, 2)))
    np.testing.assert_allclose(grad.confidence, CAMERA.K[0, 0] * corr.points2d.sum(-1))
    np.testing.assert_allclose(grad.K[0, 0], np.einsum("bn,bnc->", corr.confidence, corr.points2d))
    np.testing.assert_array_equal(grad.q0, np.zeros((B, 4)))
