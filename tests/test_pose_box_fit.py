"""The translation fitted to a box, the rotation kept (jaxpose.pose.box_fit)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.data.tango import TANGO_LANDMARKS
from jaxpose.geometry import Camera, project
from jaxpose.landmarks import landmark_boxes
from jaxpose.pose.box_fit import box_fallback, fit_translation_to_box

CAMERA = Camera.speed().scaled(0.5)  # the quick set's 960 x 600 camera
MARGIN = 0.1


def _poses(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    z = rng.uniform(5.0, 40.0, n)
    t = np.stack([rng.uniform(-0.2, 0.2, n) * z, rng.uniform(-0.15, 0.15, n) * z, z], 1)
    return q, t


def _boxes(q, t):
    X = jnp.broadcast_to(jnp.asarray(TANGO_LANDMARKS), (len(q),) + TANGO_LANDMARKS.shape)
    return landmark_boxes(project(jnp.asarray(q), jnp.asarray(t), X, CAMERA), CAMERA, MARGIN)


def _fit(q, t, boxes):
    t_fit, fitted = fit_translation_to_box(jnp.asarray(q), jnp.asarray(t), jnp.asarray(TANGO_LANDMARKS),
                                           jnp.asarray(boxes), CAMERA, MARGIN)
    return np.asarray(t_fit), np.asarray(fitted)


@pytest.mark.parametrize("depth_factor, shift", [(2.5, 0.0), (0.6, 0.0), (1.0, 0.05), (1.8, -0.04)])
def test_the_true_translation_is_recovered_from_the_true_box(depth_factor, shift):
    # A start along the line of sight at 0.6-2.5x the distance (as SA-LMPE's far poses) or beside it.
    q, t = _poses(16)
    start = t * depth_factor + np.array([shift, -shift, 0.0]) * t[:, 2:]
    t_fit, fitted = _fit(q, start, _boxes(q, t))
    assert fitted.all()
    np.testing.assert_allclose(t_fit, t, rtol=0, atol=1e-6 * np.linalg.norm(t, axis=1).max())


def test_a_box_cut_by_the_frame_fits_on_its_free_sides():
    # The satellite's left part outside the frame: the box's left side is the frame's.
    q, t = _poses(16, seed=1)
    t[:, 0] = -0.31 * t[:, 2]
    boxes = np.asarray(_boxes(q, t))
    cut = boxes[:, 0] <= -0.5 + 1e-9
    assert cut.sum() >= 8  # the case is the test's subject
    t_fit, fitted = _fit(q, t * 1.7, boxes)
    ok = fitted & cut
    assert ok.sum() >= 8
    np.testing.assert_allclose(t_fit[ok], t[ok], atol=1e-5 * np.abs(t).max())


def test_a_box_that_fixes_too_little_changes_nothing():
    q, t = _poses(3, seed=2)
    frame = np.array([[-0.5, -0.5, CAMERA.width - 0.5, CAMERA.height - 0.5],  # fills the frame: no free side
                      [-0.5, -0.5, CAMERA.width - 0.5, 300.0],  # one free side
                      [100.0, 100.0, 300.0, 300.0]])
    behind = t * np.array([[1.0], [1.0], [-1.0]])  # the third pose behind the camera
    t_fit, fitted = _fit(q, behind, frame)
    assert not fitted.any()
    np.testing.assert_array_equal(t_fit, behind)


def test_no_nan_leaves_for_a_degenerate_box():
    q, t = _poses(2, seed=3)
    boxes = np.array([[400.0, 300.0, 400.0, 300.0], [np.nan, 0.0, 10.0, 10.0]])  # a point; a NaN side
    t_fit, fitted = _fit(q, t, boxes)
    assert np.isfinite(t_fit).all()
    np.testing.assert_array_equal(t_fit[~fitted], t[~fitted])


@pytest.mark.parametrize("iou_below, valid, depth_factor, fitted", [
    (0.8, False, 2.5, True),  # invalid and far: its box is a fraction of the landmarks' -> fitted
    (0.8, True, 2.5, False),  # valid: kept, however far
    (0.8, False, 1.02, False),  # invalid, but its box agrees with the landmarks' -> kept
    (0.8, False, 0.5, False),  # invalid and too near: the fit would move it away -> kept
    (0.0, False, 2.5, False),  # the setting off
])
def test_the_fallback_takes_only_invalid_poses_whose_box_disagrees(iou_below, valid, depth_factor, fitted):
    q, t = _poses(4, seed=6)
    X = jnp.broadcast_to(jnp.asarray(TANGO_LANDMARKS), (4,) + TANGO_LANDMARKS.shape)
    uv = np.array(project(jnp.asarray(q), jnp.asarray(t), X, CAMERA))  # the landmarks where they are
    far = t * depth_factor
    # A point left out (NaN) that is no extreme of its image's box moves none of its sides.
    inner = (uv[0] > uv[0].min(0)) & (uv[0] < uv[0].max(0))
    uv[0, np.flatnonzero(inner.all(1))[0]] = np.nan
    t_out, used = box_fallback(q, far, np.full(4, valid), TANGO_LANDMARKS, uv, CAMERA, MARGIN, iou_below)
    assert (used == fitted).all()
    np.testing.assert_allclose(t_out, t if fitted else far, atol=1e-6 * np.abs(t).max())
