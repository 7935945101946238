"""Sampling weights of the training images (train.sampling) and the loader's weighted draws."""

import numpy as np
import pytest

from jaxpose.config import Config, load_config
from jaxpose.errors import JaxposeInputError
from jaxpose.train.config import SamplingConfig
from jaxpose.train.loader import Loader
from jaxpose.train.sampling import sampling_weights, view_cosines


def _about_x(deg: float) -> np.ndarray:
    h = np.radians(deg) / 2
    return np.array([np.cos(h), np.sin(h), 0.0, 0.0])


# Camera on the body's -z axis (identity), 60 degrees off it, and edge-on (90 degrees).
Q = np.stack([_about_x(0.0), _about_x(60.0), _about_x(90.0), _about_x(90.0)])
T = np.tile([0.0, 0.0, 10.0], (4, 1))
BOXES = np.array([[0, 0, 50, 40], [0, 0, 200, 100], [0, 0, 200, 100], [10, 10, 60, 100]], float)  # sides 50, 200, 200, 90


def test_view_cosines_are_of_the_direction_to_the_camera_in_the_body_frame():
    np.testing.assert_allclose(view_cosines(Q, T, (0, 0, 1)), [-1.0, -0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(view_cosines(Q, T, (0, 0, -3)), [1.0, 0.5, 0.0, 0.0], atol=1e-12)  # any length


@pytest.mark.parametrize("side,small", [(1.0, 1.0), (2.0, 1.0), (1.0, 3.0), (2.0, 3.0)])
def test_side_views_and_small_boxes_weigh_as_configured_and_multiply(side, small):
    cfg = SamplingConfig(side_view_weight=side, small_box_weight=small, small_box_px=96.0)
    # Image 0: along the axis, small; 1: 60 degrees off, large; 2: edge-on, large; 3: edge-on, small.
    np.testing.assert_allclose(sampling_weights(Q, T, BOXES, cfg), [small, 1.0, side, side * small])


def test_weighted_loader_draws_in_proportion_and_repeats_its_batches():
    indices = np.array([10, 11, 12, 13])
    loader = Loader(lambda i, rng: {"x": np.float32(i)}, indices, 2, seed=3, weights=np.array([0.0, 1.0, 1.0, 2.0]))
    assert loader.steps_per_epoch == 2  # as many samples an epoch as without weights
    drawn = np.concatenate([loader.batch_indices(s) for s in range(4000)])
    counts = np.array([(drawn == i).sum() for i in indices]) / len(drawn)
    np.testing.assert_allclose(counts, [0.0, 0.25, 0.25, 0.5], atol=0.02)
    again = Loader(lambda i, rng: {"x": np.float32(i)}, indices, 2, seed=3, weights=np.array([0.0, 1.0, 1.0, 2.0]))
    np.testing.assert_array_equal(again.batch_indices(1234), loader.batch_indices(1234))  # a resume sees the same


@pytest.mark.parametrize("weights,match", [(np.ones(3), "shape \\(4,\\); got shape \\(3,\\)"),
                                           (np.array([1.0, -1.0, 1.0, 1.0]), "image 11 has -1.0"),
                                           (np.zeros(4), "all are zero"), (np.array([1.0, 1.0, np.nan, 1.0]), "image 12 has nan")])
def test_bad_sampling_weights_are_refused_naming_the_image(weights, match):
    with pytest.raises(JaxposeInputError, match="sampling weights.*" + match):
        Loader(lambda i, rng: {}, np.arange(10, 14), 2, seed=0, weights=weights)


@pytest.mark.parametrize("key,value,match", [
    ("side_view_weight", "0", "side_view_weight"), ("small_box_weight", "-1", "small_box_weight"),
    ("side_view_cos", "0", "side_view_cos"), ("side_view_cos", "1.5", "side_view_cos"),
    ("view_axis", "[0, 0, 0]", "view_axis"), ("view_axis", "[0, 1]", "view_axis"), ("small_box_px", "0", "small_box_px"),
])
def test_bad_sampling_settings_name_the_field(key, value, match):
    with pytest.raises(JaxposeInputError, match=match):
        load_config(None, [f"train.sampling.{key}={value}"])


def test_sampling_reads_from_the_config_and_is_uniform_by_default():
    assert Config().train.sampling.uniform and Config().detector.train.sampling.uniform
    cfg = load_config(None, ["train.sampling.side_view_weight=2", "train.sampling.view_axis=[1, 0, 0]"])
    assert cfg.train.sampling == SamplingConfig(side_view_weight=2.0, view_axis=(1.0, 0.0, 0.0))
    assert not cfg.train.sampling.uniform
